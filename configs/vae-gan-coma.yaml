# vae-gan on CoMA (Gu 2024, §3.2.2): latents 4 + 4, lambda1 5000, lambda3 5e-4, L_lap only
# without neutral ground truth; D_ID pretrained 50 epochs at batch 32; joint training 300
# epochs at batch 32; Adam 1e-4 decayed by 0.7 every 50 epochs (the defaults).
epochs: 300
batch_size: 32
latent_id: 4
latent_exp: 4
lambda1: 5000.0
lambda3: 5.0e-4
lambda5: 1000.0   # ours: Gu gives no value for lambda2, lambda4, lambda5
lap_only_without_neutral_gt: true
dis_pretrain_epochs: 50
dis_pretrain_batch_size: 32
exp_target_key: expression
# residual: none (the thesis's networks) or linear (the linear identity + expression model of the
# training faces plus the networks' zero-initialised residual; needs a neutral per identity)
residual: none
# val_fraction / val_by: faces held out for early stopping (val/v2v_mm), by sample or by identity
val_fraction: 0.0
val_by: sample
# part_swap: probability of a part-swapped composite (a new identity) per face of the joint
# training (needs part labels)
part_swap: 0.0
