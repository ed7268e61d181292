# parts-sdf, the thesis's profile (Gu 2024, §4.2.3 and tables B.1-B.4): latents 128 (expression),
# 48 (nose, eyes, mouth), 112 (rest); Deform-Nets as wide as their code, four sine layers;
# SDFNet 112 x 4; Landmarks-Nets 256-256; Weights-Nets 128-128. 250,000 samples per face
# (235,000 on the surface, 15,000 uniform), batch 36, 850 epochs, Adam 1e-4 x 0.95 every 10
# epochs; code fitting 1,000 steps. Trained for 124 hours on two A40 GPUs in the thesis.
network:
  variant: parts
  landmarks: parts
  exp_latent: 128
  part_latent: 48
  rest_latent: 112
  deform_layers: 4
  sdf_hidden: 112
  sdf_layers: 4
loss:
  eikonal: 50.0
  normal: 100.0
  sdf: 3000.0
  reg: 1000000.0
  landmark_deform: 100.0
  landmark_gen: 1000.0
data:
  points_per_face: 16384
  surface_fraction: 0.94
  n_surface: 235000
  n_near: 0
  n_uniform: 15000
train:
  epochs: 850
  batch_size: 36
optimizer:
  name: adam
  lr: 0.0001
  schedule: step
  gamma: 0.95
  step_size: 10
code_lr: 0.001
fit:
  steps: 1000
