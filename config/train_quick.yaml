# Quick training configuration of the neural models (`cert-mppi train MODEL --config config/train_quick.yaml`).
# Sized to finish in under 3 minutes per model on 2 shared CPU cores (1 torch thread) on the quick datasets
# (120 trajectories x 10 s); used for the shipped default models in cert_mppi_ros/models/ and the demo.
# `common` applies to every model, then the model's own section. See docs/neural.md for what each gives.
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
  # certified variant: kappa < 0.73 is necessary for eq. (4) to admit any A (docs/neural.md), and the
  # omega penalty pushes A_theta towards Omega(I, lambda) < 0. Accuracy-first: kappa 1.0, omega_weight 0.
  epochs: 30           # the sector and omega terms make an epoch slower; keeps it under 3 minutes
  hidden: [32, 32]
  latent_dim: 8
  lift_hidden: [32]
  kappa: 0.25
  reconstruction_weight: 100.0
  bundle_weight: 10.0
  sector_weight: 100.0
  omega_weight: 1.0
  omega_margin: 0.05
icode:
  # certified variant: the contraction penalty (identity metric) targets rate 0.1 1/s over the xi box.
  # Accuracy-first: contraction_weight 0.
  hidden: [32]
  latent_dim: 8
  lift_hidden: [32]
  reconstruction_weight: 100.0
  bundle_weight: 10.0
  contraction_weight: 1.0
  contraction_target: 0.1
