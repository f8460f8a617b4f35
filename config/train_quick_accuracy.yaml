# Accuracy-first variant of config/train_quick.yaml for the latent models (CSODE, ICODE): no omega or
# contraction penalty and the sector bound kappa = 1, so eq. (4) cannot be feasible (docs/neural.md) and the
# ICODE is not pushed towards contraction; everything else is the quick configuration. Not used for the
# shipped defaults; docs/neural.md compares the two.
common:
  seed: 0
  epochs: 40
  batch_size: 128
  learning_rate: 0.005
  lr_final_fraction: 0.1
  grad_clip: 1.0
  horizon: 10          # 0.2 s rollout windows at 50 Hz
  stride: 5
  val_fraction: 0.2
  patience: 8
  min_delta: 0.001
  eval_horizon: 50     # 1 s open-loop metric
  threads: 1
node:
  hidden: [64, 64]
residual:
  hidden: [16, 16]     # MPPI evaluates it on (1500, n) batches 100 times a step: 2 x 16 (docs/mppi.md)
  init_scale: 0.01
csode:
  # accuracy-first: kappa 1 (eq. (4) is then infeasible for every A = -a I), no omega penalty
  epochs: 30
  hidden: [32, 32]
  latent_dim: 8
  lift_hidden: [32]
  kappa: 1.0
  reconstruction_weight: 100.0
  bundle_weight: 10.0
  sector_weight: 10.0
  omega_weight: 0.0
  omega_margin: 0.05
icode:
  # accuracy-first: no contraction penalty
  hidden: [32]
  latent_dim: 8
  lift_hidden: [32]
  reconstruction_weight: 100.0
  bundle_weight: 10.0
  contraction_weight: 0.0
  contraction_target: 0.1
