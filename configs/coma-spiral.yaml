# CoMA's hierarchy with SpiralNet++'s layer and recipe (Gong et al. 2019, their CoMA-data
# reconstruction setting): SpiralConv with spirals of 9 entries, no dilation, widths 32-32-32-64
# (the decoder mirrors them), four levels decimated by 4, Adam lr 1e-3 decayed by 0.99 per epoch,
# batch 32, no weight decay, L1 loss of the per-vertex normalised coordinates. Latent 75 (Jiang et
# al.'s MeshAE row; SpiralNet++ uses 16 on CoMA data). Not the CoMA paper's recipe (configs/coma.yaml).
# Measured beside SpiralNet++'s own code on the same store and budget: docs/benchmarks.md
# ("CoMA with backbone=spiral beside SpiralNet++'s published code").
# facefactor train coma STORE --out RUN --config configs/coma-spiral.yaml [key=value ...]
latent: 75
channels: [32, 32, 32, 64]
factors: [4, 4, 4, 4]
activation: elu
backbone: spiral
spiral_length: 9
spiral_dilation: 1
residual: none
loss: l1
val_fraction: 0.0
epochs: 300
batch_size: 32
seed: 0
optimizer:
  name: adam
  lr: 1.0e-3
  weight_decay: 0.0
  schedule: exponential
  gamma: 0.99
