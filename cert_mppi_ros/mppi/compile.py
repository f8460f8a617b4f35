"""The compiled rollout chunk: ``make_fx`` tracing, :func:`~.columnize.columnize` and Inductor."""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext

import torch

from ..core.errors import ConfigError
from .columnize import columnize

COMPILE_CACHE_ENV = "CERT_MPPI_COMPILE_CACHE"
# Inductor's vectorized tanh with use_decompose_tanh, its exp() (a call of Sleef's expf_u10) replaced by the
# inline exp_u20 of ATen's Vectorized types (every ISA has it; Vectorized<double> maps it to exp()).
INLINE_TANH = "decltype({x})(2) / (decltype({x})(1) + (decltype({x})(-2) * {x}).exp_u20()) - decltype({x})(1)"


def compile_cache_enabled() -> bool:
    """Whether compiled chunks go through Inductor's on-disk FX graph cache (``CERT_MPPI_COMPILE_CACHE``, 1 by
    default, 0 to compile every time).

    A hit loads the generated code of an earlier compile of the same graph and constants (the same output
    file: checked with ``TORCH_LOGS=output_code``) in 10-15 s instead of compiling it in 20-45 s on these 2
    cores; the chunk is then checked against the eager one like a fresh compile. Per-step timings of hits
    and fresh compiles, interleaved A/B with ``cert-mppi bench mppi``, overlapped within this machine's noise
    (8.9-19.7 ms for the same configuration).
    """
    value = os.environ.get(COMPILE_CACHE_ENV, "1")
    if value not in ("0", "1"):
        raise ConfigError(f"{COMPILE_CACHE_ENV}={value!r} must be 0 or 1")
    return value == "1"


@contextmanager
def inline_exp_tanh() -> Iterator[bool]:
    """While active, Inductor's C++ code computes a vectorized tanh as ``2 / (1 + exp(-2 x)) - 1`` with ATen's
    inline ``exp_u20`` (tanh within 1.8e-7 of float64's over [-12, 12]) instead of a call of Sleef's
    ``expf16_u10``; yields whether the code generator could be changed.

    A call clobbers every vector register, so the 32 calls of a rollout step of the 2 x 16 residual
    spill and reload its activations around each one; inline, the compiler schedules the whole step.
    Measured, one 4-step chunk of 1500 rollouts, with contracted multiply-adds (``compile_chunk``):
    15-21 % faster (docs/mppi.md). It replaces ``CppVecOverrides.tanh``, an internal of torch (2.13
    here), only for the duration of the block; where it is not found, nothing is replaced (the chunk
    compiles with Sleef's exp, slower but equal within float tolerance) and this yields False.
    """
    try:
        from torch._inductor.codegen.cpp import CppVecOverrides

        original = CppVecOverrides.__dict__["tanh"]
    except (ImportError, KeyError):
        yield False
        return

    def tanh(x: str) -> str:
        return INLINE_TANH.format(x=x)

    CppVecOverrides.tanh = staticmethod(tanh)
    try:
        yield True
    finally:
        CppVecOverrides.tanh = original


