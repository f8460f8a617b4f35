"""Numerical core shared by every model, plant and controller (numpy and torch, never rclpy)."""
