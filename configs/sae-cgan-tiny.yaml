# sae-cgan: a tiny config for tests and smoke runs (seconds on a CPU), not for results.
epochs: 30
batch_size: 16
latent_id: 8
latent_exp: 4
encoder_hidden: [64]
decoder_hidden: [64]
gen_hidden: [32]
dis_hidden: [32]
noise_dim: 8
id_code_dim: 8
gan_epochs: 100
gan_batch_size: 32
progress: false
tensorboard: false
log_every: 0
device: cpu
optimizer:
  name: adam
  lr: 1.0e-3
  schedule: constant
gen_optimizer:
  name: adam
  lr: 1.0e-3
  betas: [0.5, 0.999]
dis_optimizer:
  name: adam
  lr: 1.0e-3
  betas: [0.5, 0.999]
# residual: none (the paper's SAE) or linear (the linear identity + expression model of the
# training faces plus the networks' zero-initialised residual; needs a neutral per identity)
residual: none
# val_fraction / val_by: faces held out from the SAE for early stopping (val/v2v_mm), by sample or
# by identity; the cGAN then learns the best SAE's codes
val_fraction: 0.0
val_by: sample
# part_swap: probability of a part-swapped composite per SAE training face (a new identity: left
# out of the identity cross-entropy; needs part labels)
part_swap: 0.0
# new_ids: probability of an SAE training face carried onto a new identity (left out of the
# identity cross-entropy); new_ids_kind: linear (samples of the linear identity model) or interpolate
new_ids: 0.0
new_ids_kind: linear
