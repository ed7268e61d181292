# DR-VAE, the quick profile: a check that everything runs (decimated topology, small widths,
# few epochs). With bench/bench_dr_vae.py's quick store (fw, 24 identities, 400 vertices) each
# DR-VAE run is a few minutes on 2 free CPU cores.
epochs: 3
batch_size: 16
augment: 100
channels: [32, 16, 16]
hidden: 128
fusion_channels: [32, 32]
fusion_blocks: 1
fusion_tail: [16]
optimizer:
  name: adam
  lr: 1.0e-3
  schedule: constant
progress: false
tensorboard: false
log_every: 0
device: cpu
# The recipe switches (configs/dr-vae.yaml explains each; the leaderboard sets them per row):
residual: none              # or linear: the Euclidean linear model under zero-initialised DR residuals
val_fraction: 0.0           # held-out share; every phase keeps its best model on it
val_by: sample              # or identity: hold out whole identities
part_swap: 0.0              # probability of a part-swapped composite per real training face
