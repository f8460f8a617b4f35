"""The MPPI residual: nominal plant + network, batched, invariant, safe I/O, and the shipped default helps."""

import json
import math

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.dynamics import ContinuousDynamics, rk4_step
from cert_mppi_ros.core.errors import ArtifactError, ConfigError, ShapeError
from cert_mppi_ros.data.dataset import Dataset, DatasetSpec, generate_dataset
from cert_mppi_ros.neural import default_model_path
from cert_mppi_ros.neural.residual import (
    NOMINAL_EXTRINSIC,
    ResidualDynamics,
    ResidualNet,
    load_residual,
    save_residual,
)
from cert_mppi_ros.neural.rollout import cut_windows
from cert_mppi_ros.plants import make_plant


def _batch(benchmark, size=64, seed=0):
    plant = make_plant(benchmark)
    g = torch.Generator().manual_seed(seed)
    low = torch.as_tensor(plant.extrinsic_low, dtype=torch.float32)
    high = torch.as_tensor(plant.extrinsic_high, dtype=torch.float32)
    state = torch.randn(size, plant.state_dim, generator=g) * 2
    if benchmark == "bicycle":
        state[:, 3] = 2 + 12 * torch.rand(size, generator=g)
    control = torch.randn(size, plant.control_dim, generator=g) * 0.5
    xi = low + (high - low) * torch.rand(size, plant.extrinsic_dim, generator=g)
    return plant, state, control, xi


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_derivative_is_nominal_plant_plus_network(benchmark):
    plant, x, u, xi = _batch(benchmark)
    model = ResidualDynamics(plant, ResidualNet(benchmark, seed=3))
    assert isinstance(model, ContinuousDynamics)
    nominal = torch.as_tensor(NOMINAL_EXTRINSIC[benchmark]).expand(len(x), -1)
    with torch.no_grad():
        total = model.derivative(0.7, x, u, xi)
        expected = plant.derivative(0.7, x, u, nominal) + model.net(0.7, x, u, xi)
    assert total.shape == x.shape
    torch.testing.assert_close(total, expected, rtol=0, atol=1e-6)
    # with the network zeroed the model IS the plant at the nominal extrinsic input
    with torch.no_grad():
        for p in model.net.parameters():
            p.zero_()
        torch.testing.assert_close(model.derivative(0.7, x, u, xi), plant.derivative(0.7, x, u, nominal))


def test_seeded_initialization_is_deterministic_and_small():
    a, b, c = ResidualNet("bicycle", seed=1), ResidualNet("bicycle", seed=1), ResidualNet("bicycle", seed=2)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    assert not torch.equal(a.out.weight, c.out.weight)
    _, x, u, xi = _batch("bicycle")
    with torch.no_grad():
        assert float(a(0.0, x, u, xi).abs().max()) < 1.0  # small perturbation of the nominal model


def test_bicycle_residual_is_translation_invariant_and_rotation_equivariant():
    net = ResidualNet("bicycle", seed=0)
    _, x, u, xi = _batch("bicycle")
    angle = 0.9
    moved = x.clone()
    c, s = math.cos(angle), math.sin(angle)
    moved[:, 0] = c * x[:, 0] - s * x[:, 1] + 12.0
    moved[:, 1] = s * x[:, 0] + c * x[:, 1] - 7.0
    moved[:, 2] = x[:, 2] + angle
    with torch.no_grad():
        r, r_moved = net(0.0, x, u, xi), net(0.0, moved, u, xi)
    rotated = torch.stack([c * r[:, 0] - s * r[:, 1], s * r[:, 0] + c * r[:, 1], r[:, 2], r[:, 3]], -1)
    torch.testing.assert_close(r_moved, rotated, rtol=1e-5, atol=1e-6)


def test_numpy_in_numpy_out_and_float64_states():
    plant, x, u, xi = _batch("duffing")
    model = ResidualDynamics(plant, ResidualNet("duffing"))
    out = model.derivative(0.3, x.double().numpy(), u.double().numpy(), xi.double().numpy())
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    with torch.no_grad():
        ref = model.derivative(0.3, x.double(), u.double(), xi.double())
    np.testing.assert_allclose(out, ref.numpy(), atol=1e-6)
    # and it integrates with the shared RK4 on a batch
    with torch.no_grad():
        assert rk4_step(model, 0.0, x, u, xi, 0.02).shape == x.shape


