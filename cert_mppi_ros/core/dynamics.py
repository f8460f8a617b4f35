"""The one dynamics-model interface, and the fixed-step integrators every model shares.

A continuous-time model implements :class:`ContinuousDynamics` (batched ``derivative``); a discrete-time
model (a Koopman predictor, say) implements :class:`DiscreteDynamics` (batched ``step``). Plants, learned
models and the MPPI predictors all speak one of the two, so callers never ask which model they hold.

Shapes: ``B`` is the batch (trajectories or MPPI rollouts), ``n`` the state, ``m`` the control and
``k`` the extrinsic-input dimension. Arrays may be numpy arrays or torch tensors.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

Array = Any  # numpy.ndarray or torch.Tensor


@runtime_checkable
class ContinuousDynamics(Protocol):
    """``dx/dt = f(t, x, u, xi)`` evaluated on a batch."""

    state_dim: int
    control_dim: int
    extrinsic_dim: int

    def derivative(self, time: Array | float, state: Array, control: Array, extrinsic: Array) -> Array:
        """Return ``dx/dt`` of shape (B, n) for time (B,) or scalar [s], state (B, n), control (B, m),
        extrinsic input (B, k)."""
        ...


@runtime_checkable
class DiscreteDynamics(Protocol):
    """``x[k+1] = F(t, x[k], u[k], xi[k])`` over one sample period ``dt``."""

    state_dim: int
    control_dim: int
    extrinsic_dim: int

    def step(self, time: Array | float, state: Array, control: Array, extrinsic: Array, dt: float) -> Array:
        """Return the next state, shape (B, n)."""
        ...


def rk4_step(
    model: ContinuousDynamics,
    time: Array | float,
    state: Array,
    control: Array,
    extrinsic: Array,
    dt: float | Array,
) -> Array:
    """One classical Runge-Kutta (RK4) step of ``model`` with zero-order hold on control and extrinsic input.

    Parameters
    ----------
    model : ContinuousDynamics
    time : float or (B,) array, seconds at the start of the step
    state : (B, n) ; control : (B, m) ; extrinsic : (B, k)
    dt : step length [s]

    Returns
    -------
    (B, n) state at ``time + dt``; the local error is O(dt^5), the global error O(dt^4).
    """
    half = 0.5 * dt
    k1 = model.derivative(time, state, control, extrinsic)
    k2 = model.derivative(time + half, state + half * k1, control, extrinsic)
    k3 = model.derivative(time + half, state + half * k2, control, extrinsic)
    k4 = model.derivative(time + dt, state + dt * k3, control, extrinsic)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def open_loop(
    step: Callable[[Array | float, Array, Array, Array], Array],
    time0: Array | float,
    state0: Array,
    controls: Array,
    extrinsic: Array,
    dt: float,
) -> Array:
    """Roll a one-step map out open loop: ``x[k+1] = step(time0 + k dt, x[k], u[:, k], xi[:, k])``.

    The one open-loop loop of the package (the plant simulator's batch, the neural models' rollouts, the
    MPPI predictors' plain rollout). numpy or torch, by ``state0``'s type.

    Parameters
    ----------
    step : the one-step map (time float or (B,), state (B, n), control (B, m), xi (B, k)) -> (B, n)
    time0 : float or (B,) [s] ; state0 : (B, n) ; controls : (B, H, m) ; extrinsic : (B, H, k) ; dt [s]

    Returns
    -------
    (B, H + 1, n) states, ``states[:, 0] == state0``.
    """
    from .arrays import namespace

    states = [state0]
    for k in range(controls.shape[1]):
        states.append(step(time0 + k * dt, states[-1], controls[:, k], extrinsic[:, k]))
    return namespace(state0).stack(states, 1)


def rk4_rollout(
    model: ContinuousDynamics,
    time0: Array | float,
    state0: Array,
    controls: Array,
    extrinsic: Array,
    dt: float,
) -> Array:
    """:func:`open_loop` of :func:`rk4_step` (zero-order hold): (B, n), (B, H, m), (B, H, k) -> (B, H+1, n)."""
    return open_loop(
        lambda t, x, u, w: rk4_step(model, t, x, u, w, dt), time0, state0, controls, extrinsic, dt
    )


class RK4Discretization:
    """Wrap a :class:`ContinuousDynamics` as a :class:`DiscreteDynamics` via :func:`rk4_step`.

    ``substeps`` RK4 steps of ``dt / substeps`` are taken per call of :meth:`step`.
    """

    def __init__(self, model: ContinuousDynamics, substeps: int = 1) -> None:
        if int(substeps) < 1:
            from .errors import ConfigError

            raise ConfigError(f"substeps={substeps!r} must be an integer >= 1")
        self.model = model
        self.substeps = int(substeps)
        self.state_dim = model.state_dim
        self.control_dim = model.control_dim
        self.extrinsic_dim = model.extrinsic_dim

    def step(self, time: Array | float, state: Array, control: Array, extrinsic: Array, dt: float) -> Array:
        h = dt / self.substeps
        for i in range(self.substeps):
            state = rk4_step(self.model, time + i * h, state, control, extrinsic, h)
        return state
