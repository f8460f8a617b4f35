"""The MPPI step: LQR limit, weights, limits, warm start, determinism, bad input and compilation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.errors import ConfigError, ShapeError
from cert_mppi_ros.mppi import (
    STATUS_DIVERGED,
    STATUS_NONFINITE_INPUT,
    STATUS_WORKER_FAILED,
    CostConfig,
    MppiConfig,
    MppiController,
    default_config,
    default_cost,
    mppi_update,
    mppi_weights,
)
from cert_mppi_ros.mppi.optimizer import savgol_matrix
from cert_mppi_ros.plants import make_plant

DT, H = 0.1, 10
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[0.0], [DT]])
Q, R, QF = np.diag([1.0, 0.1]), np.array([[0.5]]), np.diag([2.0, 0.2])
LQ_COST = CostConfig(state_weights=(1.0, 0.1), control_weights=(0.5,), terminal_weights=(2.0, 0.2))


class DoubleIntegrator:
    """x+ = A x + B u at DT (a DiscreteDynamics); the extrinsic input is unused."""

    state_dim, control_dim, extrinsic_dim = 2, 1, 1

    def step(self, time, state, control, extrinsic, dt):
        return torch.stack([state[..., 0] + DT * state[..., 1], state[..., 1] + DT * control[..., 0]], -1)


def lqr_first_command(x0: np.ndarray) -> float:
    """Finite-horizon LQR for J = sum_k (x_{k+1}' Q x_{k+1} + u_k' R u_k) DT + x_H' Qf x_H."""
    P = Q * DT + QF
    gain = None
    for _ in range(H):
        gain = np.linalg.solve(R * DT + B.T @ P @ B, B.T @ P @ A)
        P = Q * DT + A.T @ P @ (A - B @ gain)
    return float(-(gain @ x0)[0])


def _lq_controller(samples: int, seed: int) -> MppiController:
    config = MppiConfig.from_std(
        (1.0,),
        control_low=(-50.0,),
        control_high=(50.0,),
        samples=samples,
        horizon=H * DT,
        dt=DT,
        temperature=0.2,
        seed=seed,
        integrator="discrete",
        dtype="float64",
    )
    return MppiController(DoubleIntegrator(), LQ_COST, config)


def test_mppi_command_approaches_lqr_as_samples_grow() -> None:
    x0 = np.array([1.0, 0.0])
    u_star = lqr_first_command(x0)
    reference = np.zeros((H + 1, 2))
    errors = {}
    for samples in (16, 256, 4096):
        per_seed = []
        for seed in range(3):
            controller = _lq_controller(samples, seed)
            for _ in range(15):  # repeated solves at the same state: the fixed point is the LQ optimum
                result = controller.solve(0.0, x0, np.zeros(1), reference)
            per_seed.append(abs(result.command[0] - u_star))
        errors[samples] = float(np.mean(per_seed))
    assert errors[4096] < errors[256] < errors[16], errors
    assert errors[4096] < 0.03 * abs(u_star), errors


def test_weights_follow_eq9_and_ignore_nonfinite_costs() -> None:
    costs = torch.tensor([3.0, 1.0, float("nan"), 2.0, float("inf")], dtype=torch.float64)
    weights, variance, best, effective = mppi_weights(costs, temperature=0.5)
    finite = np.array([3.0, 1.0, 2.0])
    expected = np.exp(-(finite - 1.0) / 0.5)
    expected /= expected.sum()
    np.testing.assert_allclose(weights.numpy()[[0, 1, 3]], expected, rtol=1e-12)
    assert weights[2] == 0 and weights[4] == 0
    assert variance == pytest.approx(np.var(finite))
    assert best == 1.0
    assert effective == pytest.approx(1.0 / np.sum(expected**2))
    none, variance, best, effective = mppi_weights(torch.full((3,), float("nan")), 1.0)
    assert torch.all(none == 0) and effective == 0.0 and math.isnan(variance)
    controls = torch.arange(12.0).reshape(2, 2, 3)  # (H, m, M)
    w = torch.tensor([0.2, 0.3, 0.5])
    np.testing.assert_allclose(mppi_update(w, controls).numpy(), (controls * w).sum(-1).numpy())


def test_savgol_smoother_reproduces_quadratics() -> None:
    steps = 20
    S = savgol_matrix(steps, 7)
    t = np.arange(steps, dtype=float)
    for poly in (np.ones(steps), t, 0.3 * t**2 - t + 2):
        np.testing.assert_allclose(S @ poly, poly, atol=1e-9)
    noisy = np.sin(0.3 * t) + np.random.default_rng(0).normal(0, 0.2, steps)
    assert np.abs(np.diff(S @ noisy)).sum() < np.abs(np.diff(noisy)).sum()


