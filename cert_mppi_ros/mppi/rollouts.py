r"""The rollout engine of the MPPI step: the fused step and a block of rollouts.

The M rollouts are split into W equal blocks of columns (``MppiConfig.workers``). Every buffer is laid out
(W, ..., M/W) so each block is contiguous, and column-wise inside a block (states (n, M/W), controls
(m, M/W): one column per rollout) so each state component is a contiguous row the compiler vectorizes.

* :func:`make_step` builds the fused step (saturation, model step, running cost; eq. 8), and
  :func:`make_chunk` ``L`` consecutive steps as one function (compiled as one graph: one call per ``L``
  steps instead of per step).
* :func:`evaluate_rollouts` runs the chunks over the horizon, on the buffer views of :func:`chunk_views`.
* :class:`RolloutBlock` owns one block: its predictor, its noise generator, its (optionally compiled)
  step and its private buffers; it draws its perturbations and adds the terminal and perturbation costs.

Next to it: :mod:`.compile` (the step chunk traced and compiled with Inductor) and :mod:`.workers`
(:class:`~.workers.WorkerPool`: blocks 1..W-1 in worker processes on the shared-memory buffers).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from ..core.errors import ConfigError
from .compile import compile_chunk
from .config import CostConfig, MppiConfig
from .critics import ControlCritic, PerturbationCritic, TerminalCritic, TrackingCritic
from .noise import GaussianNoise, block_seed
from .predictors import Predictor, make_predictor

StepFn = Callable[..., tuple[torch.Tensor, torch.Tensor]]
CHUNK_STEPS = 4  # rollout steps per call of the (compiled) chunk: fewer calls, a longer compilation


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
    Column layout (one column per rollout): x (n, B), u_prev, proposal and u_out (m, B), xi (k, B),
    x_out (n, keep), r_next (n,), cost (B,), t a 0-d tensor; ``low``, ``high``, ``rate_step`` are (m, 1).
    The predictor itself sees the usual (B, .) batches as transposed views. Options are resolved here, so
    the returned function has no branches (and compiles to one graph whose kernels write the buffers).
    """

    def saturate(previous: torch.Tensor, proposal: torch.Tensor) -> torch.Tensor:
        if rate_step is None:
            return torch.minimum(torch.maximum(proposal, low), high)
        lower = torch.maximum(previous - rate_step, low)
        upper = torch.minimum(previous + rate_step, high)
        return torch.minimum(torch.maximum(proposal, lower), upper)

    def step(time, state, previous, proposal, reference, cost, extrinsic, control_out, state_out):
        control = saturate(previous, proposal)
        state = predictor.step(time, state.T, control.T, extrinsic.T).T.contiguous()
        cost.copy_(control_cost(tracking(cost, state, reference), control))
        control_out.copy_(control)
        if keep:
            state_out.copy_(state[:, :keep])
        return state, control

    return step


def chunk_length(steps: int, limit: int = CHUNK_STEPS) -> int:
    """The largest divisor of ``steps`` (the horizon H) that is at most ``limit``."""
    return max(d for d in range(1, min(steps, limit) + 1) if steps % d == 0)


def make_chunk(step: StepFn, length: int) -> StepFn:
    """``length`` consecutive calls of ``step`` as one function
    ``(times, x, u_prev, proposals, references, cost, xi, u_out, x_out) -> (x_next, u)``.

    Same arguments as the step's, with a leading ``length`` axis on ``times`` (L,), ``proposals`` and
    ``u_out`` (L, m, B), ``references`` (L, n) (the references the L steps end at) and ``x_out``
    (L, n, keep). Traced, the loop unrolls into one graph.
    """

    def chunk(times, state, previous, proposals, references, cost, extrinsic, controls_out, states_out):
        control = previous
        for j in range(length):
            state, control = step(
                times[j],
                state,
                control,
                proposals[j],
                references[j],
                cost,
                extrinsic,
                controls_out[j],
                states_out[j],
            )
        return state, control

    return chunk


ChunkViews = list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]


def chunk_views(
    length: int,
    times: torch.Tensor,
    proposals: torch.Tensor,
    reference: torch.Tensor,
    controls_out: torch.Tensor,
    states_out: torch.Tensor,
) -> ChunkViews:
    """Per chunk of ``length`` steps, the views ``(times, proposals, references, controls_out, states_out)``
    a chunk reads and writes (see :func:`make_chunk`). The buffers are preallocated, so a block builds the
    views once instead of slicing them at every control step.

    times : (H,) [s]; proposals and controls_out : (H, m, B); reference : (H+1, n); states_out : (H+1, n, K)
    """
    steps = proposals.shape[0]
    if steps % length:
        raise ConfigError(f"chunk length {length} does not divide the horizon of {steps} steps")
    return [
        (
            times[k : k + length],
            proposals[k : k + length],
            reference[k + 1 : k + 1 + length],
            controls_out[k : k + length],
            states_out[k + 1 : k + 1 + length],
        )
        for k in range(0, steps, length)
    ]


