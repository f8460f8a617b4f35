r"""Forced Duffing oscillator (benchmark 2): ``q'' + c q' + q^3 = u + w(t)``, ``w(t) = a_w cos(omega t)``.

State ``x = [q, q']`` (m, m/s), control ``u`` (N per unit mass, limited to |u| <= u_max), extrinsic input
``xi = [a_w]``, the amplitude of the harmonic disturbance (m/s^2, in [0, 1]). The disturbance value
itself, ``w(t) = a_w cos(omega t)``, is the signal the Koopman model's ``E w`` term takes (see
:meth:`Duffing.disturbance`). Defaults from the paper: c = 0.3 1/s, omega = 1.2 rad/s; u_max = 3.

Unforced and undisturbed, the energy ``H = q'^2 / 2 + q^4 / 4`` decays: ``dH/dt = -c q'^2 <= 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.arrays import check_positive, namespace
from ..core.dynamics import Array
from ..core.errors import ConfigError

AMPLITUDE_RANGE = (0.0, 1.0)


@dataclass(frozen=True)
class DuffingParams:
    """Parameters of :class:`Duffing`."""

    damping: float = 0.3
    omega: float = 1.2
    control_limit: float = 3.0

    def __post_init__(self) -> None:
        check_positive("omega", self.omega)
        check_positive("control_limit", self.control_limit)
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise ConfigError(f"damping={self.damping!r} must be finite and >= 0")


class Duffing:
    """Batched Duffing oscillator; implements :class:`~cert_mppi_ros.core.dynamics.ContinuousDynamics`."""

    name = "duffing"
    state_dim = 2
    control_dim = 1
    extrinsic_dim = 1
    state_names = ("q", "q_dot")
    state_units = ("m", "m/s")
    control_names = ("u",)
    extrinsic_names = ("a_w",)
    extrinsic_low = np.array([AMPLITUDE_RANGE[0]])
    extrinsic_high = np.array([AMPLITUDE_RANGE[1]])

    def __init__(self, params: DuffingParams | None = None) -> None:
        self.params = params or DuffingParams()
        self.control_low = np.array([-self.params.control_limit])
        self.control_high = np.array([self.params.control_limit])

    def clip_control(self, control: Array) -> Array:
        xp = namespace(control)
        return xp.clip(control, -self.params.control_limit, self.params.control_limit)

    def disturbance(self, time: Array | float, extrinsic: Array) -> Array:
        """``w(t) = a_w cos(omega t)``, shape (B,)."""
        xp = namespace(extrinsic)
        if not hasattr(time, "shape"):
            time = float(time)
            return extrinsic[..., 0] * float(np.cos(self.params.omega * time))
        return extrinsic[..., 0] * xp.cos(self.params.omega * time)

    error_names = ("q", "q_dot")

    def state_error(self, state: Array, predicted: Array) -> Array:
        """``state - predicted`` (..., 2): the Duffing state has no frame to remove."""
        return state - predicted

    def error_std(self, measurement_std: Array) -> np.ndarray:
        """The odometry noise std (2,) in :meth:`state_error`'s coordinates: the same."""
        return np.asarray(measurement_std, dtype=float).reshape(-1)

    def energy(self, state: Array) -> Array:
        """Mechanical energy ``q'^2/2 + q^4/4``, shape (B,)."""
        return 0.5 * state[..., 1] ** 2 + 0.25 * state[..., 0] ** 4

    def derivative(self, time: Array | float, state: Array, control: Array, extrinsic: Array) -> Array:
        """``dx/dt`` (B, 2) for time [s], state (B, 2), control (B, 1), extrinsic (B, 1)."""
        xp = namespace(state)
        q, q_dot = state[..., 0], state[..., 1]
        u = xp.clip(control[..., 0], -self.params.control_limit, self.params.control_limit)
        accel = u + self.disturbance(time, extrinsic) - self.params.damping * q_dot - q**3
        return xp.stack([q_dot, accel], -1)
