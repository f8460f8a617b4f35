"""ROS plumbing shared by the nodes: QoS, topic names, parameters, runtime, diagnostics, message
conversions, input gating, lifecycle. Imports rclpy."""
