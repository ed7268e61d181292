# DR-VAE, the cpu profile: the numbers held against the issue's targets, sized for experiment 1
# (four DR-VAE variants + baselines) within ~2 h on 2 CPU cores with bench/bench_dr_vae.py's cpu
# store (fw, 150 identities, ~600 vertices). Sized from measured per-sample costs at 625 vertices
# (1 thread, loaded machine): full model 4.3 / 3.1 / 6.5 / 17.9 ms per sample for the id / exp /
# fusion / joint phases, ~3.6 min per epoch of every phase over 6,580 + 2,000 samples, ~12 min
# for the four variants. Widths a quarter to half of the paper's; lr 1e-3 decayed x0.6 every 3
# epochs instead of 1e-4 x0.6 every 10 over 50. Revisit after one measured run.
epochs: 8
batch_size: 16
augment: 2000
channels: [64, 32, 32, 32]
hidden: 300
fusion_channels: [64, 32]
fusion_blocks: 2
fusion_tail: [16]
optimizer:
  name: adam
  lr: 1.0e-3
  schedule: step
  gamma: 0.6
  step_size: 3
progress: false
tensorboard: false
log_every: 50
dr_gao_weight: 0.1          # DR inverse regulariser: ~0.1 mm round trip at 400-600 vertices (1.0: ~0.3 mm)
device: cpu
# The recipe switches (configs/dr-vae.yaml explains each; the leaderboard sets them per row):
residual: none              # or linear: the Euclidean linear model under zero-initialised DR residuals
val_fraction: 0.0           # held-out share; every phase keeps its best model on it
val_by: sample              # or identity: hold out whole identities
part_swap: 0.0              # probability of a part-swapped composite per real training face
