# DR-VAE, the paper profile (Jiang et al. 2019 §4.1, supplement Fig. 6): for a GPU.
# Every value here is also the code default; the file documents the paper's settings.
epochs: 50                 # per phase: "50 epochs per step" (id branch, exp branch, fusion, end to end)
batch_size: 16
representation: dr         # euclidean = "w/o DR"
fusion: network            # additive = "w/o fusion"
augment: 2000              # DR-augmented neutrals for the identity branch (§3.4); 0 = none
augment_m: 5
augment_r: [0.5, 1.2]
latent_id: 50
latent_exp: 25
K: 3                       # Chebyshev polynomials of degree 2 (supplement A)
backbone: cheb              # cheb (the paper's ChebConv) or spiral (SpiralNet++'s SpiralConv)
spiral_length: 9            # entries per spiral with backbone=spiral
channels: [128, 64, 64, 64]
id_conv_out: 3
exp_conv_out: 1
hidden: 300
fusion_channels: [256, 128]
fusion_blocks: 3
fusion_tail: [64]
normalize: minmax          # [-0.95, 0.95] per feature from the training min/max
kl_id: 1.0e-5
kl_exp: 1.0e-5
# Not in the paper (the defaults keep the published model):
# residual: none, or linear (facefactor's Euclidean linear identity + expression model, fitted on
# the vertices of every training identity, under both branches and the fusion network: the codes
# are its codes plus encoder offsets, the branches add DR-feature residuals to the DR of its
# meshes, each network a zero-initialised residual, and the face is its mesh plus the change the
# residual makes in the DR inverse: the untrained model is that linear model to ~1e-5 mm; every
# phase then validates its starting model too)
residual: none
# val_fraction: share of the training samples held out for validation; every phase keeps its
# best model on it (with residual=linear: by the validation faces' E_avd in mm)
val_fraction: 0.0
# val_by: what val_fraction holds out, sample or identity (early stopping on new identities)
val_by: sample
# part_swap: probability of a part-swapped composite per real training face, made on vertices
# before its DR features (needs part labels)
part_swap: 0.0
optimizer:
  name: adam
  lr: 1.0e-4
  schedule: step           # x0.6 every 10 epochs (§4.1)
  gamma: 0.6
  step_size: 10
device: auto
