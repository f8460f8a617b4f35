# exciter node: record informative data on a real vehicle (docs/exciter.md). A real run needs a safety
# driver and an open area the geofence fits in. Remap odom/cmd to the vehicle's topics:
#   exciter --ros-args --params-file config/exciter.yaml -r odom:=/vehicle/odom -r cmd:=/vehicle/cmd
exciter:
  ros__parameters:
    duration: 360.0           # s wall of excitation from the first command; then brake to rest and hold
    seed: 0                   # reference, speed profile and dither (same seed: same run)
    # safety limits (every command is clipped to them)
    min_speed: 3.0            # m/s, lowest target speed
    max_speed: 12.0           # m/s, highest target speed; above it the command brakes
    max_accel: 1.5            # m/s^2
    max_decel: 3.0            # m/s^2, also the stop's braking
    max_lateral_accel: 4.0    # m/s^2: v^2 * curvature of the reference, v^2 tan(steering) / wheelbase
    steer_limit: 0.5          # rad
    geofence_radius: 150.0    # m around the start position (>= 3 max_speed^2 / max_lateral_accel + 20 m)
    max_tracking_error: 10.0  # m from the reference: stop
    # the vehicle and the driving
    wheelbase: 2.5            # m, the vehicle's
    lookahead_time: 0.6       # s: pure pursuit looks min_lookahead + lookahead_time * v ahead
    min_lookahead: 4.0        # m
    speed_gain: 0.8           # 1/s
    steer_dither: 0.03        # rad amplitude (0: none)
    accel_dither: 0.4         # m/s^2 amplitude (0: none)
    dither_hold_min: 0.5      # s a dither level is held, at least
    dither_hold_max: 2.0      # s, at most
    dither_transition: 0.2    # s ramp between dither levels (the band limit)
    speed_hold_min: 4.0       # s between target speed changes, at least
    speed_hold_max: 12.0      # s, at most
    curvature_distance_min: 15.0  # m between curvature knots of the reference, at least
    curvature_distance_max: 60.0  # m, at most
    geofence_margin: 5.0      # m between the reference's farthest point and the geofence
    path_spacing: 0.5         # m between reference samples
    projection_window: 40.0   # m of arc length ahead searched by the local projection
    stop_ramp_time: 0.8       # s: the stop brakes at v / stop_ramp_time near rest (>= 4 x the brake's lag)
    # the node
    command_rate: 20.0        # Hz wall
    odom_timeout: 0.3         # s wall without odometry: brake to rest and hold
    resume_after_stale: false # false: a stale episode ends the run (restart the node); true: resume
    frame_id: odom            # frame of the odometry (and of the published reference)
    command_frame_id: base_link
    reference_spacing: 1.0    # m between poses of excitation/reference
    diagnostics_period: 1.0   # s
    thread_priority: 0        # SCHED_FIFO priority of all the node's threads from activation (0: normal; docs/ros.md, "Real-time scheduling")
    # cpu_affinity: [0]       # CPUs the threads may run on (default: unchanged)
