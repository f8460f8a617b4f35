certificate_monitor:
  ros__parameters:
    autostart: false
    benchmark: bicycle
    info_models: []
    latch_error: true
    max_gated: 5
    max_resets: 3
    models: []
    reset_window: 5.0
    residual_timeout: 2.0
    reverify_period: 1.0
    rollout_model: ''
    status_period: 1.0
    thread_priority: 0
    use_sim_time: true
    violations: 3
    watch_residual: true
    window: 50
controller:
  ros__parameters:
    accel_max: 3.0
    accel_min: -4.0
    algorithm: mppi
    autostart: false
    benchmark: bicycle
    brake_accel: -2.0
    command_frame_id: base_link
    compile: true
    control_rate: 20.0
    frame_id: odom
    horizon: 2.0
    max_age: 1.0
    max_tracking_error: 2.0
    mode: lockstep
    model: residual
    model_path: ''
    plant_rate: 50.0
    reference_speed: 10.0
    require_certificate: true
    rollouts_shown: 16
    safe_speed_scale: 0.5
    samples: 1500
    seed: 0
    stale_timeout: 0.4
    startup_grace: 30.0
    steer_limit: 0.5
    stop_hold_time: 0.5
    thread_priority: 0
    use_sim_time: true
    wheelbase: 2.5
estimator:
  ros__parameters:
    autostart: false
    benchmark: bicycle
    child_frame_id: base_link
    frame_id: odom
    max_age: 1.0
    max_gap: 0.05
    model_path: ''
    nis_gate: 100.0
    period_tolerance: 0.5
    plant_rate: 50.0
    reinit_after: 25
    thread_priority: 0
    use_sim_time: true
plant:
  ros__parameters:
    accel_max: 3.0
    accel_min: -4.0
    benchmark: bicycle
    child_frame_id: base_link
    command_frame_id: base_link
    control_rate: 20.0
    drop_time: 5.0
    duration: 3.0
    frame_id: odom
    mode: lockstep
    mu_after: 0.3
    mu_before: 0.9
    rate: 50.0
    seed: 0
    speed: 10.0
    start_delay: 1.5
    steer_limit: 0.5
    thread_priority: 0
    wait_for:
    - /plant/odom_measured:2
    - /plant/extrinsic:3
    - /plant/control_applied:2
    - /plant/odom_true:1
    - /clock:4
    - /reference/path:2
    wheelbase: 2.5
    wind: 3.0
recorder:
  ros__parameters:
    compression: zstd
    flush_period: 0.5
    fsync: false
    output: bags/reference_bicycle
    thread_priority: 0
