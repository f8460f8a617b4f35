"""Controllers that run on arrays (no rclpy): simple baselines here; ICODE-MPPI in :mod:`cert_mppi_ros.mppi`."""
