# estimator node: the certified Koopman predictor as a Kalman filter in lifted coordinates.
estimator:
  ros__parameters:
    use_sim_time: true        # time from the plant's /clock
    benchmark: bicycle
    model_path: ""            # empty: the shipped model (bicycle koopman_bicycle_pose.npz: pose frame, state EKF; duffing koopman_duffing.npz)
    frame_id: odom
    child_frame_id: base_link
    max_age: 1.0              # s: older measurements (relative to /clock) are dropped as stale
    plant_rate: 50.0          # Hz: measurement period 1/plant_rate, must be the Koopman model's dt (0.02 s)
    period_tolerance: 0.5     # fraction of a period: a stamp gap within it of n periods is n model steps (jitter)
    max_gap: 0.05             # s: a larger gap re-initializes the filter at the measurement (WARN); 2 periods are bridged
    nis_gate: 100.0           # state-innovation NIS (chi-square, 4 dof) above this: measurement rejected, predict only (WARN); 0: no gate
    reinit_after: 25          # consecutive rejected measurements (0.5 s) after which the filter re-initializes at the measurement
    autostart: true           # configure + activate at start-up; false: wait unconfigured for a lifecycle manager (<node>/change_state)
    thread_priority: 0        # SCHED_FIFO priority of all the node's threads from activation (0: normal; docs/ros.md, "Real-time scheduling")
    # cpu_affinity: [0]       # CPUs the threads may run on (default: unchanged)
