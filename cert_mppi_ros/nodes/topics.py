"""Default topic names and their message types (the contract between the nodes; see ``docs/ros.md``)."""

from __future__ import annotations

CLOCK = "/clock"
ODOM_TRUE = "/plant/odom_true"
ODOM_MEASURED = "/plant/odom_measured"
EXTRINSIC = "/plant/extrinsic"
CONTROL_APPLIED = "/plant/control_applied"
REFERENCE_PATH = "/reference/path"
ESTIMATE = "/estimator/odom"
RESIDUAL = "/estimator/residual"
INNOVATION = "/estimator/innovation"
COMMAND = "/controller/command"
OPTIMAL_PATH = "/controller/optimal_path"
ROLLOUTS = "/controller/rollouts"
CERTIFICATE_STATUS = "/certificate/status"
DIAGNOSTICS = "/diagnostics"

# topic -> ROS type, as ``pkg/msg/Type``
TYPES: dict[str, str] = {
    CLOCK: "rosgraph_msgs/msg/Clock",
    ODOM_TRUE: "nav_msgs/msg/Odometry",
    ODOM_MEASURED: "nav_msgs/msg/Odometry",
    EXTRINSIC: "geometry_msgs/msg/Vector3Stamped",
    CONTROL_APPLIED: "geometry_msgs/msg/Vector3Stamped",
    REFERENCE_PATH: "nav_msgs/msg/Path",
    ESTIMATE: "nav_msgs/msg/Odometry",
    RESIDUAL: "geometry_msgs/msg/Vector3Stamped",
    INNOVATION: "geometry_msgs/msg/Vector3Stamped",
    COMMAND: "geometry_msgs/msg/Vector3Stamped",
    OPTIMAL_PATH: "nav_msgs/msg/Path",
    ROLLOUTS: "visualization_msgs/msg/MarkerArray",
    CERTIFICATE_STATUS: "diagnostic_msgs/msg/DiagnosticStatus",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
}

# latched (transient local) topics: a late subscriber gets the last message
LATCHED = frozenset({REFERENCE_PATH, CERTIFICATE_STATUS})

# what the demo records, and what a replay needs (inputs of the estimator and controller + their outputs)
RECORDED = (
    ODOM_TRUE,
    ODOM_MEASURED,
    EXTRINSIC,
    CONTROL_APPLIED,
    REFERENCE_PATH,
    ESTIMATE,
    RESIDUAL,
    INNOVATION,
    COMMAND,
    OPTIMAL_PATH,
    CERTIFICATE_STATUS,
    DIAGNOSTICS,
)


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Type`` (or ``pkg/Type``), imported on demand."""
    import importlib

    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"message type {msgtype!r}: expected 'package/msg/Type'")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise ValueError(f"message type {msgtype!r} is not installed") from None
