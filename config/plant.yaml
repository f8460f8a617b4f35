# plant node (`ros2 run cert_mppi_ros plant --ros-args --params-file config/plant.yaml`).
# The double lane change of benchmark 1: friction 0.9 -> 0.3 at t = 5 s, 3 m/s lateral wind, 10 m/s.
plant:
  ros__parameters:
    benchmark: bicycle
    wheelbase: 2.5            # m: the simulated vehicle (the controller takes the same parameters)
    steer_limit: 0.5          # rad
    accel_min: -4.0           # m/s^2
    accel_max: 3.0            # m/s^2
    mode: lockstep            # lockstep (deterministic) | realtime (wall-clock 50 Hz)
    rate: 50.0                # Hz
    control_rate: 20.0        # Hz, the controller's grid (lockstep waits for those commands)
    duration: 12.0            # s
    speed: 10.0               # m/s
    mu_before: 0.9
    mu_after: 0.3
    drop_time: 5.0            # s
    wind: 3.0                 # m/s
    seed: 0                   # measurement noise
    frame_id: odom
    child_frame_id: base_link
    command_frame_id: base_link
    thread_priority: 0        # SCHED_FIFO priority of all the node's threads from activation (0: normal; docs/ros.md, "Real-time scheduling")
    # cpu_affinity: [0]       # CPUs the threads may run on (default: unchanged)
