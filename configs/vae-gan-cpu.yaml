# vae-gan: the leaderboard's cpu profile (bench/bench_leaderboard.py --profile cpu; fw at 600
# vertices, 140 training identities, 6,580 training faces, 1 torch thread). Gu's networks and loss
# weights (the VaeGanConfig defaults, FaceScape's: latents 64 + 64, PointNet 64-128-1024 /
# 512-256, decoders 256, lambda1 5000, lambda3 5e-4), on a budget: measured at 600 vertices under
# load (docs/benchmarks.md, "VAE-GAN on the cpu profile"), one joint step of batch 16 costs ~0.4 s
# per face with D_ID (two D_ID passes and two encoder passes per step) and a full epoch ~30 min,
# so an epoch here is 320 faces drawn at random from the training faces (faces_per_epoch) and
# D_ID is pretrained on 640 (20 steps of 32): 3 x 320 = 960 faces of joint training (60 steps,
# 0.15 of one pass over the training faces), ~12 min with D_ID on the loaded project machine.
epochs: 3
batch_size: 16
faces_per_epoch: 320
dis_pretrain_epochs: 1
dis_pretrain_batch_size: 32
dis_pretrain_faces_per_epoch: 640
# Gu's Adam 1e-4 (decayed by 0.7 every 50 epochs) barely leaves the mean face in 60 steps:
# Adam 1e-3, constant, for both networks (as the cpu profile's CoMA rows)
optimizer:
  name: adam
  lr: 1.0e-3
  schedule: constant
dis_optimizer:
  name: adam
  lr: 1.0e-3
  schedule: constant
progress: false
tensorboard: false
log_every: 0
# residual: none (the thesis's networks) or linear (the linear identity + expression model of the
# training faces plus the networks' zero-initialised residual; needs a neutral per identity)
residual: none
# val_fraction / val_by: faces held out for early stopping (val/v2v_mm), by sample or by identity
val_fraction: 0.0
val_by: sample
# part_swap: probability of a part-swapped composite (a new identity) per face of the joint
# training (needs part labels)
part_swap: 0.0
