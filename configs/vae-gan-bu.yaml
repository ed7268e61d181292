# vae-gan on BU-3DFE (Gu 2024, §3.2.2): latents 40 + 40, lambda1 250, lambda3 1e-3, no L_lap
# (Gu uses it on CoMA and FaceScape only); D_ID pretrained 100 epochs at batch 32; joint
# training 280 epochs at batch 8. Without neutral GT, expressions are grouped by label and
# intensity level (BU-3DFE's four levels) for the mean-face expression targets.
epochs: 280
batch_size: 8
latent_id: 40
latent_exp: 40
lambda1: 250.0
lambda3: 1.0e-3
# lambda2 (KL) and lambda4 (L_neu) are not given by Gu; ours default to 1e-3 and 1, set with
# FaceScape's lambda1 = 5000 in mind. Scaled here by Gu's BU-3DFE/FaceScape lambda1 ratio
# (250 / 5000): at the defaults the identity decoder collapsed to the constant mean face in all
# four ablation variants of the cpu profile (docs/benchmarks.md, "VAE-GAN on bu").
lambda2: 5.0e-5
lambda4: 0.05
lambda5: 0.0
dis_pretrain_epochs: 100
dis_pretrain_batch_size: 32
exp_target_key: expression_intensity
# residual: none (the thesis's networks) or linear (the linear identity + expression model of the
# training faces plus the networks' zero-initialised residual; needs a neutral per identity)
residual: none
# val_fraction / val_by: faces held out for early stopping (val/v2v_mm), by sample or by identity
val_fraction: 0.0
val_by: sample
# part_swap: probability of a part-swapped composite (a new identity) per face of the joint
# training (needs part labels)
part_swap: 0.0
