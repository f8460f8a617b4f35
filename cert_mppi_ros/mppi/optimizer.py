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
   leaves the ratio unchanged and keeps the exponentials finite) and
   ``U* = U_nom + sum_m w_m (u^(m) - U_nom) = sum_m w_m u^(m)`` (:func:`mppi_weights`, :func:`mppi_update`);
   every ``u^(m)`` satisfies the limits, so their convex combination does too;
5. optionally smooth ``U*`` (Savitzky-Golay), keep it as the next warm start, apply ``U*_0``.

The cost-sample variance ``sigma_J^2 = Var_m(J_m)`` of Proposition 2 is reported with every step.

Bad input: a non-finite state, extrinsic input or reference returns ``config.safe_command`` with status
``'nonfinite_input'``; if every rollout's cost is non-finite (a diverging model) the same command comes with
status ``'diverged'``. Commands are never NaN.
"""

from __future__ import annotations

import math
import time as wallclock
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from ..core.arrays import check_shape
from ..core.errors import ConfigError, ShapeError
from .config import CostConfig, MppiConfig
from .critics import ControlCritic, PerturbationCritic, TerminalCritic, TrackingCritic
from .noise import GaussianNoise
from .predictors import Predictor, make_predictor, rollout

STATUS_OK = "ok"
STATUS_NONFINITE_INPUT = "nonfinite_input"
STATUS_DIVERGED = "diverged"

StepFn = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


class ReferenceProvider(Protocol):
    """Reference states for the horizon: ``(time [s], state (n,), times (H+1,)) -> (H+1, n)``."""

    def __call__(self, time: float, state: np.ndarray, times: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class MppiResult:
    """One control step.

    ``command`` (m,) is what to apply; ``status`` is 'ok', 'nonfinite_input' or 'diverged'.
    ``cost_variance`` is sigma_J^2 over the finite costs, ``effective_samples`` is ``1 / sum w^2``.
    ``optimal_controls`` (H, m) is a copy; ``costs`` (M,), ``weights`` (M,), ``sampled_controls``
    (M, H, m) and ``sampled_states`` (K, H+1, n) are views of the controller's buffers, overwritten by the
    next call (copy them to keep them). ``reference`` is the (H+1, n) reference used.
    """

    command: np.ndarray
    status: str
    time: float
    cost_variance: float
    min_cost: float
    effective_samples: float
    optimal_controls: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    sampled_controls: torch.Tensor
    sampled_states: torch.Tensor
    reference: torch.Tensor

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


def make_step(
    predictor: Predictor,
    tracking: TrackingCritic,
    control_cost: ControlCritic,
    low: torch.Tensor,
    high: torch.Tensor,
    rate_step: torch.Tensor | None,
    keep: int,
) -> StepFn:
    """The fused rollout step ``(t, x, u_prev, proposal, r_next, cost, xi, u_out, x_out) -> (x_next, u)``.

    ``u = sat(proposal)`` (box and, if ``rate_step`` is given, ``|u - u_prev| <= rate_step``);
    ``x_next = predictor.step(t, x, u, xi)``; ``cost += dt ||x_next - r_next||_Q^2 + dt ||u||_R^2`` in
    place; ``u`` is written to ``u_out`` and the first ``keep`` columns of ``x_next`` to ``x_out``.
    Column layout (one column per rollout): x (n, M), u_prev, proposal and u_out (m, M), xi (k, M),
    x_out (n, keep), r_next (n,), cost (M,), t a 0-d tensor; ``low``, ``high``, ``rate_step`` are (m, 1).
    The predictor itself sees the usual (M, .) batches as transposed views. Options are resolved here, so
    the returned function has no branches (and compiles to one graph whose kernels write the buffers).
    """

    def saturate(previous: torch.Tensor, proposal: torch.Tensor) -> torch.Tensor:
        if rate_step is None:
            return torch.minimum(torch.maximum(proposal, low), high)
        lower = torch.maximum(previous - rate_step, low)
        upper = torch.minimum(previous + rate_step, high)
        return torch.minimum(torch.maximum(proposal, lower), upper)

    def step(time, state, previous, proposal, reference, cost, extrinsic, control_out, state_out):  # type: ignore[no-untyped-def]
        control = saturate(previous, proposal)
        state = predictor.step(time, state.T, control.T, extrinsic.T).T
        cost.copy_(control_cost(tracking(cost, state, reference), control))
        control_out.copy_(control)
        if keep:
            state_out.copy_(state[:, :keep])
        return state, control

    return step


def evaluate_rollouts(
    step: StepFn,
    times: torch.Tensor,
    state0: torch.Tensor,
    previous: torch.Tensor,
    proposals: torch.Tensor,
    reference: torch.Tensor,
    extrinsic: torch.Tensor,
    cost: torch.Tensor,
    controls_out: torch.Tensor,
    states_out: torch.Tensor,
) -> torch.Tensor:
    """Roll M proposals out and accumulate the running cost (8) into ``cost``.

    Parameters
    ----------
    step : from :func:`make_step`
    times : (H,) rollout times [s]; state0 : (n, M); previous : (m, M) last applied command
    proposals : (H, m, M) ``U_nom + du`` before saturation; reference : (H+1, n); extrinsic : (k, M)
    cost : (M,) zeros on entry, running costs on return; controls_out : (H, m, M) receives the saturated
    controls; states_out : (H+1, n, K) receives the first K rollouts' states (K may be 0)

    Returns
    -------
    final states (n, M).
    """
    keep = states_out.shape[2]
    state, control = state0, previous
    states_out[0].copy_(state0[:, :keep])
    for k in range(proposals.shape[0]):
        state, control = step(
            times[k], state, control, proposals[k], reference[k + 1], cost, extrinsic, controls_out[k], states_out[k + 1]
        )
    return state


def mppi_weights(costs: torch.Tensor, temperature: float) -> tuple[torch.Tensor, float, float, float]:
    """Normalized weights ``exp(-(J - min J) / lambda_T)`` (M,) of eq. (9), non-finite costs weighted 0.

    Returns ``(weights, sigma_J^2, min J, effective sample count)``; with no finite cost the weights are
    all zero and the three numbers NaN, 'inf' and 0.
    """
    finite = torch.isfinite(costs)
    count = int(finite.sum())
    if count == 0:
        return torch.zeros_like(costs), math.nan, math.inf, 0.0
    clean = torch.where(finite, costs, torch.full_like(costs, math.inf))
    beta = clean.min()
    weights = torch.exp((beta - clean) / temperature)
    weights = weights / weights.sum()
    finite_costs = costs[finite] if count < costs.numel() else costs
    variance = float(finite_costs.double().var(unbiased=False)) if count > 1 else 0.0
    return weights, variance, float(beta), float(1.0 / (weights.double() ** 2).sum())


def mppi_update(weights: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """``U* = sum_m w_m u^(m)`` (H, m) from weights (M,) and saturated controls (H, m, M) (eq. 9)."""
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
    """ICODE-MPPI over any dynamics model; satisfies :class:`~cert_mppi_ros.core.simulate.Controller`.

    Parameters
    ----------
    model : a ContinuousDynamics, a DiscreteDynamics or a predictor (see :mod:`.predictors`)
    cost : weights of the cost (8)
    config : sampler settings; validated at construction
    reference : provider of the horizon reference for :meth:`command` (not needed by :meth:`solve`)

    Raises
    ------
    ConfigError
        if the model's dimensions disagree with the cost or the limits, or ``compile=True`` fails.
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
        self.predictor = make_predictor(model, config.dt, config.integrator)
        n, m, k = self.predictor.state_dim, self.predictor.control_dim, self.predictor.extrinsic_dim
        if m != config.control_dim:
            raise ConfigError(f"model has {m} controls but the config's limits have {config.control_dim}")
        if len(cost.state_weights) != n:
            raise ConfigError(f"model has {n} states but cost.state_weights has {len(cost.state_weights)}")
        if len(cost.control_weights) != m:
            raise ConfigError(f"model has {m} controls but cost.control_weights has {len(cost.control_weights)}")
        self.state_dim, self.control_dim, self.extrinsic_dim = n, m, k
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        dtype = torch.float32 if config.dtype == "float32" else torch.float64
        self.dtype = dtype
        M, H, dt = config.samples, config.steps, config.dt
        self.steps = H
        self._low = torch.tensor(config.control_low, dtype=dtype)
        self._high = torch.tensor(config.control_high, dtype=dtype)
        self._safe = np.asarray(config.safe_command, dtype=float)
        rate = None if config.rate_limit is None else torch.tensor(config.rate_limit, dtype=dtype) * dt
        self._rate_step = rate
        self.noise = GaussianNoise(
            np.asarray(config.noise_covariance), M, H, config.seed, dtype, zero_first=config.include_nominal
        )
        self._tracking = TrackingCritic(cost, dt, dtype)
        self._control_cost = ControlCritic(cost, dt, dtype)
        self._terminal = TerminalCritic(cost, dtype)
        self._perturbation = (
            PerturbationCritic(cost.perturbation_weight, config.temperature, self.noise.inverse)
            if cost.perturbation_weight > 0
            else None
        )
        self._smoother = (
            torch.as_tensor(savgol_matrix(H, config.smoothing_window), dtype=dtype)
            if config.smoothing_window
            else None
        )
        # Preallocated buffers: time-major and column-wise (one column per rollout), so step k reads
        # contiguous (m, M) slabs and each state component is a contiguous row.
        self._noise_buf = torch.empty(H, m, M, dtype=dtype)
        self._proposals = torch.empty(H, m, M, dtype=dtype)
        self._controls = torch.empty(H, m, M, dtype=dtype)
        self._states = torch.empty(H + 1, n, config.keep_samples, dtype=dtype)
        self._state0 = torch.empty(n, M, dtype=dtype)
        self._previous = torch.empty(m, M, dtype=dtype)
        self._extrinsic = torch.empty(k, M, dtype=dtype)
        self._reference = torch.empty(H + 1, n, dtype=dtype)
        self._times = torch.empty(H, dtype=dtype)
        self._costs = torch.zeros(M, dtype=dtype)
        self._offsets = torch.arange(H, dtype=torch.float64) * dt
        self._step = make_step(
            self.predictor,
            self._tracking,
            self._control_cost,
            self._low[:, None],
            self._high[:, None],
            None if rate is None else rate[:, None],
            config.keep_samples,
        )
        self._compiled = False
        if config.compile:
            self._compile()
        self.reset()

    # ----------------------------------------------------------------------------------------- state
    def reset(self, command: np.ndarray | None = None) -> None:
        """Forget the warm start (nominal = ``command`` or the safe command) and restart the generator."""
        initial = self._safe if command is None else self._check_command(command)
        self.nominal = torch.as_tensor(initial, dtype=self.dtype).repeat(self.steps, 1)
        self.previous_command = initial.copy()
        self.last_time: float | None = None
        self.last_result: MppiResult | None = None
        self.last_state: np.ndarray | None = None
        self.last_extrinsic: np.ndarray | None = None
        self.noise.reset()

    def _check_command(self, command: np.ndarray) -> np.ndarray:
        command = np.asarray(command, dtype=float).reshape(-1)
        check_shape("command", command, (self.control_dim,))
        if not np.isfinite(command).all():
            raise ConfigError(f"command={command.tolist()} must be finite")
        return np.clip(command, self._low.numpy(), self._high.numpy())

    def _shift(self, time: float) -> None:
        if self.last_time is None:
            return
        shift = int(round((time - self.last_time) / self.config.dt))
        if shift <= 0:
            return
        shift = min(shift, self.steps)
        tail = self.nominal[-1].clone()
        if shift < self.steps:
            self.nominal[:-shift] = self.nominal[shift:].clone()
        self.nominal[self.steps - shift :] = tail

    # ------------------------------------------------------------------------------------ compilation
    def _compile(self) -> None:
        """Trace the rollout step to one ATen graph and compile it with Inductor (weights frozen).

        ``make_fx`` + ``torch._inductor.compile`` instead of ``torch.compile``: the step is always called
        with the same preallocated buffers, so Dynamo's guards and frame hooks (~50 us a call, 5 ms per
        control step) buy nothing. Freezing folds the network weights into prepacked constants (the
        largest single gain on CPU); the exp-based tanh is several times faster than Inductor's
        vectorized one. The compiled step is checked against the eager one before it is used.
        """
        try:
            import torch._inductor.config as inductor_config
            from torch._inductor import compile as inductor_compile
            from torch.fx.experimental.proxy_tensor import make_fx

            args = self._dummy_step_args()
            with torch.no_grad():
                self._step(*[a.clone() for a in args])  # eager first: lets models fill lazy caches
                graph = make_fx(self._step)(*[a.clone() for a in args])
                options = {"cpp.use_decompose_tanh": True, "freezing": True}
                with inductor_config.patch(options):
                    compiled = inductor_compile(graph, [a.clone() for a in args])
                eager_args, compiled_args = [a.clone() for a in args], [a.clone() for a in args]
                expected = self._step(*eager_args)
                got = compiled(*compiled_args)
        except Exception as exc:  # noqa: BLE001 - any tracing or backend failure becomes one clear error
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            raise ConfigError(
                f"compile=True failed ({type(exc).__name__}: {first_line}); the model must be traceable by "
                "make_fx and torch._inductor needs a C++ compiler; use compile=False"
            ) from exc
        tolerance = 1e-3 if self.dtype == torch.float32 else 1e-8
        pairs = [*zip(expected, got, strict=True), (eager_args[5], compiled_args[5]), (eager_args[7], compiled_args[7])]
        for want, have in pairs:
            if not torch.allclose(want, have, rtol=tolerance, atol=tolerance, equal_nan=True):
                raise ConfigError(
                    f"compile=True: the compiled rollout step differs from the eager one by "
                    f"{float((want - have).abs().max()):.3g}; use compile=False"
                )
        self._step = compiled
        self._compiled = True

    def _dummy_step_args(self) -> tuple[torch.Tensor, ...]:
        M, n, m, k = self.config.samples, self.state_dim, self.control_dim, self.extrinsic_dim
        t = self._times[0]
        t.zero_()
        return (
            t,
            torch.zeros(n, M, dtype=self.dtype),
            torch.zeros(m, M, dtype=self.dtype),
            self._proposals[0].zero_(),
            self._reference[1].zero_(),
            self._costs,
            torch.zeros(k, M, dtype=self.dtype)
            + torch.as_tensor(self._midpoint_extrinsic(), dtype=self.dtype)[:, None],
            self._controls[0],
            self._states[1],
        )

    def _midpoint_extrinsic(self) -> np.ndarray:
        model = getattr(self.predictor, "model", None)
        low, high = getattr(model, "extrinsic_low", None), getattr(model, "extrinsic_high", None)
        plant = getattr(model, "plant", None)
        if low is None and plant is not None:
            low, high = getattr(plant, "extrinsic_low", None), getattr(plant, "extrinsic_high", None)
        if low is None:
            return np.zeros(self.extrinsic_dim)
        return 0.5 * (np.asarray(low, dtype=float) + np.asarray(high, dtype=float))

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

    def solve(self, time: float, state: np.ndarray, extrinsic: np.ndarray, reference: np.ndarray) -> MppiResult:
        """One MPPI step at ``time`` [s] for state (n,), extrinsic (k,) and reference (H+1, n) at
        ``time + k dt``. Shapes are checked (ShapeError); non-finite values give the safe command."""
        n, m, k, H = self.state_dim, self.control_dim, self.extrinsic_dim, self.steps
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
        self._shift(time)
        # no_grad, not inference_mode: the buffers and results stay ordinary tensors callers may modify.
        with torch.no_grad():
            self._state0.copy_(torch.as_tensor(state, dtype=self.dtype)[:, None])
            self._extrinsic.copy_(torch.as_tensor(extrinsic, dtype=self.dtype)[:, None])
            self._previous.copy_(torch.as_tensor(self.previous_command, dtype=self.dtype)[:, None])
            self._reference.copy_(torch.as_tensor(reference, dtype=self.dtype))
            self._times.copy_(self._offsets + time)
            self.noise.sample(self._noise_buf)
            torch.add(self.nominal[:, :, None], self._noise_buf, out=self._proposals)
            self._costs.zero_()
            final = evaluate_rollouts(
                self._step,
                self._times,
                self._state0,
                self._previous,
                self._proposals,
                self._reference,
                self._extrinsic,
                self._costs,
                self._controls,
                self._states,
            )
            costs = self._terminal(self._costs, final, self._reference[H])
            if self._perturbation is not None:
                costs = self._perturbation(costs, self.nominal, self._controls - self.nominal[:, :, None])
            weights, variance, best, effective = mppi_weights(costs, self.config.temperature)
            if effective == 0.0:
                self.last_state, self.last_extrinsic = state, extrinsic
                return self._fallback(time, STATUS_DIVERGED, reference, costs, weights)
            optimal = mppi_update(weights, self._controls)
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
            optimal_controls=self.nominal.clone(),
            costs=costs,
            weights=weights,
            sampled_controls=self._controls.permute(2, 0, 1),
            sampled_states=self._states.permute(2, 0, 1),
            reference=self._reference,
        )
        self.last_result = result
        return result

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
            optimal_controls=self.nominal.clone(),
            costs=costs if costs is not None else torch.full((M,), math.inf, dtype=self.dtype),
            weights=weights if weights is not None else torch.zeros(M, dtype=self.dtype),
            sampled_controls=self._controls.permute(2, 0, 1),
            sampled_states=self._states.permute(2, 0, 1),
            reference=torch.as_tensor(reference, dtype=self.dtype),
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
            raise ShapeError(f"controls: expected shape ({self.steps}, {self.control_dim}), got {tuple(sequence.shape)}")
        with torch.no_grad():
            states = rollout(
                self.predictor,
                self.last_time,
                torch.as_tensor(self.last_state, dtype=self.dtype)[None],
                sequence[None],
                torch.as_tensor(self.last_extrinsic, dtype=self.dtype)[None],
            )
        return states[0]


def time_call(controller: MppiController, time: float, state: np.ndarray, extrinsic: np.ndarray) -> float:
    """Wall-clock milliseconds of one :meth:`MppiController.command` call (for benchmarks)."""
    start = wallclock.perf_counter()
    controller.command(time, state, extrinsic)
    return (wallclock.perf_counter() - start) * 1e3
