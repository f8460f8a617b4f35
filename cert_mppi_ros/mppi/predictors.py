r"""Motion models for the MPPI rollouts: adapters from the one dynamics interface to a batched ``step``.

Any :class:`~cert_mppi_ros.core.dynamics.ContinuousDynamics` (a plant, plant + ICODE residual, a vanilla
NODE, a CSODE) becomes a :class:`ContinuousPredictor` with a fixed-step integrator; any
:class:`~cert_mppi_ros.core.dynamics.DiscreteDynamics` (a Koopman predictor) a :class:`DiscretePredictor`.
The optimizer only calls ``predictor.step(time, state, control, extrinsic)`` on (M, .) batches, so it never
asks which model it holds.

Integrators (one step of length ``dt`` with zero-order hold on ``u`` and ``xi``)::

    euler           x + dt f(t, x)                                       1 model call, error O(dt)
    midpoint        x + dt f(t + dt/2, x + dt/2 f(t, x))                 2 model calls, error O(dt^2)
    split-midpoint  midpoint on f_nom, Euler on the residual r:          2 nominal + 1 residual call
                    x + dt [f_nom(t + dt/2, x + dt/2 (f_nom + r)(t, x)) + r(t, x)]
    rk4             classical Runge-Kutta (core.dynamics.rk4_step)       4 model calls, error O(dt^4)

'split-midpoint' needs a model with ``nominal_derivative(t, x, u)`` and ``residual(t, x, u, xi)`` (the
ICODE residual model has both); the learned correction is small and smooth, so integrating it with Euler
costs little accuracy while the network runs once per step.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch

from ..core.dynamics import Array, ContinuousDynamics, DiscreteDynamics, open_loop, rk4_step
from ..core.errors import ConfigError, ShapeError
from .config import INTEGRATORS


class Predictor(Protocol):
    """What the optimizer asks of a motion model: one batched step of ``dt`` seconds."""

    state_dim: int
    control_dim: int
    extrinsic_dim: int
    dt: float

    def step(
        self, time: torch.Tensor, state: torch.Tensor, control: torch.Tensor, extrinsic: torch.Tensor
    ) -> torch.Tensor:
        """Next state (B, n) from time (0-d tensor) [s], state (B, n), control (B, m), extrinsic (B, k)."""
        ...


def _dims(model: Any) -> tuple[int, int, int]:
    try:
        return int(model.state_dim), int(model.control_dim), int(model.extrinsic_dim)
    except AttributeError as exc:
        raise ConfigError(
            f"model {type(model).__name__!r} lacks {exc.name!r}: a dynamics model declares state_dim, "
            "control_dim and extrinsic_dim"
        ) from None


class ContinuousPredictor:
    """A :class:`~cert_mppi_ros.core.dynamics.ContinuousDynamics` integrated with a fixed-step rule.

    Parameters
    ----------
    model : the continuous-time model (called on torch tensors)
    dt : step [s]
    integrator : 'euler', 'midpoint', 'split-midpoint' or 'rk4' (see the module docstring)
    """

    def __init__(self, model: ContinuousDynamics, dt: float, integrator: str = "euler") -> None:
        if not callable(getattr(model, "derivative", None)):
            raise ConfigError(f"model {type(model).__name__!r} has no derivative(): not a ContinuousDynamics")
        if integrator not in INTEGRATORS or integrator == "discrete":
            raise ConfigError(
                f"integrator={integrator!r} is not a continuous-time rule; expected one of "
                f"{tuple(i for i in INTEGRATORS if i != 'discrete')}"
            )
        if integrator == "split-midpoint" and not (
            callable(getattr(model, "nominal_derivative", None))
            and callable(getattr(model, "residual", None))
        ):
            raise ConfigError(
                f"integrator='split-midpoint' needs nominal_derivative() and residual(); "
                f"{type(model).__name__!r} has not both"
            )
        if not (dt > 0):
            raise ConfigError(f"dt={dt!r} must be > 0")
        self.model = model
        self.dt = float(dt)
        self.integrator = integrator
        self.state_dim, self.control_dim, self.extrinsic_dim = _dims(model)
        self.step = getattr(self, "_" + integrator.replace("-", "_"))

    def _euler(self, time: Array, state: Array, control: Array, extrinsic: Array) -> Array:
        return state + self.dt * self.model.derivative(time, state, control, extrinsic)

    def _midpoint(self, time: Array, state: Array, control: Array, extrinsic: Array) -> Array:
        half = 0.5 * self.dt
        k1 = self.model.derivative(time, state, control, extrinsic)
        return state + self.dt * self.model.derivative(time + half, state + half * k1, control, extrinsic)

    def _split_midpoint(self, time: Array, state: Array, control: Array, extrinsic: Array) -> Array:
        half = 0.5 * self.dt
        model: Any = self.model
        residual = model.residual(time, state, control, extrinsic)
        slope = model.nominal_derivative(time, state, control) + residual
        nominal_mid = model.nominal_derivative(time + half, state + half * slope, control)
        return state + self.dt * (nominal_mid + residual)

    def _rk4(self, time: Array, state: Array, control: Array, extrinsic: Array) -> Array:
        return rk4_step(self.model, time, state, control, extrinsic, self.dt)


class DiscretePredictor:
    """A :class:`~cert_mppi_ros.core.dynamics.DiscreteDynamics` (e.g. Koopman) stepped at ``dt``."""

    integrator = "discrete"

    def __init__(self, model: DiscreteDynamics, dt: float) -> None:
        if not callable(getattr(model, "step", None)):
            raise ConfigError(f"model {type(model).__name__!r} has no step(): not a DiscreteDynamics")
        if not (dt > 0):
            raise ConfigError(f"dt={dt!r} must be > 0")
        self.model = model
        self.dt = float(dt)
        self.state_dim, self.control_dim, self.extrinsic_dim = _dims(model)

    def step(self, time: Array, state: Array, control: Array, extrinsic: Array) -> Array:
        return self.model.step(time, state, control, extrinsic, self.dt)


class FixedExtrinsic:
    """A model that ignores the measured extrinsic input and always uses ``extrinsic`` (k,).

    ``FixedExtrinsic(plant, [0.9, 0.0])`` is the nominal bicycle that assumes a dry, calm road whatever the
    estimator reports: the baseline the ICODE residual improves on. Forwards ``derivative`` and ``step``.
    """

    def __init__(self, model: ContinuousDynamics | DiscreteDynamics, extrinsic: Array) -> None:
        self.model = model
        self.state_dim, self.control_dim, self.extrinsic_dim = _dims(model)
        value = torch.as_tensor(extrinsic, dtype=torch.float64).reshape(-1)
        if value.shape != (self.extrinsic_dim,) or not bool(torch.isfinite(value).all()):
            raise ShapeError(f"extrinsic: expected {self.extrinsic_dim} finite values, got {value.tolist()}")
        self.extrinsic = value
        self._cache: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        # Forward only what the inner model implements, so make_predictor picks the right adapter.
        # (mypy: the methods below are shadowed by None on purpose)
        if not callable(getattr(model, "derivative", None)):
            self.derivative = None  # type: ignore[assignment]
        if not callable(getattr(model, "step", None)):
            self.step = None  # type: ignore[assignment]

    def _fixed(self, like: torch.Tensor) -> torch.Tensor:
        key = (like.dtype, like.device)
        if key not in self._cache:
            self._cache[key] = self.extrinsic.to(dtype=like.dtype, device=like.device)
        return self._cache[key].expand_as(like)

    # each forwards to a method the inner model has (__init__ sets the other to None); mypy sees the union
    def derivative(self, time: Array, state: Array, control: Array, extrinsic: Array) -> Array:
        return self.model.derivative(time, state, control, self._fixed(extrinsic))  # type: ignore[union-attr]

    def step(self, time: Array, state: Array, control: Array, extrinsic: Array, dt: float) -> Array:
        return self.model.step(time, state, control, self._fixed(extrinsic), dt)  # type: ignore[union-attr]


def make_predictor(
    model: ContinuousDynamics | DiscreteDynamics | Predictor, dt: float, integrator: str = "euler"
) -> ContinuousPredictor | DiscretePredictor | Predictor:
    """The predictor of ``model``: ``integrator='discrete'`` steps a DiscreteDynamics with its own ``step``;
    any other rule integrates a ContinuousDynamics. A model without ``derivative`` but with a 5-argument
    ``step`` is always discrete. An object that already is a predictor of the same ``dt`` is returned as is.
    """
    if isinstance(model, ContinuousPredictor | DiscretePredictor):
        if abs(model.dt - dt) > 1e-12:
            raise ConfigError(f"predictor dt={model.dt} differs from the controller dt={dt}")
        return model
    has_derivative = callable(getattr(model, "derivative", None))
    if integrator == "discrete" or not has_derivative:
        if not callable(getattr(model, "step", None)):
            raise ConfigError(
                f"model {type(model).__name__!r} implements neither derivative() nor step(): expected a "
                "ContinuousDynamics or a DiscreteDynamics"
            )
        # the callable() checks above pick the protocol; mypy cannot narrow the union by them
        return DiscretePredictor(model, dt)  # type: ignore[arg-type]
    return ContinuousPredictor(model, dt, integrator)  # type: ignore[arg-type]


def rollout(
    predictor: Predictor,
    time0: float,
    state0: torch.Tensor,
    controls: torch.Tensor,
    extrinsic: torch.Tensor,
) -> torch.Tensor:
    """Roll ``predictor`` out from state0 (B, n) under controls (B, H, m) and extrinsic (B, k) or (B, H, k).

    Returns (B, H + 1, n) states; ``states[:, 0] == state0``. Plain loop, for tests and the optimal
    trajectory; the optimizer uses its own preallocated loop.
    """
    batch, steps = controls.shape[0], controls.shape[1]
    if state0.shape != (batch, predictor.state_dim):
        raise ShapeError(
            f"state0: expected shape ({batch}, {predictor.state_dim}), got {tuple(state0.shape)}"
        )
    if controls.shape[2] != predictor.control_dim:
        raise ShapeError(
            f"controls: expected shape ({batch}, H, {predictor.control_dim}), got {tuple(controls.shape)}"
        )
    if extrinsic.dim() == 2:
        extrinsic = extrinsic[:, None].expand(batch, steps, extrinsic.shape[-1])
    if extrinsic.shape != (batch, steps, predictor.extrinsic_dim):
        raise ShapeError(
            f"extrinsic: expected shape ({batch}, {steps}, {predictor.extrinsic_dim}), got {tuple(extrinsic.shape)}"
        )
    dtype = state0.dtype
    return open_loop(
        lambda t, x, u, w: predictor.step(torch.tensor(t, dtype=dtype), x, u, w).to(dtype),
        float(time0),
        state0,
        controls,
        extrinsic,
        predictor.dt,
    )
