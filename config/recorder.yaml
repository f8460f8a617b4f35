# recorder node: rosbag2 MCAP bag of the run (topics default to cert_mppi_ros.ros.topics.RECORDED plus /clock and /rosout).
recorder:
  ros__parameters:
    output: ""                # empty: bags/run_<UTC time>
    flush_period: 0.5         # s: a crash loses at most this much
    compression: zstd
    fsync: false