def evaluate_rollouts(
    chunk: StepFn,
    views: ChunkViews,
    state0: torch.Tensor,
    previous: torch.Tensor,
    extrinsic: torch.Tensor,
    cost: torch.Tensor,
    first_states: torch.Tensor,
) -> torch.Tensor:
    """Roll a block of B proposals out and accumulate the running cost (8) into ``cost``.

    Parameters
    ----------
    chunk : from :func:`make_chunk`; views : from :func:`chunk_views` over the block's buffers
    state0 : (n, B); previous : (m, B) last applied command; extrinsic : (k, B)
    cost : (B,) zeros on entry, running costs on return; first_states : (n, K) receives the first K
    rollouts' initial states (the rest of the kept states are written through ``views``)

    Returns
    -------
    final states (n, B).
    """
    first_states.copy_(state0[:, : first_states.shape[1]])
    state, control = state0, previous
    for times, proposals, references, controls_out, states_out in views:
        state, control = chunk(
            times, state, control, proposals, references, cost, extrinsic, controls_out, states_out
        )
    return state


@dataclass
class SharedBuffers:
    """The tensors the controller and its rollout blocks exchange (shared memory with workers).

    Inputs: ``state0`` (n,), ``extrinsic`` (k,), ``previous`` (m,) last command, ``reference`` (H+1, n),
    ``times`` (H,), ``nominal`` (H, m) the warm-started sequence. Per block (leading W): ``controls``
    (W, H, m, B) the saturated sampled controls, ``costs`` (W, B) (running, terminal and perturbation
    cost), ``states`` (W, H+1, n, Kb) the states of each block's first ``Kb = min(K, B)`` rollouts (so the
    first K rollouts overall are among them).
    """

    state0: torch.Tensor
    extrinsic: torch.Tensor
    previous: torch.Tensor
    reference: torch.Tensor
    times: torch.Tensor
    nominal: torch.Tensor
    controls: torch.Tensor
    costs: torch.Tensor
    states: torch.Tensor

    @classmethod
    def allocate(cls, dims: tuple[int, int, int], config: MppiConfig, dtype: torch.dtype) -> SharedBuffers:
        n, m, k = dims
        W, H = config.workers, config.steps
        B = config.samples // W
        kept = min(config.keep_samples, B)  # every block keeps its first `kept`: the first K overall are kept
        return cls(
            state0=torch.zeros(n, dtype=dtype),
            extrinsic=torch.zeros(k, dtype=dtype),
            previous=torch.zeros(m, dtype=dtype),
            reference=torch.zeros(H + 1, n, dtype=dtype),
            times=torch.zeros(H, dtype=dtype),
            nominal=torch.zeros(H, m, dtype=dtype),
            controls=torch.zeros(W, H, m, B, dtype=dtype),
            costs=torch.zeros(W, B, dtype=dtype),
            states=torch.zeros(W, H + 1, n, kept, dtype=dtype),
        )

    def share_memory_(self) -> SharedBuffers:
        for f in fields(self):
            getattr(self, f.name).share_memory_()
        return self


