r"""The rollout engine of the MPPI step: the fused step, a block of rollouts, and worker processes.

The M rollouts are split into W equal blocks of columns (``MppiConfig.workers``). Every buffer is laid out
(W, ..., M/W) so each block is contiguous, and column-wise inside a block (states (n, M/W), controls
(m, M/W): one column per rollout) so each state component is a contiguous row the compiler vectorizes.

* :func:`make_step` builds the fused step (saturation, model step, running cost; eq. 8), and
  :func:`make_chunk` ``L`` consecutive steps as one function (compiled as one graph: one call per ``L``
  steps instead of per step).
* :func:`evaluate_rollouts` runs the chunks over the horizon, on the buffer views of :func:`chunk_views`.
* :class:`RolloutBlock` owns one block: its predictor, its noise generator, its (optionally compiled)
  step and its private buffers; it draws its perturbations and adds the terminal and perturbation costs.
* :class:`WorkerPool` runs blocks 1..W-1 in worker processes on shared-memory buffers while the calling
  process runs block 0: one message per control step and worker, instead of an OpenMP fork/join per
  kernel (which stalls whenever another process holds a core), and no more processes than blocks.
"""

from __future__ import annotations

import multiprocessing.connection
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from ..core.errors import ConfigError
from .columnize import columnize
from .config import CostConfig, MppiConfig
from .critics import ControlCritic, PerturbationCritic, TerminalCritic, TrackingCritic
from .noise import GaussianNoise, block_seed
from .predictors import Predictor, make_predictor

StepFn = Callable[..., tuple[torch.Tensor, torch.Tensor]]

WORKER_START_TIMEOUT_S = 600.0  # spawning, importing torch and compiling can take minutes on a busy machine
CHUNK_STEPS = 2  # rollout steps per call of the (compiled) chunk: fewer calls, a longer compilation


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

    def step(time, state, previous, proposal, reference, cost, extrinsic, control_out, state_out):  # type: ignore[no-untyped-def]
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

    def chunk(times, state, previous, proposals, references, cost, extrinsic, controls_out, states_out):  # type: ignore[no-untyped-def]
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
        self.compiled = False
        if config.compile:
            self._compile()

    def reseed(self, seed: int) -> None:
        """Restart the generator as the block of a controller seeded with ``seed``."""
        self.noise.seed = block_seed(seed, self.index, self.blocks)
        self.noise.reset()

    def run(self, reseed: int | None = None) -> None:
        """Roll this block out for the current inputs (no autograd); ``reseed`` first restarts the
        generator (:meth:`reseed`)."""
        b, i = self.buffers, self.index
        with torch.no_grad():
            if reseed is not None:
                self.reseed(reseed)
            self.noise.sample(self._proposals)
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
        """Trace the chunk of steps to one ATen graph and compile it with Inductor (weights frozen).

        ``make_fx`` + ``torch._inductor.compile`` instead of ``torch.compile``: the chunk is always called
        with the same preallocated buffers, so Dynamo's guards and frame hooks (~50 us a call) buy nothing;
        a chunk of up to ``CHUNK_STEPS`` steps per call divides the remaining per-call cost (~25 us) by as
        much. :func:`~.columnize.columnize` expands the small dense layers into per-column arithmetic, so
        the network, the plant and the cost fuse into a few vectorized loops (no GEMM calls, activations
        in registers: 9.2 -> 5.5 ms per block of 750 rollouts with the 2 x 16 residual); freezing folds
        the remaining weights into constants; the exp-based tanh is several times faster than Inductor's
        vectorized one; the C++ wrapper calls the kernels without a Python statement per kernel and
        buffer (~18 us a step). The compiled chunk is checked against the eager
        one, and fed its own outputs, before it is used.
        """
        try:
            import torch._inductor.config as inductor_config
            from torch._inductor import compile as inductor_compile
            from torch._subclasses.fake_tensor import FakeTensorMode
            from torch.fx.experimental.proxy_tensor import make_fx
            from torch.fx.passes.fake_tensor_prop import FakeTensorProp

            args = self._dummy_chunk_args()

            def fresh() -> list[torch.Tensor]:
                return [a.clone() for a in args]

            with torch.no_grad():
                self._chunk(*fresh())  # eager first: lets models fill lazy caches outside the graph
                graph = make_fx(self._chunk)(*fresh())
                columnize(graph)
                # One fake mode for every node's metadata: the C++ wrapper requires it.
                FakeTensorProp(graph, mode=FakeTensorMode(allow_non_fake_inputs=True)).propagate(*fresh())
                options = {"cpp.use_decompose_tanh": True, "freezing": True, "cpp_wrapper": True}
                with inductor_config.patch(options):
                    compiled = inductor_compile(graph, fresh())
                eager_args, compiled_args = fresh(), fresh()
                expected = self._chunk(*eager_args)
                got = compiled(*compiled_args)
                compiled(args[0], got[0], got[1], *fresh()[3:])  # outputs must be valid next inputs
        except Exception as exc:
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            raise ConfigError(
                f"compile=True failed ({type(exc).__name__}: {first_line}); the model must be traceable by "
                "make_fx and torch._inductor needs a C++ compiler; use compile=False"
            ) from exc
        tolerance = 1e-3 if self.dtype == torch.float32 else 1e-8
        pairs = [
            *zip(expected, got, strict=True),
            (eager_args[5], compiled_args[5]),
            (eager_args[7], compiled_args[7]),
        ]
        for want, have in pairs:
            if not torch.allclose(want, have, rtol=tolerance, atol=tolerance, equal_nan=True):
                raise ConfigError(
                    f"compile=True: the compiled rollout chunk differs from the eager one by "
                    f"{float((want - have).abs().max()):.3g}; use compile=False"
                )
        self._chunk = compiled
        self.compiled = True


