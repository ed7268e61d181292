# parts-sdf, tiny: for the tests (seconds on one CPU core). Latents of 8, SIRENs of width 8/32.
network:
  exp_latent: 8
  part_latent: 8
  rest_latent: 8
  id_latent: 8
  global_latent: 8
  deform_layers: 2
  sdf_hidden: 32
  sdf_layers: 3
  landmark_hidden: [16]
  weights_hidden: [16]
  deepsdf_hidden: 32
  deepsdf_layers: 3
loss:
  reg: 100.0
data:
  points_per_face: 512
  n_surface: 2000
  n_near: 500
  n_uniform: 500
train:
  epochs: 20
  batch_size: 4
  progress: false
  tensorboard: false
  log_every: 0
  device: cpu
optimizer:
  lr: 0.001
  schedule: constant
code_lr: 0.01
fit:
  steps: 50
  lr: 0.01
  points: 1024
  reg: 100.0
