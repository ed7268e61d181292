# CoMA, the convolutional mesh autoencoder (Ranjan et al. 2018), as the MeshAE row of
# Jiang et al. 2019 (latent 75). Architecture and optimisation as in the CoMA paper:
# four levels of ChebConv (K = 6) with decimation by 4, SGD with momentum, lr 8e-3 decayed by
# 0.99 per epoch, weight decay 5e-4, batch 16, 300 epochs, L1 loss on normalised coordinates.
# facefactor train coma STORE --out RUN --config configs/coma.yaml [key=value ...]
latent: 75
channels: [16, 16, 16, 32]
K: 6
factors: [4, 4, 4, 4]
activation: elu
# backbone: cheb (CoMA's ChebConv) or spiral (SpiralNet++'s SpiralConv, spiral_length entries)
backbone: cheb
spiral_length: 9
spiral_dilation: 1
# residual: none (the paper's autoencoder) or linear (PCA of the same latent size plus the networks' residual)
residual: none
# residual_head (residual=linear only): conv (the paper's decoder is the residual) or mlp (not in
# the paper: plus an MLP latent -> per-vertex offsets, head_hidden wide, its last layer zero)
residual_head: conv
head_hidden: 512
# val_by: what val_fraction holds out, sample or identity (early stopping on new identities)
val_by: sample
# part_swap: probability of a part-swapped composite per training face (needs part labels)
part_swap: 0.0
# new_ids: probability of a training face carried onto a new identity (facefactor.data.augment);
# new_ids_kind: linear (samples of the linear identity model) or interpolate (between two training neutrals)
new_ids: 0.0
new_ids_kind: linear
# loss: l1 (paper) or l2 of the normalised coordinates, or v2v (not in the paper: mean vertex distance, mm)
loss: l1
val_fraction: 0.0
epochs: 300
batch_size: 16
seed: 0
optimizer:
  name: sgd
  lr: 8.0e-3
  momentum: 0.9
  weight_decay: 5.0e-4
  schedule: exponential
  gamma: 0.99
