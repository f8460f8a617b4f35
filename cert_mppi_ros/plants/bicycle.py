r"""Kinematic bicycle with friction-limited tyres and lateral wind drift (benchmark 1).

State ``x = [p_x, p_y, psi, v]`` (m, m, rad, m/s), control ``u = [delta, a]`` (steering angle rad,
longitudinal acceleration command m/s^2), extrinsic input ``xi = [mu, wind]`` (tyre-road friction
coefficient, dimensionless in [0.3, 0.9]; lateral wind speed m/s, |wind| <= 6, positive towards the
vehicle's left).

Equations (all forces per unit mass)::

    a_lat,cmd = v^2 tan(delta) / L                    lateral acceleration the steering asks for
    a_lat     = mu g tanh(a_lat,cmd / (mu g))          tyre saturation: |a_lat| < mu g
    a_lon     = mu g tanh(a / (mu g)) - c_d v          traction/braking limit and a rolling drag
    v_wind    = k_w * wind                              lateral drift velocity caused by the wind

    dp_x/dt = v cos(psi) - v_wind sin(psi)
    dp_y/dt = v sin(psi) + v_wind cos(psi)
    dpsi/dt = a_lat / max(v, v_min)   (= v tan(delta)/L while the tyres are far from saturation)
    dv/dt   = a_lon

The smooth ``tanh`` saturation keeps the vector field differentiable (the neural ODEs are trained
on it, MPPI rolls it out) while making the friction limit bind: with mu = 0.3 no command produces more
than 2.94 m/s^2 of lateral or longitudinal acceleration. ``v_min`` (0.5 m/s) guards the yaw-rate
division at stand-still (below it the yaw rate is ``a_lat / v_min``, which is tiny because ``a_lat``
scales with v^2). Controls are clipped to their limits before use.

Parameters (defaults): wheelbase L = 2.5 m, g = 9.81 m/s^2, c_d = 0.02 1/s, k_w = 0.05 (6 m/s of
wind gives 0.3 m/s of lateral drift), delta in [-0.5, 0.5] rad, a in [-4, 3] m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.arrays import check_positive, namespace
from ..core.dynamics import Array
from ..core.errors import ConfigError

FRICTION_RANGE = (0.3, 0.9)
WIND_LIMIT = 6.0


@dataclass(frozen=True)
class BicycleParams:
    """Physical parameters of :class:`KinematicBicycle` (SI units)."""

    wheelbase: float = 2.5
    gravity: float = 9.81
    drag: float = 0.02
    wind_gain: float = 0.05
    min_speed: float = 0.5
    steer_limit: float = 0.5
    accel_min: float = -4.0
    accel_max: float = 3.0

    def __post_init__(self) -> None:
        for name in ("wheelbase", "gravity", "min_speed", "steer_limit"):
            check_positive(name, getattr(self, name))
        if not (self.drag >= 0 and np.isfinite(self.drag)):
            raise ConfigError(f"drag={self.drag!r} must be finite and >= 0")
        if not (np.isfinite(self.wind_gain) and self.wind_gain >= 0):
            raise ConfigError(f"wind_gain={self.wind_gain!r} must be finite and >= 0")
        if not (self.accel_min < 0 < self.accel_max):
            raise ConfigError(f"accel limits [{self.accel_min}, {self.accel_max}] must satisfy min < 0 < max")


class KinematicBicycle:
    """Batched kinematic bicycle; implements :class:`~cert_mppi_ros.core.dynamics.ContinuousDynamics`."""

    name = "bicycle"
    state_dim = 4
    control_dim = 2
    extrinsic_dim = 2
    state_names = ("p_x", "p_y", "psi", "v")
    state_units = ("m", "m", "rad", "m/s")
    control_names = ("delta", "a")
    extrinsic_names = ("mu", "wind")
    extrinsic_low = np.array([FRICTION_RANGE[0], -WIND_LIMIT])
    extrinsic_high = np.array([FRICTION_RANGE[1], WIND_LIMIT])

    def __init__(self, params: BicycleParams | None = None) -> None:
        self.params = params or BicycleParams()
        p = self.params
        self.control_low = np.array([-p.steer_limit, p.accel_min])
        self.control_high = np.array([p.steer_limit, p.accel_max])

    def clip_control(self, control: Array) -> Array:
        """Clip (B, 2) controls to the steering and acceleration limits."""
        xp = namespace(control)
        p = self.params
        delta = xp.clip(control[..., 0], -p.steer_limit, p.steer_limit)
        accel = xp.clip(control[..., 1], p.accel_min, p.accel_max)
        return xp.stack([delta, accel], -1)

    error_names = ("longitudinal", "lateral", "psi", "v")

    def state_error(self, state: Array, predicted: Array) -> Array:
        """``state - predicted`` (..., 4) in the predicted vehicle's frame: [longitudinal, lateral] position
        error [m] (rotated by the predicted heading), the heading error wrapped to [-pi, pi) [rad], and the
        speed error [m/s]: independent of where the world's origin is and how it is rotated."""
        xp = namespace(state)
        dx, dy = state[..., 0] - predicted[..., 0], state[..., 1] - predicted[..., 1]
        cos_psi, sin_psi = xp.cos(predicted[..., 2]), xp.sin(predicted[..., 2])
        dpsi = (state[..., 2] - predicted[..., 2] + np.pi) % (2 * np.pi) - np.pi
        return xp.stack(
            [
                cos_psi * dx + sin_psi * dy,
                -sin_psi * dx + cos_psi * dy,
                dpsi,
                state[..., 3] - predicted[..., 3],
            ],
            -1,
        )

    def error_std(self, measurement_std: Array) -> np.ndarray:
        """The odometry noise std (4,) of [p_x, p_y, psi, v] in :meth:`state_error`'s coordinates: the larger
        position std for both position entries (a rotation keeps an isotropic std; a bound otherwise)."""
        std = np.asarray(measurement_std, dtype=float).reshape(-1)
        position = max(std[0], std[1])
        return np.array([position, position, std[2], std[3]])

    def derivative(self, time: Array | float, state: Array, control: Array, extrinsic: Array) -> Array:
        """``dx/dt`` (B, 4) for state (B, 4), control (B, 2), extrinsic (B, 2); ``time`` is unused."""
        del time
        xp = namespace(state)
        p = self.params
        psi, v = state[..., 2], state[..., 3]
        delta = xp.clip(control[..., 0], -p.steer_limit, p.steer_limit)
        accel = xp.clip(control[..., 1], p.accel_min, p.accel_max)
        mu, wind = extrinsic[..., 0], extrinsic[..., 1]
        grip = mu * p.gravity
        lateral = grip * xp.tanh(v * v * xp.tan(delta) / (p.wheelbase * grip))
        longitudinal = grip * xp.tanh(accel / grip) - p.drag * v
        drift = p.wind_gain * wind
        cos_psi, sin_psi = xp.cos(psi), xp.sin(psi)
        yaw_rate = lateral / xp.clip(xp.abs(v), p.min_speed, None) * xp.where(v < 0, -1.0, 1.0)
        return xp.stack(
            [v * cos_psi - drift * sin_psi, v * sin_psi + drift * cos_psi, yaw_rate, longitudinal], -1
        )