def direct_entry(compiled: Callable, arity: int) -> Callable | None:
    """The compiled graph's own entry, called without AOT autograd's runtime wrappers, or None.

    ``torch._inductor.compile`` returns Dynamo's disable wrapper around AOT autograd's ``forward``, which
    prepends the frozen parameters, goes through the runtime wrapper and the freezing wrapper (which drops
    the frozen parameters again) to ``CompiledFxGraph.current_callable``: about 4.5 us of Python a call,
    0.2 ms per control step at 50 calls (measured here: 14.8 -> 10.3 us per call of a 16-rollout chunk).
    For an inference graph those layers only reorder the arguments, so the entry is called with the
    arguments they would pass it. The layers are internals of torch (2.13 here): when they are not found
    as expected, this returns None and the chunk goes through ``compiled`` itself. Either way
    :func:`compile_chunk` checks the function it returns against the eager chunk.
    """
    try:
        outer = inspect.getclosurevars(compiled.__wrapped__).nonlocals  # type: ignore[attr-defined]
        params = list(outer["params_buffers_flat"])
        inner = inspect.getclosurevars(outer["compiled_fn"]).nonlocals["_inner_compiled_fn"]
        names = inspect.getclosurevars(inner).nonlocals
        graph, keep = names["optimized_function"], list(names["preserved_arg_indices"])
        offsets, last = list(names["unwrapped_args_offsets"]), int(names["max_offset_idx"])
        entry = graph.current_callable
    except (AttributeError, KeyError, TypeError, ValueError):
        return None
    if not callable(entry) or any(offsets) or last != len(params) - 1:
        return None
    total = len(params) + arity
    if keep != list(range(len(params), total)):  # the inputs must be exactly the chunk's arguments
        return None

    def call(*chunk_args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return entry(list(chunk_args))  # the entry consumes (clears) its list

    call.direct_entry = True  # type: ignore[attr-defined]
    return call


def _same_results(candidate: Callable, reference: Callable, fresh: Callable[[], list[torch.Tensor]]) -> bool:
    """Whether ``candidate`` returns and writes (into its arguments) bit for bit what ``reference`` does."""
    mine, theirs = fresh(), fresh()
    got, want = candidate(*mine), reference(*theirs)
    if not isinstance(got, list | tuple) or len(got) != len(want):
        return False
    pairs = [*zip(got, want, strict=True), *zip(mine, theirs, strict=True)]
    return all(torch.equal(a, b) for a, b in pairs)


def compile_chunk(chunk: Callable, args: list[torch.Tensor], dtype: torch.dtype) -> Callable:
    """Trace ``chunk`` (called on tensors like ``args``) to one ATen graph, compile it with Inductor (weights
    frozen) and return the compiled function, checked against ``chunk`` at ``dtype``'s tolerance.

    ``make_fx`` + ``torch._inductor.compile`` instead of ``torch.compile``: the chunk is always called
    with the same preallocated buffers, so Dynamo's guards and frame hooks (~50 us a call) buy nothing;
    a chunk of up to ``rollouts.CHUNK_STEPS`` steps per call divides the remaining per-call cost (~25 us) by as
    much. :func:`~.columnize.columnize` expands the small dense layers into per-column arithmetic, so
    the network, the plant and the cost fuse into a few vectorized loops (no GEMM calls, activations
    in registers: 9.2 -> 5.5 ms per block of 750 rollouts with the 2 x 16 residual); freezing folds
    the remaining weights into constants; the exp-based tanh is several times faster than Inductor's
    vectorized one, and faster again with an inline exp (:func:`inline_exp_tanh`); multiply-adds are
    contracted to FMA instructions (``-ffp-contract=fast``: one rounding instead of two, so results
    differ from the eager chunk's by float rounding); the C++ wrapper calls the kernels without a Python
    statement per kernel and buffer (~18 us a step). The compiled chunk is checked against the eager
    one, and fed its own outputs, before it is used.
    """
    try:
        import torch._inductor.config as inductor_config
        from torch._guards import TracingContext, tracing
        from torch._inductor import compile as inductor_compile
        from torch._subclasses.fake_tensor import FakeTensorMode
        from torch.fx.experimental.proxy_tensor import make_fx
        from torch.fx.experimental.symbolic_shapes import ShapeEnv
        from torch.fx.passes.fake_tensor_prop import FakeTensorProp

        def fresh() -> list[torch.Tensor]:
            return [a.clone() for a in args]

        with torch.no_grad():
            chunk(*fresh())  # eager first: lets models fill lazy caches outside the graph
            graph = make_fx(chunk)(*fresh())
            columnize(graph)
            # One fake mode for every node's metadata: the C++ wrapper requires it. With a shape env, in a
            # tracing context, Inductor's FX graph cache (on disk) serves the same graph to the next
            # process instead of compiling it again (see compile_cache_enabled).
            cache = compile_cache_enabled()
            fake_mode = FakeTensorMode(allow_non_fake_inputs=True, shape_env=ShapeEnv() if cache else None)
            FakeTensorProp(graph, mode=fake_mode).propagate(*fresh())
            options = {
                "cpp.use_decompose_tanh": True,
                "cpp.enable_floating_point_contract_flag": "fast",
                # one loop for all the steps of a chunk (the default, 64 nodes per fused kernel, cut it
                # into a loop per step with its values in buffers allocated at every call)
                "max_fusion_size": 4096,
                "freezing": True,
                "cpp_wrapper": True,
            }
            context = tracing(TracingContext(fake_mode)) if cache else nullcontext()
            with inductor_config.patch(options), context, inline_exp_tanh():
                compiled = inductor_compile(graph, fresh())
            direct = direct_entry(compiled, len(args))
            if direct is not None and _same_results(direct, compiled, fresh):
                compiled = direct
            eager_args, compiled_args = fresh(), fresh()
            expected = chunk(*eager_args)
            got = compiled(*compiled_args)
            compiled(args[0], got[0], got[1], *fresh()[3:])  # outputs must be valid next inputs
    except Exception as exc:
        first_line = str(exc).splitlines()[0] if str(exc) else ""
        raise ConfigError(
            f"compile=True failed ({type(exc).__name__}: {first_line}); the model must be traceable by "
            "make_fx and torch._inductor needs a C++ compiler; use compile=False"
        ) from exc
    tolerance = 1e-3 if dtype == torch.float32 else 1e-8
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
    return compiled
