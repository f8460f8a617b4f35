"""Data and bag I/O: dataset shards with manifests (no rclpy)."""
