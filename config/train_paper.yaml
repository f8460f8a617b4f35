# Paper-scale training configuration of the neural models (`cert-mppi train MODEL --config config/train_paper.yaml`)
# for the paper-scale datasets (`cert-mppi dataset ... --trajectories 8000 --duration 30`). Its measured
# time is in docs/neural.md. `common` applies to every model, then the model's own section.
common:
  seed: 0
  # a budget in optimizer steps (issue 19): 12 "epochs" of 250 full batches drawn with replacement = 3000
  # steps, 3.1 million windows (2.8 passes over the 1.1 million), validated every 250 steps on a fixed subset
  epochs: 12
  steps_per_epoch: 250
  val_max_windows: 16384
  batch_size: 1024
  learning_rate: 0.003
  lr_final_fraction: 0.05
  grad_clip: 1.0
  horizon: 25          # 0.5 s rollout windows at 50 Hz
  stride: 10
  val_fraction: 0.0625 # 500 of 8000 trajectories held out
  patience: 4          # epochs (1000 steps) without a 0.1 % better held-out loss
  min_delta: 0.001
  eval_horizon: 100    # 2 s open-loop metric
  threads: 1           # more threads oversubscribe a shared 2-core machine (measured: see docs/neural.md)
node:
  hidden: [128, 128]
  compile: true        # the RK4 training step compiled: measured 2.35x faster per step (docs/neural.md)
residual:
  hidden: [16, 16]     # the MPPI budget (docs/mppi.md) sets 2 x 16 whatever the data size
  compile: true
  epochs: 36           # 9000 steps: every model was still improving at 3000, and its step is 3x cheaper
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
