# vae-gan on FaceScape (Gu 2024, §3.2.2): latents 64 + 64, lambda1 5000, lambda3 5e-4, L_lap only
# without neutral ground truth; D_ID pretrained 100 epochs at batch 32; joint training 280 epochs
# at batch 32 (Gu decimates FaceScape to 4,547 vertices: use `facefactor data synth scape OUT
# --decimate 4547` or the like).
epochs: 280
batch_size: 32
latent_id: 64
latent_exp: 64
lambda1: 5000.0
lambda3: 5.0e-4
lambda5: 1000.0   # ours: Gu gives no value for lambda2, lambda4, lambda5
lap_only_without_neutral_gt: true
dis_pretrain_epochs: 100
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
