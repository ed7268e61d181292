# sae-cgan at the paper's code sizes (Taherkhani et al. 2023: 100 identity / 30 expression).
# The paper's supplement tables (layer widths, epochs, learning rates) are not in our copy of the
# text; the widths and schedules here are ours.
epochs: 200
batch_size: 32
latent_id: 100
latent_exp: 30
encoder_hidden: [512, 256]
decoder_hidden: [256, 512]
activation: leaky_relu
z_id: onehot
condition: class
id_code_dim: 64
noise_dim: 64
gen_hidden: [256, 256]
dis_hidden: [256, 256]
gan_epochs: 300
gan_batch_size: 64
optimizer:
  name: adam
  lr: 1.0e-3
  schedule: exponential
  gamma: 0.99
gen_optimizer:
  name: adam
  lr: 2.0e-4
  betas: [0.5, 0.999]
dis_optimizer:
  name: adam
  lr: 2.0e-4
  betas: [0.5, 0.999]
# residual: none (the paper's SAE) or linear (the linear identity + expression model of the
# training faces plus the networks' zero-initialised residual; needs a neutral per identity)
residual: none
# class_grad: codes (the paper: the identity / expression cross-entropies train the heads and the
# encoders) or heads (the heads alone on detached codes; for residual=linear, whose prior's codes
# the untrained heads' cross-entropies would otherwise push off in the first epoch)
class_grad: codes
# val_fraction / val_by: faces held out from the SAE for early stopping (val/v2v_mm), by sample or
# by identity; the cGAN then learns the best SAE's codes
val_fraction: 0.0
val_by: sample
# part_swap: probability of a part-swapped composite per SAE training face (a new identity: left
# out of the identity cross-entropy; needs part labels)
part_swap: 0.0
# new_ids: probability of an SAE training face carried onto a new identity (left out of the
# identity cross-entropy); new_ids_kind: linear (samples of the linear identity model) or interpolate
new_ids: 0.0
new_ids_kind: linear