def _midpoint_extrinsic(predictor: Predictor, k: int) -> np.ndarray:
    """A representative extrinsic input for tracing: the centre of the model's (or its plant's) box."""
    model = getattr(predictor, "model", None)
    for owner in (model, getattr(model, "plant", None), getattr(model, "model", None)):
        low, high = getattr(owner, "extrinsic_low", None), getattr(owner, "extrinsic_high", None)
        if low is not None and high is not None:
            return 0.5 * (np.asarray(low, dtype=float) + np.asarray(high, dtype=float))
    return np.zeros(k)


def _worker_main(
    conn: multiprocessing.connection.Connection,
    model: Any,
    cost: CostConfig,
    config: MppiConfig,
    buffers: SharedBuffers,
    index: int,
) -> None:
    """Worker process: build block ``index``, then run it on every message until ``None``.

    A message is the ``reseed`` argument of :meth:`RolloutBlock.run` (an int or ``False``: no reseed); the
    reply is ``("ok", CPU seconds)`` or ``("error", traceback)``."""
    try:
        torch.set_num_threads(1)
        block = RolloutBlock(model, cost, config, buffers, index)
        conn.send(("ready", block.compiled))
    except BaseException as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        try:
            start = time.thread_time()
            block.run(reseed=None if message is False else int(message))
            conn.send(("ok", time.thread_time() - start))  # CPU seconds of this block's rollouts
        except BaseException:
            conn.send(("error", traceback.format_exc(limit=3)))


class WorkerPool:
    """Worker processes running blocks 1..W-1 (one :class:`RolloutBlock` each) on the shared ``buffers``;
    the calling process runs block 0 between :meth:`start` and :meth:`wait`.

    Started with the 'spawn' method (safe with torch threads); each worker uses one torch thread. The model
    must be picklable.
    """

    def __init__(self, model: Any, cost: CostConfig, config: MppiConfig, buffers: SharedBuffers) -> None:
        import torch.multiprocessing as mp

        context = mp.get_context("spawn")
        self.connections: list[multiprocessing.connection.Connection] = []
        self.processes: list[Any] = []
        self.last_cpu_s: list[float] = []
        self.indices = list(range(1, config.workers))
        try:
            for index in self.indices:
                parent, child = context.Pipe()
                process = context.Process(
                    target=_worker_main,
                    args=(child, model, cost, config, buffers, index),
                    name=f"mppi-rollouts-{index}",
                    daemon=True,
                )
                process.start()
                child.close()
                self.connections.append(parent)
                self.processes.append(process)
            for index, conn in zip(self.indices, self.connections, strict=True):
                if not conn.poll(WORKER_START_TIMEOUT_S):
                    raise ConfigError(
                        f"MPPI worker {index} did not start within {WORKER_START_TIMEOUT_S:.0f} s"
                    )
                status, detail = conn.recv()
                if status != "ready":
                    raise ConfigError(f"MPPI worker {index} failed to start: {detail}")
        except Exception as exc:
            self.close()
            if isinstance(exc, ConfigError):
                raise
            hint = ""
            if "bootstrapping phase" in str(exc) or isinstance(exc, EOFError):
                hint = (
                    "; worker processes are spawned, so a script that builds the controller must guard its "
                    "entry point with `if __name__ == '__main__':`"
                )
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise ConfigError(
                f"MPPI workers could not start ({type(exc).__name__}: {first_line}){hint}"
            ) from exc

    def _exit_code(self, position: int) -> object:
        return self.processes[position].exitcode

    def start(self, reseed: int | None = None) -> str | None:
        """Signal every worker to run its block once (``reseed``: restart their generators first for that
        controller seed); returns None, or the first error text (a worker that is gone)."""
        for position, conn in enumerate(self.connections):
            try:
                conn.send(False if reseed is None else int(reseed))
            except (OSError, ValueError):
                return f"worker {self.indices[position]} is gone (exit code {self._exit_code(position)})"
        return None

    def wait(self, timeout: float) -> str | None:
        """Wait for every worker's reply (``timeout`` seconds at most each); returns None, or the first
        error text. The CPU seconds each worker spent are left in :attr:`last_cpu_s`."""
        error = None
        self.last_cpu_s = [float("nan")] * len(self.connections)
        for position, conn in enumerate(self.connections):
            index = self.indices[position]
            try:
                if not conn.poll(timeout):
                    error = error or f"worker {index} did not answer within {timeout:g} s"
                    continue
                status, detail = conn.recv()
            except (EOFError, OSError):
                error = error or f"worker {index} exited (exit code {self._exit_code(position)})"
                continue
            if status != "ok":
                error = error or f"worker {index}: {detail}"
            else:
                self.last_cpu_s[position] = float(detail)
        return error

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        for conn in self.connections:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
        for process in self.processes:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)
        for conn in self.connections:
            conn.close()
        self.connections, self.processes = [], []
