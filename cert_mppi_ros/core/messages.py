"""Reading ROS messages into arrays without ROS: the fields of nav_msgs/Odometry, geometry_msgs/Vector3Stamped,
nav_msgs/Path and builtin_interfaces/Time, read from any object that has them (rclpy messages in the
nodes, rosbags' deserialized messages in the bag tools). The layout is documented in
:mod:`cert_mppi_ros.ros.conversions` (which also builds messages, and needs rclpy for that) and ``docs/ros.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, NonFiniteError, ShapeError

# an Odometry field a state entry can travel in -> (part, row of that part's 6x6 covariance)
ODOMETRY_FIELDS: dict[str, tuple[str, int]] = {
    "position.x": ("pose", 0),
    "position.y": ("pose", 1),
    "position.z": ("pose", 2),
    "yaw": ("pose", 5),  # of pose.orientation, about z
    "linear.x": ("twist", 0),
    "linear.y": ("twist", 1),
    "linear.z": ("twist", 2),
    "angular.z": ("twist", 5),
}


@dataclass(frozen=True)
class OdometryLayout:
    """Where each state entry travels in ``nav_msgs/Odometry``: ``fields[i]`` is a key of
    :data:`ODOMETRY_FIELDS` (``position.*`` and ``yaw`` in ``pose.pose``, ``linear.*``/``angular.z`` in
    ``twist.twist``). A plant's record (:class:`cert_mppi_ros.plants.benchmark.Benchmark`) holds its layout;
    the functions below read and write any layout, so a new plant is a new record, not a new branch."""

    fields: tuple[str, ...]

    def __post_init__(self) -> None:
        unknown = [f for f in self.fields if f not in ODOMETRY_FIELDS]
        if unknown or not self.fields or len(set(self.fields)) != len(self.fields):
            raise ConfigError(
                f"odometry layout fields={self.fields!r}: expected distinct names of {tuple(ODOMETRY_FIELDS)}"
            )

    @property
    def state_dim(self) -> int:
        return len(self.fields)

    def rows(self, part: str) -> dict[int, int]:
        """{state index: covariance row} of the entries in ``part`` ('pose' or 'twist')."""
        return {i: ODOMETRY_FIELDS[f][1] for i, f in enumerate(self.fields) if ODOMETRY_FIELDS[f][0] == part}


def _field_holder(msg: Any, name: str) -> tuple[Any, str]:
    """(object, attribute) of field ``name`` (not ``yaw``) in an Odometry message."""
    group, axis = name.split(".")
    pose, twist = msg.pose.pose, msg.twist.twist
    return {"position": pose.position, "linear": twist.linear, "angular": twist.angular}[group], axis


def _message_field(name: str) -> str:
    group = name.split(".")[0]
    return f"{'pose' if group == 'position' else 'twist'}.{name}"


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


def state_from_odometry(msg: Any, layout: OdometryLayout) -> np.ndarray:
    """The state (n,) an Odometry message carries in ``layout``.

    Raises :class:`NonFiniteError` naming the field when a used field is NaN or inf. A heading (``yaw``)
    comes back in (-pi, pi]; :func:`unwrap_to` makes it continuous.
    """
    q = msg.pose.pose.orientation
    values: dict[str, float] = {}  # message field -> value, read once (a node callback's hot path)
    for name in layout.fields:
        if name == "yaw":
            values["pose.orientation"] = q.x + q.y + q.z + q.w
        else:
            holder, axis = _field_holder(msg, name)
            values[_message_field(name)] = float(getattr(holder, axis))
    _check_fields(values)
    return np.array(
        [
            quaternion_to_yaw(q.x, q.y, q.z, q.w) if name == "yaw" else values[_message_field(name)]
            for name in layout.fields
        ]
    )


def write_odometry_state(msg: Any, state: np.ndarray, layout: OdometryLayout) -> None:
    """Set the fields of ``layout`` in Odometry ``msg`` from ``state`` (n,) (the orientation stays the
    identity when the layout has no ``yaw``)."""
    msg.pose.pose.orientation.w = 1.0
    for name, value in zip(layout.fields, state, strict=True):
        if name == "yaw":
            o = msg.pose.pose.orientation
            o.x, o.y, o.z, o.w = yaw_to_quaternion(float(value))
        else:
            holder, axis = _field_holder(msg, name)
            setattr(holder, axis, float(value))


def covariance_from_odometry(msg: Any, layout: OdometryLayout) -> np.ndarray:
    """The (n, n) state covariance an Odometry message carries in ``layout`` (cross pose/twist terms are 0)."""
    n = layout.state_dim
    cov = np.zeros((n, n))
    for part in ("pose", "twist"):
        block = np.asarray(getattr(msg, part).covariance, dtype=float).reshape(6, 6)
        rows = layout.rows(part)
        for i, ri in rows.items():
            for j, rj in rows.items():
                cov[i, j] = block[ri, rj]
    return cov


def covariance_blocks(cov: np.ndarray, layout: OdometryLayout) -> tuple[np.ndarray, np.ndarray]:
    """The 6x6 pose and twist covariance blocks that carry the (n, n) state covariance ``cov``."""
    blocks = []
    for part in ("pose", "twist"):
        block = np.zeros((6, 6))
        rows = layout.rows(part)
        for i, ri in rows.items():
            for j, rj in rows.items():
                block[ri, rj] = cov[i, j]
        blocks.append(block)
    return blocks[0], blocks[1]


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