def _bicycle(**overrides: object) -> MppiController:
    config = default_config("bicycle", samples=64, horizon=0.4, **overrides)
    return MppiController(make_plant("bicycle"), default_cost("bicycle"), config)


def _straight_reference(x0: np.ndarray, steps: int, dt: float = 0.02) -> np.ndarray:
    t = np.arange(steps + 1) * dt
    return np.stack([x0[0] + 10 * t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 10.0)], -1)


def test_sampled_controls_respect_box_and_rate_limits() -> None:
    controller = _bicycle(rate_limit=(0.5, 4.0), noise_std=(0.3, 3.0))
    x0 = np.array([0.0, 1.0, 0.2, 9.0])
    controller.reset(command=np.array([0.1, 0.0]))
    result = controller.solve(0.0, x0, np.array([0.6, 2.0]), _straight_reference(x0, controller.steps))
    u = result.sampled_controls.numpy()  # (M, H, m)
    low, high = np.array(controller.config.control_low), np.array(controller.config.control_high)
    assert np.all(u >= low - 1e-6) and np.all(u <= high + 1e-6)
    steps = np.diff(np.concatenate([np.broadcast_to([0.1, 0.0], (u.shape[0], 1, 2)), u], 1), axis=1)
    assert np.all(np.abs(steps) <= np.array([0.5, 4.0]) * 0.02 + 1e-6)
    assert abs(result.command[0] - 0.1) <= 0.5 * 0.02 + 1e-6  # float32 rollouts
    assert result.sampled_states.shape == (64, controller.steps + 1, 4)
    np.testing.assert_allclose(result.sampled_states[:, 0].numpy(), np.broadcast_to(x0, (64, 4)), atol=1e-6)


def test_warm_start_shifts_by_elapsed_steps() -> None:
    controller = _bicycle()
    controller.nominal = torch.arange(controller.steps * 2, dtype=controller.dtype).reshape(-1, 2)
    old = controller.nominal.clone()
    controller.last_time = controller.nominal_time = 1.0
    controller._shift(1.06)  # three 20 ms steps
    torch.testing.assert_close(controller.nominal[:-3], old[3:])
    torch.testing.assert_close(controller.nominal[-3:], old[-1].expand(3, 2))
    assert controller.nominal_time == pytest.approx(1.06)
    shifted = controller.nominal.clone()
    controller._shift(1.05)  # time going backwards by less than a step: no shift, the grid is kept
    torch.testing.assert_close(controller.nominal, shifted)
    assert controller.nominal_time == pytest.approx(1.06)
    controller._shift(0.5)  # a clock that went back: no shift, the grid restarts there
    assert controller.nominal_time == 0.5
    controller._shift(100.0)  # longer than the horizon: all the last element
    torch.testing.assert_close(controller.nominal, old[-1].expand_as(old))
    assert controller.nominal_time == 100.0


def test_warm_start_of_calls_between_grid_points_does_not_drift() -> None:
    """20 Hz calls on a 50 Hz rollout grid (2.5 steps apart) with +-4 ms timer jitter: the warm start
    is shifted by 2 or 3 steps as the time actually elapsed says. Rounding each interval on its own would
    drift (round(2.5) = 2 every time: 10 ms behind per call); the sequence's own start time stays within
    half a step of the call instead."""
    controller = _bicycle()
    controller.nominal = torch.arange(controller.steps * 2, dtype=controller.dtype).reshape(-1, 2)
    rng = np.random.default_rng(0)
    controller.last_time = None
    shifted = 0
    for k in range(400):
        time = 10.0 + 0.05 * k + rng.uniform(-0.004, 0.004)
        before = controller.nominal_time
        controller._shift(time)
        if before is not None:
            shifted += round((controller.nominal_time - before) / controller.config.dt)
        controller.last_time = time
        assert abs(controller.nominal_time - time) <= 0.5 * controller.config.dt + 1e-9
    assert shifted == round((controller.nominal_time - 10.0) / controller.config.dt)
    assert abs(shifted - 399 * 2.5) <= 1


