"""Topic names and their message types (the contract between the nodes; see ``docs/ros.md``).

The estimator and the controller use relative names (:data:`CONTROLLER`, :data:`ESTIMATOR`), so that
``-r __ns:=/car1`` moves them and ``-r odom:=/my/odom`` wires them to any vehicle. This project's own
system (the demo, replay, the tests) wires them to the absolute names below with :data:`WIRING`, which
:class:`~cert_mppi_ros.rostools.launch.Launch` applies as remappings.
"""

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
CMD_VEL = "/controller/cmd_vel"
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
    CMD_VEL: "geometry_msgs/msg/TwistStamped",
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
    CMD_VEL,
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


# -- the contract: relative names of the estimator's, controller's and monitor's inputs and outputs ----------
class CONTROLLER:
    ODOM = "odom"  # nav_msgs/Odometry: the state estimate (or any odometry)
    PLAN = "plan"  # nav_msgs/Path, transient-local or volatile
    EXTRINSIC = "extrinsic"  # geometry_msgs/Vector3Stamped xi (optional: extrinsic_default)
    VEHICLE_ODOM = "vehicle_odom"  # nav_msgs/Odometry, raw (optional: the stop's speed while odom is stale)
    CERTIFICATE = "certificate/status"  # diagnostic_msgs/DiagnosticStatus (optional unless required)
    CMD = "cmd"  # geometry_msgs/Vector3Stamped: x = steering angle [rad], y = acceleration [m/s^2]
    CMD_VEL = "cmd_vel"  # geometry_msgs/TwistStamped: linear.x = speed [m/s], angular.z = yaw rate [rad/s]
    OPTIMAL_PATH = "optimal_path"
    ROLLOUTS = "rollouts"


class ESTIMATOR:
    ODOM = "odom"  # nav_msgs/Odometry: the measured state
    CONTROL = "control_applied"  # Vector3Stamped u over [t_k-1, t_k), stamped t_k (inputs: stamped)
    CMD = "cmd"  # Vector3Stamped: the command as sent, held until the next (inputs: held)
    EXTRINSIC = "extrinsic"  # Vector3Stamped xi (optional with inputs: held)
    FILTERED = "odometry/filtered"  # nav_msgs/Odometry: the estimate
    RESIDUAL = "residual"
    INNOVATION = "innovation"


class MONITOR:
    RESIDUAL = "residual"  # Vector3Stamped: the estimator's [residual norm, innovation norm, flag]
    ODOM = "odom"  # nav_msgs/Odometry: the raw odometry (with its covariance) the prediction test checks
    CMD = "cmd"  # Vector3Stamped: the command as sent, held until the next
    EXTRINSIC = "extrinsic"  # Vector3Stamped xi as reported
    STATUS = "certificate/status"  # diagnostic_msgs/DiagnosticStatus, transient-local: the verdict


class EXCITER:
    ODOM = "odom"  # nav_msgs/Odometry: the vehicle's own odometry (best-effort or reliable publisher)
    CMD = "cmd"  # geometry_msgs/Vector3Stamped: x = steering angle [rad], y = acceleration [m/s^2]
    CMD_VEL = "cmd_vel"  # geometry_msgs/TwistStamped: linear.x = speed [m/s], angular.z = yaw rate [rad/s]
    REFERENCE = "excitation/reference"  # nav_msgs/Path, transient-local: the random reference


# node -> {relative name: absolute topic of this project's own system}
WIRING: dict[str, dict[str, str]] = {
    "estimator": {
        ESTIMATOR.ODOM: ODOM_MEASURED,
        ESTIMATOR.CONTROL: CONTROL_APPLIED,
        ESTIMATOR.CMD: COMMAND,
        ESTIMATOR.EXTRINSIC: EXTRINSIC,
        ESTIMATOR.FILTERED: ESTIMATE,
        ESTIMATOR.RESIDUAL: RESIDUAL,
        ESTIMATOR.INNOVATION: INNOVATION,
    },
    "controller": {
        CONTROLLER.ODOM: ESTIMATE,
        CONTROLLER.PLAN: REFERENCE_PATH,
        CONTROLLER.EXTRINSIC: EXTRINSIC,
        CONTROLLER.VEHICLE_ODOM: ODOM_MEASURED,
        CONTROLLER.CERTIFICATE: CERTIFICATE_STATUS,
        CONTROLLER.CMD: COMMAND,
        CONTROLLER.CMD_VEL: CMD_VEL,
        CONTROLLER.OPTIMAL_PATH: OPTIMAL_PATH,
        CONTROLLER.ROLLOUTS: ROLLOUTS,
    },
    "certificate_monitor": {
        MONITOR.RESIDUAL: RESIDUAL,
        MONITOR.STATUS: CERTIFICATE_STATUS,
        MONITOR.ODOM: ODOM_MEASURED,
        MONITOR.CMD: COMMAND,
        MONITOR.EXTRINSIC: EXTRINSIC,
    },
}


def remap_args(node: str) -> list[str]:
    """``-r name:=topic`` arguments that wire ``node`` into this project's own system."""
    out: list[str] = []
    for name, topic in WIRING.get(node, {}).items():
        out += ["-r", f"{name}:={topic}"]
    return out
