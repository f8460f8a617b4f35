"""Predictors: integrator orders, discrete models, the fixed-xi nominal model and the ICODE residual."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.errors import ConfigError, ShapeError
from cert_mppi_ros.mppi import ContinuousPredictor, DiscretePredictor, FixedExtrinsic, make_predictor, rollout
from cert_mppi_ros.neural.residual import NOMINAL_EXTRINSIC, ResidualDynamics, ResidualNet
from cert_mppi_ros.plants import make_plant


class LinearODE:
    """dx/dt = a x + b u (scalar), a ContinuousDynamics with an analytic flow."""

    state_dim, control_dim, extrinsic_dim = 1, 1, 1

    def __init__(self, a: float, b: float) -> None:
        self.a, self.b = a, b

    def derivative(self, time, state, control, extrinsic):
        return self.a * state + self.b * control


class LinearMap:
    """x+ = A x + B u + E xi, a hand-built DiscreteDynamics (a Koopman model's shape)."""

    def __init__(self, A: np.ndarray, B: np.ndarray, E: np.ndarray) -> None:
        self.A, self.B, self.E = (torch.as_tensor(M, dtype=torch.float64) for M in (A, B, E))
        self.state_dim, self.control_dim, self.extrinsic_dim = A.shape[0], B.shape[1], E.shape[1]

    def step(self, time, state, control, extrinsic, dt):
        return state @ self.A.T + control @ self.B.T + extrinsic @ self.E.T


def _flow_error(integrator: str, dt: float, T: float = 1.0) -> float:
    model = LinearODE(a=-1.3, b=0.0)
    predictor = ContinuousPredictor(model, dt, integrator)
    steps = round(T / dt)
    x0 = torch.ones(1, 1, dtype=torch.float64)
    states = rollout(
        predictor,
        0.0,
        x0,
        torch.zeros(1, steps, 1, dtype=torch.float64),
        torch.zeros(1, 1, dtype=torch.float64),
    )
    return abs(float(states[0, -1, 0]) - math.exp(-1.3 * T))


@pytest.mark.parametrize(("integrator", "order"), [("euler", 1), ("midpoint", 2), ("rk4", 4)])
def test_integrators_converge_at_their_order(integrator: str, order: int) -> None:
    coarse, fine = _flow_error(integrator, 0.1), _flow_error(integrator, 0.05)
    ratio = coarse / fine
    assert 2**order * 0.8 < ratio < 2**order * 1.25, ratio


def test_discrete_predictor_matches_the_linear_recursion() -> None:
    A = np.array([[1.0, 0.1], [-0.2, 0.95]])
    B = np.array([[0.0], [0.1]])
    E = np.array([[0.01], [0.0]])
    model = LinearMap(A, B, E)
    predictor = make_predictor(model, 0.1, "euler")  # no derivative(): always discrete
    assert isinstance(predictor, DiscretePredictor)
    rng = np.random.default_rng(0)
    x0, U = rng.normal(size=(3, 2)), rng.normal(size=(3, 6, 1))
    xi = np.full((3, 1), 0.7)
    states = rollout(predictor, 0.0, torch.as_tensor(x0), torch.as_tensor(U), torch.as_tensor(xi)).numpy()
    x = x0
    for k in range(6):
        x = x @ A.T + U[:, k] @ B.T + xi @ E.T
        np.testing.assert_allclose(states[:, k + 1], x, rtol=1e-12, atol=1e-12)


def test_make_predictor_refuses_models_it_cannot_step() -> None:
    with pytest.raises(ConfigError, match="neither derivative"):
        make_predictor(object(), 0.1)
    with pytest.raises(ConfigError, match="split-midpoint"):
        make_predictor(make_plant("bicycle"), 0.02, "split-midpoint")
    with pytest.raises(ConfigError, match="state_dim"):
        ContinuousPredictor(type("NoDims", (), {"derivative": lambda *a: a[1]})(), 0.1)


def test_fixed_extrinsic_ignores_the_measured_input() -> None:
    plant = make_plant("bicycle")
    nominal = FixedExtrinsic(plant, [0.9, 0.0])
    x = torch.tensor([[0.0, 0.0, 0.3, 10.0]], dtype=torch.float64)
    u = torch.tensor([[0.2, 1.0]], dtype=torch.float64)
    wet = torch.tensor([[0.3, 6.0]], dtype=torch.float64)
    dry = torch.tensor([[0.9, 0.0]], dtype=torch.float64)
    assert torch.equal(nominal.derivative(0.0, x, u, wet), plant.derivative(0.0, x, u, dry))
    assert not torch.equal(plant.derivative(0.0, x, u, wet), plant.derivative(0.0, x, u, dry))
    with pytest.raises(ShapeError, match="extrinsic"):
        FixedExtrinsic(plant, [0.9])


def _bias_residual(bias_v: float) -> ResidualDynamics:
    """A bicycle residual whose only non-zero parameter is the output bias of the dv/dt channel."""
    net = ResidualNet("bicycle", hidden=(), seed=0)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.out.bias[3] = bias_v
    return ResidualDynamics(make_plant("bicycle"), net)


def test_zero_residual_reproduces_the_nominal_rollouts() -> None:
    plant = make_plant("bicycle")
    nominal = make_predictor(FixedExtrinsic(plant, NOMINAL_EXTRINSIC["bicycle"]), 0.02)
    residual = make_predictor(_bias_residual(0.0), 0.02)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 10.0]]).repeat(4, 1)
    U = torch.randn(4, 50, 2, generator=torch.Generator().manual_seed(1)) * 0.2
    xi = torch.tensor([[0.3, 5.0]]).repeat(
        4, 1
    )  # the residual sees the true xi; with zero weights, no effect
    with torch.no_grad():
        a, b = rollout(nominal, 0.0, x0, U, xi), rollout(residual, 0.0, x0, U, xi)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_residual_changes_rollouts_as_its_vector_field_says() -> None:
    """A constant dv/dt residual r makes the speed gap e_k follow e_{k+1} = (1 - c_d dt) e_k + dt r."""
    bias = 0.1
    model = _bias_residual(bias)
    r = bias * float(model.net.scale[3])  # output scale of the dv/dt channel
    plant = make_plant("bicycle")
    dt, steps = 0.02, 100
    nominal = make_predictor(FixedExtrinsic(plant, NOMINAL_EXTRINSIC["bicycle"]), dt)
    residual = make_predictor(model, dt)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 8.0]], dtype=torch.float64).repeat(3, 1)
    U = torch.randn(3, steps, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 0.3
    xi = torch.tensor([[0.6, 2.0]], dtype=torch.float64).repeat(3, 1)
    with torch.no_grad():
        gap = (rollout(residual, 0.0, x0, U, xi) - rollout(nominal, 0.0, x0, U, xi))[:, :, 3].numpy()
    expected = np.zeros(steps + 1)
    for k in range(steps):
        expected[k + 1] = (1 - plant.params.drag * dt) * expected[k] + dt * r
    np.testing.assert_allclose(gap, np.broadcast_to(expected, gap.shape), rtol=1e-4, atol=1e-6)
    assert gap[0, -1] > 0.9 * r * steps * dt * (1 - plant.params.drag)  # the correction is not negligible


def test_split_midpoint_equals_midpoint_for_a_constant_residual() -> None:
    model = _bias_residual(0.05)
    x0 = torch.tensor([[0.0, 0.0, 0.1, 9.0]], dtype=torch.float64).repeat(2, 1)
    U = torch.randn(2, 30, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 0.2
    xi = torch.tensor([[0.5, -3.0]], dtype=torch.float64).repeat(2, 1)
    with torch.no_grad():
        split = rollout(ContinuousPredictor(model, 0.02, "split-midpoint"), 0.0, x0, U, xi)
        midpoint = rollout(ContinuousPredictor(model, 0.02, "midpoint"), 0.0, x0, U, xi)
    torch.testing.assert_close(split, midpoint, rtol=1e-12, atol=1e-12)


def test_fixed_extrinsic_of_a_discrete_model_stays_discrete() -> None:
    model = LinearMap(np.eye(2), np.ones((2, 1)), np.ones((2, 1)))
    wrapped = FixedExtrinsic(model, [2.0])
    assert wrapped.derivative is None
    predictor = make_predictor(wrapped, 0.1)
    assert isinstance(predictor, DiscretePredictor)
    x = torch.zeros(1, 2, dtype=torch.float64)
    u = torch.zeros(1, 1, dtype=torch.float64)
    out = predictor.step(torch.tensor(0.0), x, u, torch.full((1, 1), 99.0, dtype=torch.float64))
    np.testing.assert_allclose(out.numpy(), [[2.0, 2.0]])  # xi = 2, not the measured 99


def test_named_models() -> None:
    from cert_mppi_ros.mppi.models import load_rollout_model

    plant = load_rollout_model("plant", "duffing")
    assert plant.model.name == "duffing" and plant.integrator == "euler" and plant.sha256 == ""
    nominal = load_rollout_model("nominal", "bicycle").model
    assert isinstance(nominal, FixedExtrinsic)
    np.testing.assert_allclose(nominal.extrinsic.numpy(), NOMINAL_EXTRINSIC["bicycle"])
    assert isinstance(load_rollout_model("untrained-residual", "bicycle").model, ResidualDynamics)
    with pytest.raises(ConfigError, match="model='koopmann' is unknown"):
        load_rollout_model("koopmann", "bicycle")
    with pytest.raises(ConfigError, match="takes no model file"):
        load_rollout_model("plant", "bicycle", "x.json")
    with pytest.raises(ConfigError, match="needs a model file"):
        load_rollout_model("file", "bicycle")


def test_every_shipped_rollout_model_loads_with_its_integrator_and_digest() -> None:
    """Each registered name with a shipped default loads it; Koopman steps itself, the ODEs integrate; the
    digest is the artifact's (the node reports it); a file of the other benchmark is refused by name."""
    from cert_mppi_ros.core.errors import ArtifactError
    from cert_mppi_ros.core.files import sha256_file
    from cert_mppi_ros.mppi.models import ROLLOUT_MODELS, load_rollout_model, shipped_model_path

    # Koopman steps itself; CSODE and ICODE step in their latent space (encode, RK4, decode)
    integrators = {"koopman": "discrete", "csode": "discrete", "icode": "discrete"}
    for name in ROLLOUT_MODELS:
        path = shipped_model_path(name, "bicycle")
        if path is None:
            continue
        loaded = load_rollout_model(name, "bicycle")
        assert loaded.integrator == integrators.get(name, "euler"), name
        assert len(loaded.sha256) == 64 and loaded.source == str(path), name
    koopman = load_rollout_model("koopman", "bicycle")
    assert koopman.sha256 == sha256_file(shipped_model_path("koopman", "bicycle"))
    with pytest.raises(ConfigError, match="holds a 'duffing' model, expected benchmark 'bicycle'"):
        load_rollout_model("koopman", "bicycle", shipped_model_path("koopman", "duffing"))
    with pytest.raises(ArtifactError):
        load_rollout_model("residual", "bicycle", "/nonexistent/residual.json")


def test_the_node_the_cli_and_the_experiments_name_the_same_models() -> None:
    """One vocabulary: every method of the experiments names a registered model, and the controller node's
    ``plant`` is its own vehicle while ``nominal`` holds the nominal xi (the CLI's meanings)."""
    from cert_mppi_ros.experiments.methods import ABLATIONS, get_method, methods_of
    from cert_mppi_ros.mppi.models import ROLLOUT_MODELS, load_rollout_model
    from cert_mppi_ros.plants import make_plant

    for benchmark in ("bicycle", "duffing"):
        for name in methods_of(benchmark):
            assert get_method(benchmark, name).model in ROLLOUT_MODELS, name
    assert all(method.model in ROLLOUT_MODELS for method in ABLATIONS.values())
    car = make_plant("bicycle", {"wheelbase": 2.7})
    assert load_rollout_model("plant", "bicycle", plant=car).model is car
    nominal = load_rollout_model("nominal", "bicycle", plant=car).model
    assert isinstance(nominal, FixedExtrinsic) and nominal.model is car