def test_fixed_seed_gives_identical_commands() -> None:
    x0 = np.array([0.0, 0.5, 0.0, 10.0])
    xi = np.array([0.5, 3.0])

    def run(seed: int) -> np.ndarray:
        controller = _bicycle(seed=seed)
        out, x = [], x0.copy()
        for i in range(4):
            u = controller.solve(0.05 * i, x, xi, _straight_reference(x, controller.steps)).command
            out.append(u)
            x = x + 0.05 * make_plant("bicycle").derivative(0.0, x[None], u[None], xi[None])[0]
        return np.array(out)

    first, second, other = run(7), run(7), run(8)
    np.testing.assert_array_equal(first, second)
    assert not np.array_equal(first, other)


@pytest.mark.parametrize("covariance", ["diagonal", "full"])
def test_perturbations_drawn_ahead_give_the_commands_drawn_in_the_step(covariance: str) -> None:
    """prefetch_noise draws the next step's perturbations in a background thread after the rollouts; the
    commands, costs and sampled controls are those of drawing them in the step, bit for bit, also across
    reset() and reseed() (which drop the draw made ahead)."""
    x0 = np.array([0.0, 0.5, 0.0, 10.0])
    xi = np.array([0.5, 3.0])
    overrides: dict[str, object] = {"seed": 3}
    if covariance == "full":
        overrides["noise_covariance"] = ((0.04, 0.03), (0.03, 1.0))

    def run(controller: MppiController) -> list[np.ndarray]:
        out, x = [], x0.copy()
        for i in range(8):
            if i == 3:
                controller.reset()
            if i == 6:
                controller.reseed(9)
            result = controller.solve(0.05 * i, x, xi, _straight_reference(x, controller.steps))
            out += [result.command, result.costs.numpy().copy(), result.sampled_controls.numpy().copy()]
            x = x + 0.05 * make_plant("bicycle").derivative(0.0, x[None], result.command[None], xi[None])[0]
        return out

    ahead = _bicycle(prefetch_noise=True, **overrides)
    inside = _bicycle(prefetch_noise=False, **overrides)
    assert ahead._prefetch is not None and inside._prefetch is None
    for a, b in zip(run(ahead), run(inside), strict=True):
        np.testing.assert_array_equal(a, b)
    ahead.close()
    with pytest.raises(ConfigError, match="prefetch_noise='yes'"):
        default_config("bicycle", prefetch_noise="yes")


def test_nonfinite_input_gives_the_safe_command_and_a_flag() -> None:
    controller = _bicycle(safe_command=(0.0, -2.0))
    x0 = np.array([0.0, 0.0, 0.0, 10.0])
    xi = np.array([0.9, 0.0])
    reference = _straight_reference(x0, controller.steps)
    for state, ext, ref in (
        (np.array([np.nan, 0.0, 0.0, 10.0]), xi, reference),
        (x0, np.array([np.inf, 0.0]), reference),
        (x0, xi, np.where(np.arange(reference.size).reshape(reference.shape) == 7, np.nan, reference)),
    ):
        result = controller.solve(0.0, state, ext, ref)
        assert result.status == STATUS_NONFINITE_INPUT and not result.ok
        np.testing.assert_array_equal(result.command, [0.0, -2.0])
    good = controller.solve(0.05, x0, xi, reference)
    assert good.ok and np.isfinite(good.command).all()
    with pytest.raises(ShapeError, match="reference"):
        controller.solve(0.1, x0, xi, reference[:-1])
    with pytest.raises(ShapeError, match="state"):
        controller.solve(0.1, x0[:3], xi, reference)


class Exploding:
    """A model that diverges: every rollout's cost becomes non-finite."""

    state_dim, control_dim, extrinsic_dim = 2, 1, 1

    def derivative(self, time, state, control, extrinsic):
        return torch.full_like(state, float("nan"))


def test_diverging_model_gives_the_safe_command_and_a_flag() -> None:
    config = default_config("duffing", samples=32, horizon=0.2)
    controller = MppiController(Exploding(), default_cost("duffing"), config)
    result = controller.solve(0.0, np.array([0.5, 0.0]), np.array([0.5]), np.zeros((controller.steps + 1, 2)))
    assert result.status == STATUS_DIVERGED
    np.testing.assert_array_equal(result.command, [0.0])
    assert float(result.weights.sum()) == 0.0


