# A tiny CoMA for tests and smoke runs on meshes of a few hundred vertices: three levels,
# short filters, a small latent, a few epochs of Adam.
latent: 8
channels: [8, 8, 16]
K: 4
factors: [4, 4, 4]
activation: elu
loss: l1
val_fraction: 0.0
epochs: 6
batch_size: 8
seed: 0
log_every: 1
tensorboard: false
optimizer:
  name: adam
  lr: 1.0e-2
  weight_decay: 0.0
  schedule: exponential
  gamma: 0.95
