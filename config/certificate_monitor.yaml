# certificate_monitor node: re-verify the certificates, watch the estimator residual.
certificate_monitor:
  ros__parameters:
    use_sim_time: true
    benchmark: bicycle
    models: []                # empty: the model the estimator runs by default (bicycle koopman_bicycle_pose.npz, duffing koopman_duffing.npz; gating)
    info_models: []           # empty: the shipped csode/icode/residual models (informational)
    reverify_period: 1.0      # s wall
    violations: 3             # consecutive residual steps above the ISS bound -> ERROR
    residual_timeout: 2.0     # s without residual, or with residuals but none checked (all resets/rejections) -> WARN
    window: 50                # residual RMS window T [steps]; also the window of max_gated
    max_gated: 5              # this many of the last `window` measurements rejected by the estimator's gate -> ERROR
    max_resets: 3             # more estimator re-initializations than this within reset_window -> ERROR
    reset_window: 5.0         # s of stamps
    status_period: 1.0        # s wall: /diagnostics and /certificate/status republished this often
    watch_residual: true
    latch_error: true
    autostart: true           # configure + activate at start-up; false: wait unconfigured for a lifecycle manager (<node>/change_state)
    thread_priority: 0        # SCHED_FIFO priority of all the node's threads from activation (0: normal; docs/ros.md, "Real-time scheduling")
    # cpu_affinity: [0]       # CPUs the threads may run on (default: unchanged)
