# DR-VAE (Jiang et al. 2019): a tiny network for the tests (a few seconds on one CPU core).
epochs: 2
batch_size: 4
augment: 8
latent_id: 4
latent_exp: 3
channels: [8, 8]
hidden: 16
fusion_channels: [8]
fusion_blocks: 1
fusion_tail: []
progress: false
tensorboard: false
log_every: 0
device: cpu
optimizer:
  name: adam
  lr: 3.0e-3
  schedule: constant
