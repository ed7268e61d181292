# parts-sdf, CPU profile (bench/bench_parts_sdf.py on the project's 2-core machine): the thesis's
# layout at a quarter of its widths. Latents 32 (expression), 12 (nose, eyes, mouth), 28 (rest);
# Deform-Nets as wide as their code with three sine layers; SDFNet 64 x 3; Landmarks-Nets 64-64;
# Weights-Nets 32-32. 20,000 surface + 5,000 near + 3,000 uniform samples per face, 1,024 drawn
# per face and step (half on the surface), batch 8 faces, 40 epochs. On the project machine (2
# cores shared with other jobs, one torch thread: two threads were 20x slower there under load)
# an epoch of 112 faces (80 scans + 32 swaps) took about 10 s, so a run about 7 minutes. Loss weights as the thesis except lambda_reg (1e6 pins codes of
# so short a run at zero; 1e3 here).
network:
  variant: parts
  landmarks: parts
  exp_latent: 32
  part_latent: 12
  rest_latent: 28
  id_latent: 64
  global_latent: 96
  deform_layers: 3
  sdf_hidden: 64
  sdf_layers: 3
  landmark_hidden: [64, 64]
  weights_hidden: [32, 32]
  deepsdf_hidden: 128
  deepsdf_layers: 4
loss:
  reg: 1000.0
data:
  points_per_face: 1024
  surface_fraction: 0.5
  n_surface: 20000
  n_near: 5000
  n_uniform: 3000
train:
  epochs: 40
  batch_size: 8
  progress: false
  tensorboard: false
  log_every: 0
  device: cpu
optimizer:
  name: adam
  lr: 0.001
  schedule: step
  gamma: 0.7
  step_size: 15
code_lr: 0.005
fit:
  steps: 100
  lr: 0.01
  points: 2048
  reg: 1000.0
