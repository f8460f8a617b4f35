"""Messages <-> arrays, for both benchmarks (the only place that knows the field layout; ``docs/ros.md``).

State in ``nav_msgs/Odometry`` (``header.frame_id`` = world frame, ``child_frame_id`` = body frame):

=========  ==========================================  =============================================
benchmark  state                                       fields
=========  ==========================================  =============================================
bicycle    [p_x, p_y, psi, v]  (m, m, rad, m/s)         pose.position.x, .y; yaw of pose.orientation;
                                                       twist.linear.x (body-frame forward speed)
duffing    [q, q_dot]  (m, m/s)                         pose.position.x; twist.linear.x
=========  ==========================================  =============================================

Covariance: the (n, n) state covariance is split over ``pose.covariance`` (6x6 row-major over x, y, z,
roll, pitch, yaw) and ``twist.covariance`` (over vx, vy, vz, wx, wy, wz): bicycle p_x, p_y, psi -> pose
rows 0, 1, 5 and v -> twist row 0; duffing q -> pose row 0 and q_dot -> twist row 0. Cross-covariances
between a pose and a twist entry have no place in Odometry and are dropped; unused diagonal entries are 0.

Vectors (control, extrinsic input, residual) travel as ``geometry_msgs/Vector3Stamped``: components
x, y, z hold the first up-to-three entries (bicycle control [delta rad, a m/s^2], xi [mu, wind m/s];
duffing control [u], xi [a_w]); unused components are 0. Jazzy's common interfaces have no Ackermann
message; Vector3Stamped is stamped (needed for lockstep and staleness checks) and neutral.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from nav_msgs.msg import Odometry, Path
from visualization_msgs.msg import Marker, MarkerArray

# the readers are ROS-free (the bag tools use them too): core.messages; re-exported here
from cert_mppi_ros.core import messages
from cert_mppi_ros.core.errors import ConfigError, NonFiniteError, ShapeError
from cert_mppi_ros.core.messages import (
    OdometryLayout,
    covariance_blocks,
    write_odometry_state,
    yaw_to_quaternion,
)
from cert_mppi_ros.core.messages import array_from_vector as array_from_vector
from cert_mppi_ros.core.messages import points_from_path as points_from_path
from cert_mppi_ros.core.messages import quaternion_to_yaw as quaternion_to_yaw
from cert_mppi_ros.core.messages import seconds_to_ns as seconds_to_ns
from cert_mppi_ros.core.messages import stamp_to_ns as stamp_to_ns
from cert_mppi_ros.core.messages import unwrap_to as unwrap_to
from cert_mppi_ros.plants.benchmark import get_benchmark


def odometry_layout(benchmark: str | OdometryLayout) -> OdometryLayout:
    """The Odometry layout of a benchmark (its record's ``odometry``), or ``benchmark`` if it is one."""
    return benchmark if isinstance(benchmark, OdometryLayout) else get_benchmark(benchmark).odometry


def state_from_odometry(msg: Any, benchmark: str | OdometryLayout) -> np.ndarray:
    """The state (n,) an Odometry message carries (:func:`cert_mppi_ros.core.messages.state_from_odometry`)."""
    return messages.state_from_odometry(msg, odometry_layout(benchmark))


def covariance_from_odometry(msg: Any, benchmark: str | OdometryLayout) -> np.ndarray:
    """The (n, n) state covariance of an Odometry message (cross pose/twist terms are 0)."""
    return messages.covariance_from_odometry(msg, odometry_layout(benchmark))


LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}
LEVEL_NAMES = {v: k for k, v in LEVELS.items()}


# -- time -----------------------------------------------------------------------------------------
def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> ``builtin_interfaces/Time``."""
    ns = int(ns)
    if not 0 <= ns < 2**31 * 1_000_000_000:
        raise ConfigError(f"stamp {ns} ns must be in [0, 2^31 s) (builtin_interfaces/Time.sec is int32)")
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


# -- angles ----------------------------------------------------------------------------------------
# -- odometry -------------------------------------------------------------------------------------
def odometry_from_state(
    state: np.ndarray,
    stamp_ns: int,
    benchmark: str,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    covariance: np.ndarray | None = None,
) -> Odometry:
    """An Odometry message for state (n,) at ``stamp_ns``, with an optional (n, n) covariance."""
    layout = odometry_layout(benchmark)
    n = layout.state_dim
    state = np.asarray(state, dtype=float).reshape(-1)
    if state.shape != (n,):
        raise ShapeError(f"{benchmark} state: expected shape ({n},), got {state.shape}")
    if not np.isfinite(state).all():
        raise NonFiniteError(f"{benchmark} state {state.tolist()} is not finite")
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    write_odometry_state(msg, state, layout)
    if covariance is not None:
        cov = np.asarray(covariance, dtype=float)
        if cov.shape != (n, n):
            raise ShapeError(f"{benchmark} covariance: expected shape ({n}, {n}), got {cov.shape}")
        if not np.isfinite(cov).all():
            raise NonFiniteError(f"{benchmark} covariance is not finite")
        pose_cov, twist_cov = covariance_blocks(cov, layout)
        msg.pose.covariance = pose_cov.reshape(-1)
        msg.twist.covariance = twist_cov.reshape(-1)
    return msg


# -- vectors ----------------------------------------------------------------------------------------
def vector_from_array(
    values: np.ndarray | Sequence[float], stamp_ns: int, frame_id: str = ""
) -> Vector3Stamped:
    """A Vector3Stamped holding up to 3 finite values in x, y, z (the rest 0)."""
    values = np.asarray(values, dtype=float).reshape(-1)
    if not 1 <= values.size <= 3:
        raise ShapeError(f"vector: expected 1 to 3 values, got shape {values.shape}")
    if not np.isfinite(values).all():
        raise NonFiniteError(f"vector {values.tolist()} is not finite")
    padded = np.zeros(3)
    padded[: values.size] = values
    msg = Vector3Stamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in padded)
    return msg


# -- paths ------------------------------------------------------------------------------------------
def path_from_points(
    points: np.ndarray, stamp_ns: int, frame_id: str = "odom", headings: np.ndarray | None = None
) -> Path:
    """A nav_msgs/Path through (P, 2) points [m]; ``headings`` (P,) [rad] default to the chord directions."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ShapeError(f"path points: expected shape (P, 2), got {points.shape}")
    if headings is None:
        d = np.diff(points, axis=0)
        headings = np.arctan2(d[:, 1], d[:, 0]) if len(points) > 1 else np.zeros(1)
        headings = np.append(headings, headings[-1]) if len(points) > 1 else headings
    msg = Path()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    poses = []
    for (x, y), yaw in zip(points, np.asarray(headings, dtype=float), strict=True):
        pose = PoseStamped()
        pose.header = msg.header
        pose.pose.position.x, pose.pose.position.y = float(x), float(y)
        qx, qy, qz, qw = yaw_to_quaternion(float(yaw))
        pose.pose.orientation.x, pose.pose.orientation.y = qx, qy
        pose.pose.orientation.z, pose.pose.orientation.w = qz, qw
        poses.append(pose)
    msg.poses = poses
    return msg


