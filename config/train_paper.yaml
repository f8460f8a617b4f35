# Paper-scale training configuration of the neural models (`cert-mppi train MODEL --config config/train_paper.yaml`)
# for the paper-scale datasets (`cert-mppi dataset ... --trajectories 8000 --duration 30`). Its measured
# time is in docs/neural.md. `common` applies to every model, then the model's own section.
common:
  seed: 0
  epochs: 200
  batch_size: 1024
  learning_rate: 0.003
  lr_final_fraction: 0.05
  grad_clip: 1.0
  horizon: 25          # 0.5 s rollout windows at 50 Hz
  stride: 10
  val_fraction: 0.0625 # 500 of 8000 trajectories held out
  patience: 15
  min_delta: 0.001
  eval_horizon: 100    # 2 s open-loop metric
  threads: 1           # more threads oversubscribe a shared 2-core machine (measured: see docs/neural.md)
node:
  hidden: [128, 128]
residual:
  hidden: [16, 16]     # the MPPI budget (docs/mppi.md) sets 2 x 16 whatever the data size
  init_scale: 0.01
csode:
  hidden: [64, 64]
  latent_dim: 12
  lift_hidden: [64]
  kappa: 1.0
  reconstruction_weight: 100.0
  bundle_weight: 10.0
  sector_weight: 10.0
  omega_weight: 0.0
icode:
  hidden: [64]
  latent_dim: 12
  lift_hidden: [64]
  reconstruction_weight: 100.0
  bundle_weight: 10.0
  contraction_weight: 0.0