class RolloutBlock:
    """Block ``index`` of the rollouts: predictor, noise generator, fused (optionally compiled) step and
    private buffers.

    :meth:`run` reads the inputs from ``buffers``, draws the block's perturbations (its generator is seeded
    by :func:`~.noise.block_seed`; column 0 of block 0 is the nominal sequence itself when
    ``config.include_nominal``), and writes the block's saturated controls, costs (running + terminal +
    perturbation) and kept states.
    """

    def __init__(
        self, model: Any, cost: CostConfig, config: MppiConfig, buffers: SharedBuffers, index: int
    ) -> None:
        self.predictor = make_predictor(model, config.dt, config.integrator)
        n, m, k = self.predictor.state_dim, self.predictor.control_dim, self.predictor.extrinsic_dim
        self.dims = (n, m, k)
        self.dtype = buffers.controls.dtype
        self.buffers, self.index, self.blocks = buffers, index, config.workers
        B = buffers.controls.shape[-1]
        dtype = self.dtype
        self.noise = GaussianNoise(
            np.asarray(config.noise_covariance),
            B,
            config.steps,
            block_seed(config.seed, index, config.workers),
            dtype,
            zero_first=config.include_nominal and index == 0,
        )
        self.perturbation = (
            PerturbationCritic(cost.perturbation_weight, config.temperature, self.noise.inverse)
            if cost.perturbation_weight > 0
            else None
        )
        low = torch.tensor(config.control_low, dtype=dtype)[:, None]
        high = torch.tensor(config.control_high, dtype=dtype)[:, None]
        rate = (
            None
            if config.rate_limit is None
            else torch.tensor(config.rate_limit, dtype=dtype)[:, None] * config.dt
        )
        self.terminal = TerminalCritic(cost, dtype)
        self.chunk_length = chunk_length(config.steps)
        step = make_step(
            self.predictor,
            TrackingCritic(cost, config.dt, dtype),
            ControlCritic(cost, config.dt, dtype),
            low,
            high,
            rate,
            buffers.states.shape[-1],
        )
        self._chunk = make_chunk(step, self.chunk_length)
        self._proposals = torch.zeros(config.steps, m, B, dtype=dtype)
        self._state0 = torch.zeros(n, B, dtype=dtype)
        self._previous = torch.zeros(m, B, dtype=dtype)
        self._extrinsic = torch.zeros(k, B, dtype=dtype)
        self._extrinsic_hint = _midpoint_extrinsic(self.predictor, k)
        self._views = chunk_views(
            self.chunk_length,
            buffers.times,
            self._proposals,
            buffers.reference,
            buffers.controls[index],
            buffers.states[index],
        )
        self._noise_drawn = False  # the proposals hold the next step's perturbations (draw_next)
        self.compiled = False
        self.direct_call = False  # compiled chunk called at its entry (compile.direct_entry)
        if config.compile:
            self._compile()

    def reseed(self, seed: int) -> None:
        """Restart the generator as the block of a controller seeded with ``seed`` (perturbations drawn
        ahead by :meth:`draw_next` are dropped)."""
        self.noise.seed = block_seed(seed, self.index, self.blocks)
        self.noise.reset()
        self._noise_drawn = False

    def draw_next(self) -> None:
        """Draw the standard normals of the next :meth:`run` now (between control steps, off the critical
        path; the generator's next draws, exactly as :meth:`run` would draw them itself)."""
        if not self._noise_drawn:
            with torch.no_grad():
                self.noise.draw(self._proposals)
            self._noise_drawn = True

    def run(self, reseed: int | None = None) -> None:
        """Roll this block out for the current inputs (no autograd); ``reseed`` first restarts the
        generator (:meth:`reseed`). Uses the perturbations of :meth:`draw_next` if drawn, else draws them."""
        b, i = self.buffers, self.index
        with torch.no_grad():
            if reseed is not None:
                self.reseed(reseed)
            self.draw_next()
            self._noise_drawn = False
            self.noise.shape(self._proposals)
            self._proposals.add_(b.nominal[:, :, None])
            self._state0.copy_(b.state0[:, None])
            self._previous.copy_(b.previous[:, None])
            self._extrinsic.copy_(b.extrinsic[:, None])
            costs = b.costs[i]
            costs.zero_()
            final = evaluate_rollouts(
                self._chunk, self._views, self._state0, self._previous, self._extrinsic, costs, b.states[i, 0]
            )
            total = self.terminal(costs, final, b.reference[-1])
            if self.perturbation is not None:
                total = self.perturbation(total, b.nominal, b.controls[i])
            costs.copy_(total)

    def _dummy_chunk_args(self) -> list[torch.Tensor]:
        n, m, k = self.dims
        B, L = self.buffers.controls.shape[-1], self.chunk_length
        generator = torch.Generator().manual_seed(0)
        state = 0.1 * torch.randn(n, B, generator=generator, dtype=self.dtype)
        return [
            0.02 * torch.arange(L, dtype=self.dtype),
            state,
            torch.zeros(m, B, dtype=self.dtype),
            0.1 * torch.randn(L, m, B, generator=generator, dtype=self.dtype),
            torch.zeros(L, n, dtype=self.dtype),
            torch.zeros(B, dtype=self.dtype),
            torch.as_tensor(self._extrinsic_hint, dtype=self.dtype)[:, None].expand(k, B).contiguous(),
            torch.zeros(L, m, B, dtype=self.dtype),
            torch.zeros(L, n, self.buffers.states.shape[-1], dtype=self.dtype),
        ]

    def _compile(self) -> None:
        """Replace the eager chunk by its compiled form (:func:`~.compile.compile_chunk`)."""
        self._chunk = compile_chunk(self._chunk, self._dummy_chunk_args(), self.dtype)
        self.compiled = True
        self.direct_call = bool(getattr(self._chunk, "direct_entry", False))


class NoisePrefetch:
    """Draws a block's next perturbations (:meth:`RolloutBlock.draw_next`) in a background thread.

    :meth:`start` once the block's rollouts are done; :meth:`wait` before the block is run or reseeded
    again. One thread, started at the first :meth:`start` (it inherits the scheduling policy and CPU
    affinity of the thread that starts it); the draw releases the GIL.
    """

    def __init__(self, block: RolloutBlock) -> None:
        self.block = block
        self._executor: ThreadPoolExecutor | None = None
        self._pending: Future | None = None

    def start(self) -> None:
        self.wait()
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mppi-noise")
        self._pending = self._executor.submit(self.block.draw_next)

    def wait(self) -> None:
        """Block until the draw in flight, if any, is done (re-raising its error)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def close(self) -> None:
        """Finish the draw in flight and stop the thread (idempotent)."""
        self.wait()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None


def _midpoint_extrinsic(predictor: Predictor, k: int) -> np.ndarray:
    """A representative extrinsic input for tracing: the centre of the model's (or its plant's) box."""
    model = getattr(predictor, "model", None)
    for owner in (model, getattr(model, "plant", None), getattr(model, "model", None)):
        low, high = getattr(owner, "extrinsic_low", None), getattr(owner, "extrinsic_high", None)
        if low is not None and high is not None:
            return 0.5 * (np.asarray(low, dtype=float) + np.asarray(high, dtype=float))
    return np.zeros(k)