def test_argument_checks():
    with pytest.raises(ConfigError, match="at most 2 hidden layers"):
        ResidualNet("bicycle", hidden=(32, 32, 32))
    with pytest.raises(ConfigError, match=r"1\.\.32"):
        ResidualNet("bicycle", hidden=(64,))
    with pytest.raises(ConfigError, match="does not match"):
        ResidualDynamics(make_plant("duffing"), ResidualNet("bicycle"))
    with pytest.raises(ShapeError, match="nominal_extrinsic"):
        ResidualDynamics(make_plant("bicycle"), ResidualNet("bicycle"), [0.9])


def test_round_trip_is_exact_and_tampering_is_refused(tmp_path):
    plant, x, u, xi = _batch("bicycle")
    model = ResidualDynamics(plant, ResidualNet("bicycle", seed=5), (0.8, 1.0))
    meta_path = save_residual(tmp_path / "r", model, {"note": "test"})
    loaded = load_residual(meta_path)
    assert loaded.nominal_extrinsic.tolist() == [0.8, 1.0]
    assert loaded.metadata["note"] == "test"
    for (name, a), b in zip(model.net.state_dict().items(), loaded.net.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    with torch.no_grad():
        assert torch.equal(model.derivative(0.0, x, u, xi), loaded.derivative(0.0, x, u, xi))
    weights = tmp_path / "r.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-3] ^= 0xFF  # flip bits inside a tensor
    weights.write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match="sha256"):
        load_residual(tmp_path / "r")
    weights.write_bytes(bytes(blob[: len(blob) // 2]))  # truncated
    with pytest.raises(ArtifactError, match="truncated"):
        load_residual(tmp_path / "r.json")
    weights.unlink()
    with pytest.raises(ArtifactError, match="missing"):
        load_residual(tmp_path / "r")


def test_metadata_of_another_kind_is_refused(tmp_path):
    model = ResidualDynamics(make_plant("duffing"), ResidualNet("duffing"))
    meta_path = save_residual(tmp_path / "r", model)
    meta = json.loads(meta_path.read_text())
    meta["model"] = "node"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="expected 'residual'"):
        load_residual(meta_path)
    meta_path.write_text("{not json")
    with pytest.raises(ArtifactError, match="invalid JSON"):
        load_residual(meta_path)


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_shipped_default_loads_and_records_how_it_was_made(benchmark):
    path = default_model_path("residual", benchmark)
    model = load_residual(path)
    meta = model.metadata
    assert meta["benchmark"] == benchmark
    assert meta["training"]["command"][:3] == ["cert-mppi", "train", "residual"]
    assert len(meta["training"]["data"]["manifest_hash"]) == 64
    assert meta["training"]["data"]["command"][:2] == ["cert-mppi", "dataset"]
    assert max(model.net.hidden) <= 32 and len(model.net.hidden) <= 2


def test_shipped_bicycle_residual_beats_the_nominal_model_under_low_friction(tmp_path):
    # fresh held-out data (a seed the default was not trained on); 1 s open-loop windows
    spec = DatasetSpec("bicycle", trajectories=8, duration=4.0, seed=123, mu_range=(0.3, 0.45))
    data = Dataset(generate_dataset(spec, tmp_path / "ds", progress=False))
    windows = cut_windows(data.load(), 50, 50, data.dt)
    model = load_residual(benchmark="bicycle")
    with torch.no_grad():
        pred = model.rollout(
            windows.time0, windows.states[:, 0], windows.controls, windows.extrinsic, data.dt
        )
        nominal = torch.as_tensor(NOMINAL_EXTRINSIC["bicycle"]).expand(*windows.extrinsic.shape)
        nom = model.plant
        states = [windows.states[:, 0]]
        for k in range(windows.horizon):
            states.append(
                rk4_step(
                    nom,
                    windows.time0 + k * data.dt,
                    states[-1],
                    windows.controls[:, k],
                    nominal[:, k],
                    data.dt,
                )
            )
        nom_pred = torch.stack(states, 1)
    err_model = (pred[:, -1, :2] - windows.states[:, -1, :2]).norm(dim=-1).mean()
    err_nominal = (nom_pred[:, -1, :2] - windows.states[:, -1, :2]).norm(dim=-1).mean()
    assert float(err_model) < 0.5 * float(err_nominal)


def test_the_vehicle_parameters_are_recorded_and_a_model_for_another_vehicle_is_refused(tmp_path):
    """A residual trained for a 2.7 m, 0.45 rad car records those parameters; it loads with them (the
    nominal part is that car's bicycle, not the default one) and a controller with the default wheelbase
    refuses it, naming the field and both values. Old artifacts (no record) count as the default plant."""
    from cert_mppi_ros.mppi.models import check_vehicle, load_rollout_model

    car = {"wheelbase": 2.7, "steer_limit": 0.45}
    net = ResidualNet("bicycle", seed=1, plant_parameters=car)
    with pytest.raises(ConfigError, match=r"wheelbase 2\.7 \(network\) vs 2\.5 \(plant\)"):
        ResidualDynamics(make_plant("bicycle"), net)
    model = ResidualDynamics(make_plant("bicycle", car), net)
    meta_path = save_residual(tmp_path / "car", model)
    assert json.loads(meta_path.read_text())["plant_parameters"]["wheelbase"] == 2.7
    loaded = load_residual(meta_path)
    assert loaded.plant.params.wheelbase == 2.7 and loaded.plant.params.steer_limit == 0.45
    # the nominal part turns like a 2.7 m car: yaw rate v tan(delta) / L at low lateral acceleration
    state, control = np.array([[0.0, 0.0, 0.0, 5.0]]), np.array([[0.05, 0.0]])
    yaw = loaded.nominal_derivative(0.0, state, control)[0, 2]
    assert yaw == pytest.approx(5.0 * math.tan(0.05) / 2.7, rel=1e-3)
    own = make_plant("bicycle", car)
    assert load_rollout_model("residual", "bicycle", meta_path, own).model.plant.params.wheelbase == 2.7
    with pytest.raises(ConfigError, match=r"wheelbase=2\.7 \(this node: 2\.5\), steer_limit=0\.45"):
        load_rollout_model("residual", "bicycle", meta_path, make_plant("bicycle"))
    check_vehicle(None, make_plant("bicycle"), "an old model")  # no record: the default plant, accepted
    with pytest.raises(ConfigError, match=r"wheelbase=2\.5 \(this node: 2\.7\)"):
        load_rollout_model("residual", "bicycle", "", own)  # the shipped model, on the 2.7 m car
    assert load_rollout_model("plant", "bicycle", "", own).model is own


def test_the_controllers_mppi_samples_within_its_vehicles_limits():
    """MPPI's control box is the controller's vehicle's (steer_limit, accel limits), not the default's."""
    from cert_mppi_ros.control.mppi_nominal import NodeMppi
    from cert_mppi_ros.nodes.controller import SPECS
    from cert_mppi_ros.plants.scenario import double_lane_change_scenario
    from cert_mppi_ros.ros.params import vehicle_parameters

    values = {spec.name: spec.default for spec in SPECS} | {"model": "plant", "samples": 64}
    values |= {"steer_limit": 0.3, "accel_max": 2.0}
    plant = make_plant("bicycle", vehicle_parameters(values))
    mppi = NodeMppi(values, plant, double_lane_change_scenario())
    assert list(mppi.mppi.config.control_high) == pytest.approx([0.3, 2.0])
    command = mppi.command(0.0, np.array([0.0, 2.0, 0.5, 10.0]), np.array([0.9, 0.0]))
    assert abs(command[0]) <= 0.3 + 1e-9 and command[1] <= 2.0 + 1e-9
    assert mppi.mppi.config.prefetch_noise is True  # the node's default: draws between its timer's steps
    inside = NodeMppi(values | {"prefetch_noise": False}, plant, double_lane_change_scenario())
    assert inside.mppi.config.prefetch_noise is False
    np.testing.assert_array_equal(
        inside.command(0.0, np.array([0.0, 2.0, 0.5, 10.0]), np.array([0.9, 0.0])), command
    )


def test_a_model_trained_on_delayed_commands_needs_the_same_actuation_delay():
    """Bags converted with command_delay d teach the model the input as it reaches the vehicle: the
    controller must plan from the state its command meets, actuation_delay = d, else it refuses."""
    from types import SimpleNamespace

    from cert_mppi_ros.control.mppi_nominal import check_command_delay

    def trained(delay):
        spec = {"source": "bags", "conversion": {"command_delay": delay}}
        return SimpleNamespace(metadata={"training": {"data": {"spec": spec}}})

    check_command_delay(trained(0.08), 0.08, "car.json")
    check_command_delay(trained(0.0), 0.08, "car.json")  # no delay in training: any compensation
    check_command_delay(SimpleNamespace(metadata={}), 0.3, "old.json")
    with pytest.raises(
        ConfigError, match=r"car\.json was trained with command_delay=0\.08 s .*actuation_delay:=0\.08"
    ):
        check_command_delay(trained(0.08), 0.0, "car.json")
