# controller node: ICODE-MPPI (M = 1500 rollouts, T = 2 s) with the safe mode of docs/ros.md.
controller:
  ros__parameters:
    use_sim_time: true
    benchmark: bicycle
    algorithm: mppi           # mppi | pure_pursuit
    model: residual           # rollout model: nominal bicycle + the shipped ICODE residual network
    model_path: ""            # empty: the shipped default of the model
    samples: 1500
    horizon: 2.0              # s
    seed: 0
    # mode: timer             # timer (default): own clock; lockstep: the plant's grid (the demo sets it)
    # extrinsic_default: [0.9, 0.0]  # timer mode, no extrinsic topic: mu, wind [m/s]
    control_rate: 20.0        # Hz
    plant_rate: 50.0          # Hz
    reference_speed: 10.0     # m/s
    safe_speed_scale: 0.5     # safe mode: pure pursuit at half the reference speed
    brake_accel: -2.0         # m/s^2, the stop command when inputs are stale
    stop_hold_time: 0.5       # s: a stop command held this long (a stall) cannot reverse the car
    require_certificate: true # safe mode until the certificate monitor has reported OK/WARN
    max_tracking_error: 2.0   # m: safe mode while the estimate is this far off the path (0: off)
    # the vehicle (a model trained for other values is refused; docs/your_vehicle.md)
    wheelbase: 2.5            # m
    steer_limit: 0.5          # rad
    accel_min: -4.0           # m/s^2
    accel_max: 3.0            # m/s^2
    stale_timeout: 0.4        # s wall
    startup_grace: 30.0       # s wall: no stop command before the first estimate during start-up
    max_age: 1.0              # s
    frame_id: odom
    command_frame_id: base_link
    rollouts_shown: 16
    thread_priority: 0        # SCHED_FIFO priority of all the node's threads from activation (0: normal; docs/ros.md, "Real-time scheduling")
    # cpu_affinity: [0]       # CPUs the threads may run on (default: unchanged)
