# certificate_monitor node: re-verify the certificates, watch the estimator residual.
certificate_monitor:
  ros__parameters:
    use_sim_time: true
    benchmark: bicycle
    models: []                # empty: the shipped koopman_<benchmark>.npz (gating)
    info_models: []           # empty: the shipped csode/icode/residual models (informational)
    reverify_period: 1.0      # s wall
    violations: 3             # consecutive residual steps above the ISS bound -> ERROR
    residual_timeout: 2.0     # s wall without residual -> WARN
    watch_residual: true
    latch_error: true