def path_from_states(states: np.ndarray, stamp_ns: int, benchmark: str, frame_id: str = "odom") -> Path:
    """A predicted trajectory (T, n) as a Path: the record's planar position with its heading (the
    odometry's ``yaw`` entry; bicycle (p_x, p_y), psi), or a plant without a position's phase plane of its
    first two states with no heading (Duffing (q, q_dot))."""
    record = get_benchmark(benchmark)
    states = np.asarray(states, dtype=float)
    planar = list(record.position_states or (0, 1))
    heading = record.heading_state
    headings = states[:, heading] if heading is not None else np.zeros(len(states))
    return path_from_points(states[:, planar], stamp_ns, frame_id, headings=headings)


def rollout_markers(
    rollouts: np.ndarray, stamp_ns: int, frame_id: str = "odom", namespace: str = "rollouts"
) -> MarkerArray:
    """Sampled rollouts (K, T, 2) of planar points as K LINE_STRIP markers (ids 0..K-1, replaced each time)."""
    rollouts = np.asarray(rollouts, dtype=float)
    if rollouts.ndim != 3 or rollouts.shape[2] != 2:
        raise ShapeError(f"rollouts: expected shape (K, T, 2), got {rollouts.shape}")
    from geometry_msgs.msg import Point

    stamp = ns_to_stamp(stamp_ns)
    markers = []
    for k, line in enumerate(rollouts):
        marker = Marker()
        marker.header.stamp = stamp
        marker.header.frame_id = frame_id
        marker.ns = namespace
        marker.id = k
        marker.type = Marker.LINE_STRIP
        marker.action = Marker.ADD
        marker.pose.orientation.w = 1.0
        marker.scale.x = 0.03
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = 0.2, 0.5, 1.0, 0.25
        marker.points = [
            Point(x=float(x), y=float(y), z=0.0) for x, y in line if np.isfinite(x) and np.isfinite(y)
        ]
        markers.append(marker)
    return MarkerArray(markers=markers)


# -- diagnostics ---------------------------------------------------------------------------------
def make_status(
    name: str, level: str, message: str, values: dict[str, object] | None = None, hardware_id: str = ""
) -> DiagnosticStatus:
    """A DiagnosticStatus with ``level`` one of OK, WARN, ERROR, STALE and string key-values."""
    if level not in LEVELS:
        raise ConfigError(f"diagnostic level={level!r}: expected one of {tuple(LEVELS)}")
    status = DiagnosticStatus()
    status.level = bytes([LEVELS[level]])
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=str(k), value=_format_value(v)) for k, v in (values or {}).items()]
    return status


def status_level(status: DiagnosticStatus) -> str:
    """'OK', 'WARN', 'ERROR' or 'STALE' of a DiagnosticStatus (rclpy gives the level as one byte)."""
    level = status.level
    value = level[0] if isinstance(level, bytes | bytearray) else int(level)
    return LEVEL_NAMES.get(value, f"UNKNOWN({value})")


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """The key-values of a DiagnosticStatus as a dict."""
    return {kv.key: kv.value for kv in status.values}


def _format_value(value: object) -> str:
    if isinstance(value, float | np.floating):
        return f"{float(value):.6g}"
    return str(value)


MAX_SPEED = 40.0  # [m/s] the fastest speed any node believes or commands (the plants' parameter bound)


def twist_from_command(
    command: np.ndarray, speed: float | None, period: float, plant: Any, stamp_ns: int, frame_id: str
) -> Any:
    """geometry_msgs/TwistStamped for Nav2-style bases from a bicycle command (delta [rad], a [m/s^2]):
    ``linear.x`` = the speed to reach after ``period`` s, ``max(0, v + a period)`` [m/s], ``angular.z`` =
    that speed times tan(delta) / L [rad/s]. ``speed`` None (a stop, or unknown): a zero twist."""
    from geometry_msgs.msg import TwistStamped

    msg = TwistStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    if speed is not None and np.isfinite(speed):
        delta, accel = float(command[0]), float(command[1])
        target = min(MAX_SPEED, max(0.0, float(speed) + accel * period))
        msg.twist.linear.x = target
        msg.twist.angular.z = target * float(np.tan(delta)) / float(plant.params.wheelbase)
    return msg