def test_command_uses_the_reference_provider() -> None:
    controller = _bicycle()
    with pytest.raises(ConfigError, match="reference provider"):
        controller.command(0.0, np.zeros(4), np.array([0.9, 0.0]))
    calls = []

    def provider(time: float, state: np.ndarray, times: np.ndarray) -> np.ndarray:
        calls.append(times)
        return _straight_reference(state, len(times) - 1)

    controller.reference = provider
    u = controller.command(0.3, np.array([0.0, 0.0, 0.0, 10.0]), np.array([0.9, 0.0]))
    assert u.shape == (2,) and controller.last_result.ok
    np.testing.assert_allclose(calls[0], 0.3 + 0.02 * np.arange(controller.steps + 1))
    assert controller.predict().shape == (controller.steps + 1, 4)


class LinearDuffing:
    """x+ = x @ A^T + u @ B^T (a matrix-product model, like a Koopman predictor) on the Duffing shapes."""

    state_dim, control_dim, extrinsic_dim = 2, 1, 1
    A = torch.tensor([[1.0, 0.02], [-0.02, 0.994]])
    B = torch.tensor([[0.0], [0.02]])

    def step(self, time, state, control, extrinsic, dt):
        return state @ self.A.T + control @ self.B.T


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit internals used by Inductor
@pytest.mark.parametrize("model", [make_plant("duffing"), LinearDuffing()], ids=["plant", "matmul"])
def test_compiled_step_matches_the_eager_one(model: object) -> None:
    def commands(compile_: bool) -> np.ndarray:
        config = default_config(
            "duffing",
            samples=48,
            horizon=0.2,
            compile=compile_,
            seed=3,
            integrator="euler" if hasattr(model, "derivative") else "discrete",
        )
        controller = MppiController(model, default_cost("duffing"), config)
        # torch 2.13: the compiled chunk is called at its entry, past AOT autograd's wrappers
        assert controller._block.direct_call == compile_
        x, out = np.array([0.5, 0.0]), []
        for i in range(3):
            t = 0.05 * i
            reference = np.stack([np.sin(0.5 * (t + 0.02 * np.arange(11))), np.zeros(11)], -1)
            out.append(controller.solve(t, x, np.array([0.5]), reference).command)
        return np.array(out)

    np.testing.assert_allclose(commands(True), commands(False), rtol=1e-4, atol=1e-4)


def test_the_direct_entry_is_refused_when_the_wrappers_are_not_as_expected() -> None:
    from cert_mppi_ros.mppi.compile import _same_results, direct_entry

    def plain(x: torch.Tensor) -> tuple[torch.Tensor]:
        return (x + 1,)

    assert direct_entry(plain, 1) is None  # no Dynamo wrapper around it

    def fresh() -> list[torch.Tensor]:
        return [torch.zeros(3)]

    assert _same_results(plain, plain, fresh)
    assert not _same_results(lambda x: (x + 2,), plain, fresh)  # another result
    assert not _same_results(lambda x: (x + 1, x), plain, fresh)  # another number of outputs

    def writes(x: torch.Tensor) -> tuple[torch.Tensor]:
        x.add_(1)
        return (x.clone(),)

    assert not _same_results(writes, lambda x: (x + 1,), fresh)  # the same output, but it wrote its input


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit internals used by Inductor
def test_the_inline_exp_tanh_is_accurate_and_only_active_in_its_block() -> None:
    """compile.inline_exp_tanh: Inductor's vectorized tanh through ATen's inline exp_u20 stays within 1e-6 of
    tanh over [-12, 12] in float32 (saturation included), and the code generator is restored after."""
    from torch._inductor import compile as inductor_compile
    from torch._inductor.codegen.cpp import CppVecOverrides
    from torch.fx.experimental.proxy_tensor import make_fx

    from cert_mppi_ros.mppi.compile import inline_exp_tanh

    original = CppVecOverrides.__dict__["tanh"]
    x = torch.linspace(-12.0, 12.0, 40_001)
    graph = make_fx(lambda v: (torch.tanh(v),))(x)
    options = {"cpp.use_decompose_tanh": True, "fx_graph_cache": False}  # compiled here, not loaded
    with inline_exp_tanh() as active, torch._inductor.config.patch(options):
        assert active  # torch 2.13: the code generator's tanh was found and replaced
        assert "exp_u20()" in CppVecOverrides.tanh("tmp0")
        compiled = inductor_compile(graph, [x])
    assert CppVecOverrides.__dict__["tanh"] is original
    (got,) = compiled(x)
    error = (got.double() - torch.tanh(x.double())).abs().max().item()
    assert error <= 1e-6, error  # 1.8e-7 measured (AVX-512); float32's spacing at 1 is 6e-8
    assert got.abs().max().item() <= 1.0


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit internals used by Inductor
def test_a_second_compile_of_the_same_chunk_is_served_by_the_cache(tmp_path, monkeypatch) -> None:
    """CERT_MPPI_COMPILE_CACHE: the same graph compiled again loads from Inductor's FX graph cache (a hit)
    and computes the same commands bit for bit; 0 bypasses the cache; another value is refused."""
    from torch._dynamo.utils import counters

    from cert_mppi_ros.core.errors import ConfigError
    from cert_mppi_ros.mppi.compile import COMPILE_CACHE_ENV, compile_cache_enabled

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    config = default_config("duffing", samples=32, horizon=0.1, compile=True, seed=5, integrator="discrete")
    reference = np.stack([np.sin(0.5 * 0.02 * np.arange(6)), np.zeros(6)], -1)

    def command() -> np.ndarray:
        controller = MppiController(LinearDuffing(), default_cost("duffing"), config)
        return controller.solve(0.0, np.array([0.5, 0.0]), np.array([0.5]), reference).command

    counters.clear()
    monkeypatch.setenv(COMPILE_CACHE_ENV, "1")
    first = command()
    assert counters["inductor"]["fxgraph_cache_miss"] >= 1 and counters["inductor"]["fxgraph_cache_hit"] == 0
    second = command()
    assert counters["inductor"]["fxgraph_cache_hit"] >= 1
    np.testing.assert_array_equal(first, second)
    monkeypatch.setenv(COMPILE_CACHE_ENV, "0")
    counters.clear()
    np.testing.assert_array_equal(command(), first)
    assert (
        counters["inductor"]["fxgraph_cache_hit"] == 0 and counters["inductor"]["fxgraph_cache_bypass"] >= 1
    )
    monkeypatch.setenv(COMPILE_CACHE_ENV, "yes")
    with pytest.raises(ConfigError, match="CERT_MPPI_COMPILE_CACHE='yes' must be 0 or 1"):
        compile_cache_enabled()


