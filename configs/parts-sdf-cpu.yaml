# parts-sdf, CPU profile (bench/bench_parts_sdf.py on the project's 2-core machine): the thesis's
# layout at a quarter of its widths. Latents 32 (expression), 12 (nose, eyes, mouth), 28 (rest);
# Deform-Nets as wide as their code with three sine layers; SDFNet 64 x 3; Landmarks-Nets 64-64;
# Weights-Nets 32-32. 20,000 surface + 5,000 near + 3,000 uniform samples per face, 1,024 drawn
# per face and step (half on the surface) and 256 registered vertices for the dense sequential
# targets (loss.region_deform), batch 8 faces, 30 epochs. Loss weights as the thesis except
# lambda_reg (1e6 pins the codes of so short a run at zero; 10 here). Against the thesis's
# layout: hyper-networks whose last layer starts 10x (not 100x) scaled down, so that a code moves
# its Deform-Net within 30 epochs, and the part modules' reach part_radius (20 mm, the default).
# bench/bench_parts_sdf.py --profile cpu (docs/benchmarks.md) gives the timings.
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
  hyper_scale_down: 10.0
  part_radius: 20.0
loss:
  reg: 10.0
  region_deform: 100.0
data:
  points_per_face: 1024
  surface_fraction: 0.5
  n_surface: 20000
  n_near: 5000
  n_uniform: 3000
  region_points: 256
train:
  epochs: 30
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
  reg: 10.0
