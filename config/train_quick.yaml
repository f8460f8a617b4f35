# Quick training configuration of the neural models (`cert-mppi train MODEL --config config/train_quick.yaml`).
# Sized to finish in under 3 minutes per model on 2 shared CPU cores (1 torch thread); used for the shipped
# default models in cert_mppi_ros/models/ and the demo. `common` applies to every model, then its own section.
common:
  seed: 0
  epochs: 30
  batch_size: 256
  learning_rate: 0.003
  lr_final_fraction: 0.1
  grad_clip: 1.0
  horizon: 10          # 0.2 s rollout windows at 50 Hz
  stride: 5
  val_fraction: 0.2
  patience: 6
  min_delta: 0.001
  eval_horizon: 50     # 1 s open-loop metric
  threads: 1
node:
  hidden: [64, 64]
residual:
  hidden: [32, 32]     # MPPI evaluates it on (1500, n) batches; at most 2 x 32
  init_scale: 0.01
csode:
  hidden: [32, 32]
  latent_dim: 8
  lift_hidden: [32]
  kappa: 1.0
  reconstruction_weight: 1.0
  bundle_weight: 1.0
  sector_weight: 10.0
  omega_weight: 0.0
icode:
  hidden: [32]
  latent_dim: 8
  lift_hidden: [32]
  reconstruction_weight: 1.0
  bundle_weight: 1.0
  contraction_weight: 0.0