def test_worker_processes_compute_the_in_process_costs_and_reproduce() -> None:
    """W = 2 (block 0 here, block 1 in a worker process): every sampled rollout's cost equals the cost of
    its controls rolled out in this process; the same seed reproduces the commands, after reset() and in a
    fresh controller built with the seed a reseed() chose; a dead worker turns into the safe command and a
    flag, never an exception or NaN."""
    cost = default_cost("duffing")
    q, r, qf = (np.asarray(w) for w in (cost.state_weights, cost.control_weights, cost.terminal_weights))

    def reference_at(t: float) -> np.ndarray:
        return np.stack([np.sin(0.5 * (t + 0.02 * np.arange(11))), np.zeros(11)], -1)

    def run(controller: MppiController) -> list[np.ndarray]:
        x, out = np.array([0.5, 0.0]), []
        for i in range(3):
            t = 0.05 * i
            result = controller.solve(t, x, np.array([0.5]), reference_at(t))
            out += [result.command, result.costs.numpy().copy()]
        return out

    config = default_config("duffing", samples=64, horizon=0.2, seed=5, workers=2, keep_samples=6)
    with MppiController(make_plant("duffing"), cost, config) as pooled:
        first = run(pooled)
        result = pooled.last_result
        assert result is not None and result.ok
        # gathered from both blocks when read: the first 6 rollouts, all from x
        assert result.sampled_states.shape == (6, 11, 2)
        np.testing.assert_allclose(
            result.sampled_states[:, 0].numpy(), np.tile([0.5, 0.0], (6, 1)), atol=1e-6
        )
        dt = config.dt
        for j in (0, 5, 31, 32, 40, 63):  # both blocks
            controls = result.sampled_controls[j]
            states = pooled.predict(controls).numpy()
            error = states[1:] - result.reference.numpy()[1:]
            expected = (
                dt * ((error**2 * q).sum() + (controls.numpy() ** 2 * r).sum()) + (error[-1] ** 2 * qf).sum()
            )
            np.testing.assert_allclose(result.costs[j].item(), expected, rtol=1e-4, atol=1e-6)
        pooled.reset()
        again = run(pooled)
        for a, b in zip(first, again, strict=True):
            np.testing.assert_array_equal(a, b)
        pooled.reseed(11)
        reseeded = run(pooled)
        assert not np.array_equal(reseeded[1], first[1])
        pooled._pool.processes[0].terminate()
        pooled._pool.processes[0].join()
        result = pooled.solve(0.2, np.array([0.5, 0.0]), np.array([0.5]), np.zeros((11, 2)))
        assert result.status == STATUS_WORKER_FAILED and "worker 1" in pooled.worker_error
        np.testing.assert_array_equal(result.command, [0.0])
    assert pooled._pool.processes == []  # closed by the context manager
    with MppiController(make_plant("duffing"), cost, dataclasses.replace(config, seed=11)) as twin:
        for a, b in zip(reseeded, run(twin), strict=True):
            np.testing.assert_array_equal(a, b)
    # the workers draw their next perturbations after replying (prefetch_noise): the same draws
    with MppiController(
        make_plant("duffing"), cost, dataclasses.replace(config, prefetch_noise=False)
    ) as inside:
        for a, b in zip(first, run(inside), strict=True):
            np.testing.assert_array_equal(a, b)


