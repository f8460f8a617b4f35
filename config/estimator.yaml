# estimator node: the certified Koopman predictor as a Kalman filter in lifted coordinates.
estimator:
  ros__parameters:
    use_sim_time: true        # time from the plant's /clock
    benchmark: bicycle
    model_path: ""            # empty: the shipped cert_mppi_ros/models/koopman_<benchmark>.npz
    frame_id: odom
    child_frame_id: base_link
    max_age: 1.0              # s: older measurements (relative to /clock) are dropped as stale
