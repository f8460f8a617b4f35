"""Reading ROS messages into arrays without ROS: the fields of nav_msgs/Odometry, geometry_msgs/Vector3Stamped,
nav_msgs/Path and builtin_interfaces/Time, read from any object that has them (rclpy messages in the
nodes, rosbags' deserialized messages in the bag tools). The layout is documented in
:mod:`cert_mppi_ros.ros.conversions` (which also builds messages, and needs rclpy for that) and ``docs/ros.md``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import ConfigError, NonFiniteError, ShapeError

# benchmark -> {state index: row of pose.covariance} and {state index: row of twist.covariance}
_POSE_ROWS = {"bicycle": {0: 0, 1: 1, 2: 5}, "duffing": {0: 0}}
_TWIST_ROWS = {"bicycle": {3: 0}, "duffing": {1: 0}}
STATE_DIM = {"bicycle": 4, "duffing": 2}


def _benchmark(benchmark: str) -> str:
    if benchmark not in STATE_DIM:
        raise ConfigError(f"benchmark={benchmark!r} is unknown; expected one of {tuple(STATE_DIM)}")
    return benchmark


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (anything with ``sec`` and ``nanosec``) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def seconds_to_ns(seconds: float) -> int:
    """Seconds -> nanoseconds, rounded to the nearest nanosecond (so 50 Hz steps stay exact)."""
    return int(round(float(seconds) * 1e9))


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` [rad] about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw [rad] in (-pi, pi] of a quaternion (need not be normalized, must not be zero)."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm < 1e-9:
        raise NonFiniteError(f"orientation quaternion ({x}, {y}, {z}, {w}) is zero or non-finite")
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def unwrap_to(angle: float, reference: float) -> float:
    """``angle`` shifted by a multiple of 2 pi to lie within pi of ``reference`` [rad]."""
    return reference + (angle - reference + math.pi) % (2.0 * math.pi) - math.pi


def state_from_odometry(msg: Any, benchmark: str) -> np.ndarray:
    """The state (n,) an Odometry message carries (layout in the module docstring).

    Raises :class:`NonFiniteError` naming the field when a used field is NaN or inf. The bicycle's
    heading comes back in (-pi, pi]; :func:`unwrap_to` makes it continuous.
    """
    pose, twist = msg.pose.pose, msg.twist.twist
    if _benchmark(benchmark) == "bicycle":
        q = pose.orientation
        values = {
            "pose.position.x": pose.position.x,
            "pose.position.y": pose.position.y,
            "pose.orientation": q.x + q.y + q.z + q.w,
            "twist.linear.x": twist.linear.x,
        }
        _check_fields(values)
        yaw = quaternion_to_yaw(q.x, q.y, q.z, q.w)
        return np.array([pose.position.x, pose.position.y, yaw, twist.linear.x])
    values = {"pose.position.x": pose.position.x, "twist.linear.x": twist.linear.x}
    _check_fields(values)
    return np.array([pose.position.x, twist.linear.x])


def covariance_from_odometry(msg: Any, benchmark: str) -> np.ndarray:
    """The (n, n) state covariance an Odometry message carries (cross pose/twist terms are 0)."""
    n = STATE_DIM[_benchmark(benchmark)]
    pose_cov = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
    twist_cov = np.asarray(msg.twist.covariance, dtype=float).reshape(6, 6)
    cov = np.zeros((n, n))
    for rows, block in ((_POSE_ROWS[benchmark], pose_cov), (_TWIST_ROWS[benchmark], twist_cov)):
        for i, ri in rows.items():
            for j, rj in rows.items():
                cov[i, j] = block[ri, rj]
    return cov


def _check_fields(values: dict[str, float]) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise NonFiniteError(f"field {name} is {value!r}")


def array_from_vector(msg: Any, dim: int) -> np.ndarray:
    """The first ``dim`` (1 to 3) components of a Vector3Stamped; :class:`NonFiniteError` if non-finite."""
    if not 1 <= dim <= 3:
        raise ShapeError(f"vector dim={dim}: expected 1 to 3")
    values = np.array([msg.vector.x, msg.vector.y, msg.vector.z][:dim])
    for name, value in zip("xyz", values, strict=False):
        if not math.isfinite(value):
            raise NonFiniteError(f"field vector.{name} is {float(value)!r}")
    return values


def points_from_path(msg: Any) -> np.ndarray:
    """The (P, 2) positions of a nav_msgs/Path; :class:`NonFiniteError` if any is NaN or inf."""
    points = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=float).reshape(-1, 2)
    if not np.isfinite(points).all():
        row = int(np.argwhere(~np.isfinite(points))[0][0])
        raise NonFiniteError(f"path pose {row} has a non-finite position {points[row].tolist()}")
    return points
