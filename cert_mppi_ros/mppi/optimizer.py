r"""ICODE-MPPI (paper Section IV-A, eqs. 8-9): the sampling optimizer as functions of their inputs, and
:class:`MppiController`, the thin stateful wrapper (warm start, generator, buffers) the closed loop calls.

One control step at time ``t`` with state ``x_0``, measured extrinsic input ``xi`` and reference
``r_0..r_H`` (H = T / dt):

1. shift the warm-started nominal sequence ``U_nom`` (H, m) by the steps elapsed since the last call;
2. draw M perturbation sequences ``du ~ N(0, Sigma_u)`` (rollout 0 keeps ``du = 0``);
3. roll every ``u^(m) = sat(U_nom + du^(m))`` out through the predictor, where ``sat`` enforces the box
   and rate limits sequentially (``|u_k - u_{k-1}| <= rate dt``, ``u_{-1}`` = last command), and
   accumulate the cost (8) in the same loop (:func:`evaluate_rollouts`);
4. weights ``w_m = exp(-(J_m - min J) / lambda_T) / sum(...)`` (eq. 9 with the usual shift by min J, which
   leaves the ratio unchanged and keeps the exponentials finite; with ``target_ess`` the weights'
   lambda_T is chosen each step so that ``1 / sum w^2`` is that fraction of M) and
   ``U* = U_nom + sum_m w_m (u^(m) - U_nom) = sum_m w_m u^(m)`` (:func:`mppi_weights`, :func:`mppi_update`);
   every ``u^(m)`` satisfies the limits, so their convex combination does too;
5. optionally smooth ``U*`` (Savitzky-Golay), keep it as the next warm start, apply ``U*_0``.

The cost-sample variance ``sigma_J^2 = Var_m(J_m)`` of Proposition 2 is reported with every step.

Bad input: a non-finite state, extrinsic input or reference returns ``config.safe_command`` with status
``'nonfinite_input'``; if every rollout's cost is non-finite (a diverging model) the same command comes with
status ``'diverged'``; if a rollout worker process fails or dies (``workers > 1``) every later step returns
it with status ``'worker_failed'`` (the reason is in :attr:`MppiController.worker_error`). Commands are
never NaN. With ``workers = 1`` an exception raised by the model propagates to the caller.

The rollouts themselves (fused step, compilation, worker processes) live in :mod:`.rollouts`.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from ..core.arrays import check_shape
from ..core.errors import ConfigError, ShapeError
from .config import CostConfig, MppiConfig
from .predictors import make_predictor, rollout
from .rollouts import NoisePrefetch, RolloutBlock, SharedBuffers, evaluate_rollouts, make_chunk, make_step
from .workers import WorkerPool

STATUS_OK = "ok"
STATUS_NONFINITE_INPUT = "nonfinite_input"
STATUS_DIVERGED = "diverged"
STATUS_WORKER_FAILED = "worker_failed"

__all__ = [
    "STATUS_DIVERGED",
    "STATUS_NONFINITE_INPUT",
    "STATUS_OK",
    "STATUS_WORKER_FAILED",
    "MppiController",
    "MppiResult",
    "ReferenceProvider",
    "evaluate_rollouts",
    "make_chunk",
    "make_step",
    "mppi_update",
    "mppi_weights",
    "savgol_matrix",
]


class ReferenceProvider(Protocol):
    """Reference states for the horizon: ``(time [s], state (n,), times (H+1,)) -> (H+1, n)``."""

    def __call__(self, time: float, state: np.ndarray, times: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class MppiResult:
    """One control step.

    ``command`` (m,) is what to apply; ``status`` is 'ok', 'nonfinite_input' or 'diverged'.
    ``cost_variance`` is sigma_J^2 over the finite costs, ``effective_samples`` is ``1 / sum w^2``,
    ``temperature`` the lambda_T of the weights (the configured one, or the one of ``target_ess``).
    ``optimal_controls`` (H, m) is a copy; ``costs`` (M,), ``weights`` (M,), ``sampled_controls``
    (M, H, m) and ``sampled_states`` (K, H+1, n) are views of the controller's buffers, overwritten by the
    next call (copy them to keep them). With rollout workers the two sampled arrays are gathered from the
    blocks' buffers when first read (a copy of 1.2 MB per step that most callers never look at).
    ``reference`` is the (H+1, n) reference used.
    """

    command: np.ndarray
    status: str
    time: float
    cost_variance: float
    min_cost: float
    effective_samples: float
    temperature: float
    optimal_controls: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    reference: torch.Tensor
    samples: Callable[[str], torch.Tensor] = dataclasses.field(repr=False, compare=False)

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    @property
    def sampled_controls(self) -> torch.Tensor:
        """Saturated sampled controls (M, H, m)."""
        return self.samples("controls")

    @property
    def sampled_states(self) -> torch.Tensor:
        """Kept sampled states (K, H+1, n)."""
        return self.samples("states")


def mppi_weights(costs: torch.Tensor, temperature: float) -> tuple[torch.Tensor, float, float, float]:
    """Normalized weights ``exp(-(J - min J) / lambda_T)`` (M,) of eq. (9), non-finite costs weighted 0.

    Returns ``(weights, sigma_J^2, min J, effective sample count)``, the weights in ``costs``' dtype; with
    no finite cost the weights are all zero and the three numbers NaN, 'inf' and 0. Computed in float64
    numpy (CPU costs): a dozen passes over 1500 costs cost ~50 us there against ~110 us as torch ops.
    """
    values = costs.detach().cpu().numpy().astype(np.float64)
    finite = np.isfinite(values)
    count = int(finite.sum())
    if count == 0:
        return torch.zeros_like(costs), math.nan, math.inf, 0.0
    finite_costs = values if count == values.size else values[finite]
    beta = float(finite_costs.min())
    clean = values if count == values.size else np.where(finite, values, np.inf)
    weights = np.exp((beta - clean) / temperature)
    weights /= weights.sum()
    variance = float(finite_costs.var()) if count > 1 else 0.0
    effective = float(1.0 / np.dot(weights, weights))
    return torch.from_numpy(weights).to(device=costs.device, dtype=costs.dtype), variance, beta, effective


def effective_sample_size(costs: np.ndarray, temperature: float) -> float:
    """``1 / sum w^2`` of the weights ``exp(-(J - min J) / temperature)`` over the finite costs (M,)."""
    finite = np.asarray(costs, dtype=float)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0
    w = np.exp((finite.min() - finite) / temperature)
    w /= w.sum()
    return float(1.0 / np.dot(w, w))


def temperature_for_ess(
    costs: np.ndarray, target: float, low: float = 1e-8, high: float = 1e8, iterations: int = 40
) -> float:
    """The temperature lambda_T whose weights have ``effective_sample_size = target * M_finite``.

    ESS grows monotonically with lambda_T from 1 (lambda_T -> 0: the best sample) to the number of finite
    costs (lambda_T -> inf), so a bisection on log lambda_T in [low, high] finds it (to a factor
    ``(high / low) ** 2**-iterations``); the bracket's end when the target lies beyond it (all costs equal:
    ``high``). ``target`` in (0, 1)."""
    if not 0.0 < target < 1.0:
        raise ConfigError(f"target={target!r} must be in (0, 1)")
    finite = np.asarray(costs, dtype=float)
    finite = finite[np.isfinite(finite)]
    if finite.size <= 1:
        return high
    relative = finite - finite.min()
    goal = target * finite.size
    lo, hi = math.log(low), math.log(high)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        w = np.exp(-relative / math.exp(mid))
        ess = w.sum() ** 2 / np.dot(w, w)
        if ess < goal:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)


def mppi_update(weights: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """``U* = sum_m w_m u^(m)`` (H, m) from weights (M,) and saturated controls (H, m, M) (eq. 9), or
    from weights (W, B) and controls in blocks (W, H, m, B)."""
    if controls.dim() == 4:
        blocks, steps, m, batch = controls.shape
        total = torch.mv(controls[0].reshape(steps * m, batch), weights[0])
        for block in range(1, blocks):  # one matrix-vector product per block: the fastest form measured
            total += torch.mv(controls[block].reshape(steps * m, batch), weights[block])
        return total.reshape(steps, m)
    return controls @ weights


def savgol_matrix(steps: int, window: int) -> np.ndarray:
    """(H, H) matrix of a quadratic Savitzky-Golay smoother of odd ``window``; edges use the fit of the
    first/last full window (exact for quadratics everywhere)."""
    half = window // 2
    offsets = np.arange(-half, half + 1, dtype=float)
    vander = np.vander(offsets, 3, increasing=True)  # (w, 3)
    pinv = np.linalg.pinv(vander)  # (3, w): coefficients from samples
    matrix = np.zeros((steps, steps))
    for i in range(steps):
        centre = min(max(i, half), steps - 1 - half)
        local = i - centre
        row = np.array([1.0, local, local * local]) @ pinv
        matrix[i, centre - half : centre + half + 1] = row
    return matrix


def _rate_limit_sequence(sequence: np.ndarray, previous: np.ndarray, rate_step: np.ndarray) -> np.ndarray:
    out = sequence.copy()
    last = previous
    for k in range(len(out)):
        out[k] = np.clip(out[k], last - rate_step, last + rate_step)
        last = out[k]
    return out


class MppiController:
    """ICODE-MPPI over any dynamics model; satisfies :class:`~cert_mppi_ros.plants.simulate.Controller`.

    Parameters
    ----------
    model : a ContinuousDynamics, a DiscreteDynamics or a predictor (see :mod:`.predictors`)
    cost : weights of the cost (8)
    config : sampler settings; validated at construction
    reference : provider of the horizon reference for :meth:`command` (not needed by :meth:`solve`)

    With ``config.workers = W > 1`` the calling process runs rollout block 0 and W - 1 worker processes the
    others, each with one torch thread (the controller sets the calling process's torch threads to 1); call
    :meth:`close` (or use the controller as a context manager) to stop the workers early; they also stop
    with the controller or the process.

    Raises
    ------
    ConfigError
        if the model's dimensions disagree with the cost or the limits, ``compile=True`` fails, or the
        workers cannot start.
    """

    def __init__(
        self,
        model: Any,
        cost: CostConfig,
        config: MppiConfig,
        reference: ReferenceProvider | None = None,
    ) -> None:
        if not isinstance(config, MppiConfig):
            raise ConfigError(f"config must be an MppiConfig, got {type(config).__name__}")
        if not isinstance(cost, CostConfig):
            raise ConfigError(f"cost must be a CostConfig, got {type(cost).__name__}")
        self.config = config
        self.cost_config = cost
        self.reference = reference
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        if config.workers > 1:
            torch.set_num_threads(1)  # block 0 runs here, beside W - 1 single-threaded workers
        dtype = torch.float32 if config.dtype == "float32" else torch.float64
        self.dtype = dtype
        predictor = make_predictor(model, config.dt, config.integrator)
        n, m, k = predictor.state_dim, predictor.control_dim, predictor.extrinsic_dim
        if m != config.control_dim:
            raise ConfigError(f"model has {m} controls but the config's limits have {config.control_dim}")
        if len(cost.state_weights) != n:
            raise ConfigError(f"model has {n} states but cost.state_weights has {len(cost.state_weights)}")
        if len(cost.control_weights) != m:
            raise ConfigError(
                f"model has {m} controls but cost.control_weights has {len(cost.control_weights)}"
            )
        self.predictor = predictor
        self.state_dim, self.control_dim, self.extrinsic_dim = n, m, k
        H, dt = config.steps, config.dt
        self.steps = H
        self._low = torch.tensor(config.control_low, dtype=dtype)
        self._high = torch.tensor(config.control_high, dtype=dtype)
        self._safe = np.asarray(config.safe_command, dtype=float)
        self._rate_step = (
            None if config.rate_limit is None else torch.tensor(config.rate_limit, dtype=dtype) * dt
        )
        W = config.workers
        self._smoother = (
            torch.as_tensor(savgol_matrix(H, config.smoothing_window), dtype=dtype)
            if config.smoothing_window
            else None
        )
        self.buffers = SharedBuffers.allocate((n, m, k), config, dtype)
        self._offsets = torch.arange(H, dtype=torch.float64) * dt
        self._pool: WorkerPool | None = None
        self.worker_error: str | None = None
        if W > 1:
            self.buffers.share_memory_()
        self._read_samples = self._sample_reader()
        self._block = RolloutBlock(model, cost, config, self.buffers, 0)
        self._prefetch = NoisePrefetch(self._block) if config.prefetch_noise else None
        if W > 1:
            self._pool = WorkerPool(model, cost, config, self.buffers)
            self._finalizer = weakref.finalize(self, WorkerPool.close, self._pool)
        self.reset()

    # ----------------------------------------------------------------------------------------- state
    def reset(self, command: np.ndarray | None = None) -> None:
        """Forget the warm start (nominal = ``command`` or the safe command) and restart the generator."""
        initial = self._safe if command is None else self._check_command(command)
        self.nominal = torch.as_tensor(initial, dtype=self.dtype).repeat(self.steps, 1)
        self.previous_command = initial.copy()
        self.last_time: float | None = None
        self.nominal_time: float | None = None  # the time [s] nominal[0] starts at
        self.last_result: MppiResult | None = None
        self.last_state: np.ndarray | None = None
        self.last_extrinsic: np.ndarray | None = None
        if self._prefetch is not None:
            self._prefetch.wait()
        self._block.reseed(self.config.seed)
        self._reseed_workers: int | None = self.config.seed  # sent with the next step

    def reseed(self, seed: int) -> None:
        """Use perturbation seed ``seed`` from now on and :meth:`reset`: the controller then behaves as one
        built with ``seed`` (reuse a compiled controller across seeded episodes)."""
        self.config = dataclasses.replace(self.config, seed=seed)
        self.reset()

    def close(self) -> None:
        """Stop the worker processes, if any (idempotent); the controller cannot solve afterwards."""
        if self._prefetch is not None:
            self._prefetch.close()
        if self._pool is not None:
            self._finalizer()
            self.worker_error = "controller closed"

    def __enter__(self) -> MppiController:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def worker_cpu_s(self) -> list[float]:
        """CPU seconds each worker process spent on the last step (empty with ``workers = 1``)."""
        return [] if self._pool is None else list(self._pool.last_cpu_s)

    @property
    def compiled(self) -> bool:
        """Whether the rollout step runs compiled (in the workers too)."""
        return self.config.compile and self._block.compiled

    def _check_command(self, command: np.ndarray) -> np.ndarray:
        command = np.asarray(command, dtype=float).reshape(-1)
        check_shape("command", command, (self.control_dim,))
        if not np.isfinite(command).all():
            raise ConfigError(f"command={command.tolist()} must be finite")
        return np.clip(command, self._low.numpy(), self._high.numpy())

    def _shift(self, time: float) -> None:
        """Drop the steps of the warm start that lie before ``time``. The sequence keeps its own start
        time (:attr:`nominal_time`, a whole number of ``dt`` after the first call's), so calls that are not
        a whole number of steps apart (20 Hz calls on a 50 Hz rollout grid, a jittery timer) shift by 2 or
        3 steps as the time actually elapsed says, with no drift from rounding each interval."""
        if self.last_time is None or self.nominal_time is None:
            self.nominal_time = time
            return
        shift = int(round((time - self.nominal_time) / self.config.dt))
        if shift <= 0:
            if shift < -1:  # the clock went back: start the grid over at this call
                self.nominal_time = time
            return
        if shift >= self.steps:
            self.nominal_time = time
            shift = self.steps
        else:
            self.nominal_time += shift * self.config.dt
        tail = self.nominal[-1].clone()
        if shift < self.steps:
            self.nominal[:-shift] = self.nominal[shift:].clone()
        self.nominal[self.steps - shift :] = tail

    # --------------------------------------------------------------------------------------- control
    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        """Control (m,) to hold from ``time`` [s] for state (n,) and measured xi (k,); uses the reference
        provider given at construction. The full record is in :attr:`last_result`."""
        if self.reference is None:
            raise ConfigError("MppiController.command needs a reference provider; use solve(..., reference)")
        state = np.asarray(state, dtype=float).reshape(-1)
        times = float(time) + np.arange(self.steps + 1) * self.config.dt
        if np.isfinite(state).all() and math.isfinite(float(time)):
            reference = np.asarray(self.reference(float(time), state, times), dtype=float)
        else:
            reference = np.full((self.steps + 1, self.state_dim), np.nan)
        return self.solve(time, state, extrinsic, reference).command

    def solve(
        self, time: float, state: np.ndarray, extrinsic: np.ndarray, reference: np.ndarray
    ) -> MppiResult:
        """One MPPI step at ``time`` [s] for state (n,), extrinsic (k,) and reference (H+1, n) at
        ``time + k dt``. Shapes are checked (ShapeError); non-finite values give the safe command."""
        n, k, H = self.state_dim, self.extrinsic_dim, self.steps
        state = check_shape("state", np.asarray(state, dtype=float).reshape(-1), (n,))
        extrinsic = check_shape("extrinsic", np.asarray(extrinsic, dtype=float).reshape(-1), (k,))
        reference = check_shape("reference", np.asarray(reference, dtype=float), (H + 1, n))
        time = float(time)
        finite = (
            math.isfinite(time)
            and np.isfinite(state).all()
            and np.isfinite(extrinsic).all()
            and np.isfinite(reference).all()
        )
        if not finite:
            return self._fallback(time, STATUS_NONFINITE_INPUT, reference)
        if self.worker_error is not None:
            return self._fallback(time, STATUS_WORKER_FAILED, reference)
        self._shift(time)
        b = self.buffers
        # no_grad, not inference_mode: the buffers and results stay ordinary tensors callers may modify.
        with torch.no_grad():
            b.state0.copy_(torch.as_tensor(state, dtype=self.dtype))
            b.extrinsic.copy_(torch.as_tensor(extrinsic, dtype=self.dtype))
            b.previous.copy_(torch.as_tensor(self.previous_command, dtype=self.dtype))
            b.reference.copy_(torch.as_tensor(reference, dtype=self.dtype))
            b.times.copy_(self._offsets + time)
            b.nominal.copy_(self.nominal)
            if self._pool is None:
                self._run_block()
            else:
                error = self._run_blocks()
                if error is not None:
                    self.worker_error = error
                    return self._fallback(time, STATUS_WORKER_FAILED, reference)
            costs = b.costs.reshape(-1)
            temperature = self.config.temperature
            if self.config.target_ess > 0:
                temperature = temperature_for_ess(costs.double().numpy(), self.config.target_ess)
            weights, variance, best, effective = mppi_weights(costs, temperature)
            if effective == 0.0:
                self.last_state, self.last_extrinsic = state, extrinsic
                return self._fallback(time, STATUS_DIVERGED, reference, costs, weights)
            optimal = mppi_update(weights.reshape(b.costs.shape), b.controls)
            if self._smoother is not None:
                optimal = torch.minimum(torch.maximum(self._smoother @ optimal, self._low), self._high)
                if self._rate_step is not None:
                    optimal = torch.as_tensor(
                        _rate_limit_sequence(optimal.numpy(), self.previous_command, self._rate_step.numpy()),
                        dtype=self.dtype,
                    )
            self.nominal = optimal.clone()
        command = np.clip(optimal[0].double().numpy(), self._low.numpy(), self._high.numpy())
        self.previous_command = command
        self.last_time = time
        self.last_state, self.last_extrinsic = state, extrinsic
        result = MppiResult(
            command=command.copy(),
            status=STATUS_OK,
            time=time,
            cost_variance=variance,
            min_cost=best,
            effective_samples=effective,
            temperature=temperature,
            optimal_controls=self.nominal.clone(),
            costs=costs,
            weights=weights,
            reference=b.reference,
            samples=self._read_samples,
        )
        self.last_result = result
        return result

    def _run_block(self) -> None:
        """Block 0 here; then its next perturbations are drawn in the background (``prefetch_noise``)."""
        if self._prefetch is None:
            self._block.run()
            return
        self._prefetch.wait()
        self._block.run()
        self._prefetch.start()

    def _run_blocks(self) -> str | None:
        """Block 0 here while the workers run theirs; the first worker error, or None."""
        assert self._pool is not None
        error = self._pool.start(reseed=self._reseed_workers)
        if error is not None:
            return error
        self._reseed_workers = None
        try:
            self._run_block()
        finally:
            error = self._pool.wait(timeout=max(1.0, 50 * self.config.horizon))
        return error

    def _sample_reader(self) -> Callable[[str], torch.Tensor]:
        """``read('controls')`` (M, H, m) or ``read('states')`` (K, H+1, n) from the buffers as they are
        when called; holds the controller weakly (a result does not keep it, or its workers, alive)."""
        owner = weakref.ref(self)

        def read(which: str) -> torch.Tensor:
            controller = owner()
            if controller is None:
                raise ConfigError("the sampled rollouts of an MppiResult are gone with its controller")
            if which == "controls":
                return controller._sampled_controls().permute(2, 0, 1)
            return controller._sampled_states()

        return read

    def _sampled_controls(self) -> torch.Tensor:
        """Saturated controls (H, m, M) (a view with one block, a copy with several)."""
        controls = self.buffers.controls  # (W, H, m, B)
        if controls.shape[0] == 1:
            return controls[0]
        return controls.permute(1, 2, 0, 3).reshape(self.steps, self.control_dim, -1)

    def _sampled_states(self) -> torch.Tensor:
        """The kept sampled states (K, H+1, n)."""
        states = self.buffers.states  # (W, H+1, n, Kb)
        if states.shape[0] == 1:
            return states[0].permute(2, 0, 1)
        return states.permute(0, 3, 1, 2).reshape(-1, self.steps + 1, self.state_dim)[
            : self.config.keep_samples
        ]

    def _fallback(
        self,
        time: float,
        status: str,
        reference: np.ndarray,
        costs: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
    ) -> MppiResult:
        M = self.config.samples
        command = self._safe.copy()
        self.previous_command = command
        if math.isfinite(time):
            self.last_time = time
        result = MppiResult(
            command=command.copy(),
            status=status,
            time=time,
            cost_variance=math.nan,
            min_cost=math.inf,
            effective_samples=0.0,
            temperature=math.nan,
            optimal_controls=self.nominal.clone(),
            costs=costs if costs is not None else torch.full((M,), math.inf, dtype=self.dtype),
            weights=weights if weights is not None else torch.zeros(M, dtype=self.dtype),
            reference=torch.as_tensor(reference, dtype=self.dtype),
            samples=self._read_samples,
        )
        self.last_result = result
        return result

    # ------------------------------------------------------------------------------------ inspection
    def predict(self, controls: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Predicted states (H+1, n) from the last solved state under ``controls`` (H, m) (default: the
        optimal sequence of the last step, i.e. the optimal trajectory). Runs one extra rollout."""
        if self.last_state is None or self.last_time is None or self.last_extrinsic is None:
            raise ConfigError("predict() needs a previous solve()")
        sequence = self.nominal if controls is None else torch.as_tensor(controls, dtype=self.dtype)
        if tuple(sequence.shape) != (self.steps, self.control_dim):
            raise ShapeError(
                f"controls: expected shape ({self.steps}, {self.control_dim}), got {tuple(sequence.shape)}"
            )
        with torch.no_grad():
            states = rollout(
                self.predictor,
                self.last_time,
                torch.as_tensor(self.last_state, dtype=self.dtype)[None],
                sequence[None],
                torch.as_tensor(self.last_extrinsic, dtype=self.dtype)[None],
            )
        return states[0]
