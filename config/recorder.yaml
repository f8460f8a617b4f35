# recorder node: rosbag2 MCAP bag of the run (topics default to cert_mppi_ros.ros.topics.RECORDED plus /clock and /rosout).
recorder:
  ros__parameters:
    output: ""                # empty: bags/run_<UTC time>
    flush_period: 0.5         # s: a crash loses at most this much
    compression: zstd
    fsync: false
    thread_priority: 0        # SCHED_FIFO priority of all the node's threads from activation (0: normal; docs/ros.md, "Real-time scheduling")
    # cpu_affinity: [0]       # CPUs the threads may run on (default: unchanged)