def test_reseed_makes_a_used_controller_behave_as_a_fresh_one() -> None:
    def run(controller: MppiController) -> list[np.ndarray]:
        x = np.array([0.0, 0.5, 0.0, 9.0])
        return [
            controller.solve(
                0.05 * i, x, np.array([0.6, 2.0]), _straight_reference(x, controller.steps)
            ).command
            for i in range(3)
        ]

    used = _bicycle(seed=4)
    run(used)
    used.reseed(7)
    assert used.config.seed == 7
    np.testing.assert_array_equal(run(used), run(_bicycle(seed=7)))


def test_smoothing_keeps_the_limits() -> None:
    controller = _bicycle(smoothing_window=5, rate_limit=(0.5, 4.0), noise_std=(0.3, 3.0))
    x = np.array([0.0, 1.0, 0.0, 9.0])
    controller.reset(command=np.array([0.2, 0.0]))
    previous = np.array([0.2, 0.0])
    for i in range(3):
        result = controller.solve(0.05 * i, x, np.array([0.6, 2.0]), _straight_reference(x, controller.steps))
        sequence = np.concatenate([previous[None], result.optimal_controls.numpy()])
        assert np.all(np.abs(np.diff(sequence, axis=0)) <= np.array([0.5, 4.0]) * 0.02 + 1e-6)
        assert np.all(np.abs(result.optimal_controls[:, 0].numpy()) <= 0.5 + 1e-6)
        previous = result.command


def test_effective_sample_size_against_a_hand_example():
    import math

    from cert_mppi_ros.mppi.optimizer import effective_sample_size

    # costs 0, 0, ln 2 at temperature 1: weights proportional to 1, 1, 1/2 -> (2.5)^2 / 2.25 = 2.777...
    assert math.isclose(effective_sample_size(np.array([0.0, 0.0, math.log(2.0)]), 1.0), 25 / 9)
    assert effective_sample_size(np.array([1.0, 1.0, 1.0, 1.0]), 0.05) == pytest.approx(4.0)
    assert effective_sample_size(np.array([0.0, 1e3, np.inf]), 0.05) == pytest.approx(1.0)


@pytest.mark.parametrize("target", [0.01, 0.1, 0.5])
def test_the_target_ess_temperature_reaches_its_target(target):
    from cert_mppi_ros.mppi.optimizer import effective_sample_size, temperature_for_ess

    rng = np.random.default_rng(3)
    costs = np.concatenate([rng.gamma(2.0, 40.0, 1499), [np.inf]])  # one diverged rollout
    temperature = temperature_for_ess(costs, target)
    assert effective_sample_size(costs, temperature) == pytest.approx(target * 1499, rel=1e-6)
    with pytest.raises(ConfigError, match="target"):
        temperature_for_ess(costs, 1.0)


def test_a_controller_with_a_target_ess_reports_it():
    from cert_mppi_ros.core.paths import double_lane_change
    from cert_mppi_ros.mppi import MppiController, default_config, default_cost
    from cert_mppi_ros.mppi.models import load_rollout_model
    from cert_mppi_ros.mppi.reference import PathReference

    model = load_rollout_model("plant", "bicycle").model
    config = default_config("bicycle", samples=200, horizon=0.5, target_ess=0.2)
    controller = MppiController(
        model, default_cost("bicycle"), config, PathReference(double_lane_change(), 10.0)
    )
    controller.command(0.0, np.array([0.0, 1.2, 0.0, 10.0]), np.array([0.9, 0.0]))
    result = controller.last_result
    assert result.effective_samples == pytest.approx(0.2 * 200, rel=1e-3) and result.temperature > 0
    with pytest.raises(ConfigError, match="target_ess"):
        default_config("bicycle", target_ess=1.5)
