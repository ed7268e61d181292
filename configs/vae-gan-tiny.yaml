# vae-gan: a tiny config for tests and smoke runs (seconds on a CPU), not for results.
epochs: 4
batch_size: 8
dis_pretrain_epochs: 2
dis_pretrain_batch_size: 8
latent_id: 4
latent_exp: 4
encoder_point_channels: [16, 32, 64]
encoder_head_channels: [32]
decoder_hidden: [32]
dis_point_channels: [16, 32]
dis_head_channels: [16]
lambda1: 5000.0
lambda3: 5.0e-4
progress: false
tensorboard: false
log_every: 0
device: cpu
optimizer:
  name: adam
  lr: 1.0e-3
  schedule: constant
dis_optimizer:
  name: adam
  lr: 1.0e-3
  schedule: constant
# residual: none (the thesis's networks) or linear (the linear identity + expression model of the
# training faces plus the networks' zero-initialised residual; needs a neutral per identity)
residual: none
# val_fraction / val_by: faces held out for early stopping (val/v2v_mm), by sample or by identity
val_fraction: 0.0
val_by: sample
# part_swap: probability of a part-swapped composite (a new identity) per face of the joint
# training (needs part labels)
part_swap: 0.0
