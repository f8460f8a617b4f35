"""The pose-frame bilinear Koopman predictor (issue 15): invariance, xi-awareness, its certificates, its filter."""

import json

import numpy as np
import pytest

from cert_mppi_ros.certify.certificate import certify_model
from cert_mppi_ros.certify.checks import load_checks
from cert_mppi_ros.certify.invariant_block import (
    certificate_path,
    certify_invariant_block,
    load_invariant_certificate,
    verify_invariant_block,
    write_invariant_certificate,
)
from cert_mppi_ros.certify.state_filter import certify_state_filter
from cert_mppi_ros.cli.main import main
from cert_mppi_ros.core.errors import ArtifactError, ConfigError, ShapeError
from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR
from cert_mppi_ros.data.dataset import DatasetSpec, generate_dataset
from cert_mppi_ros.experiments.estimation import filter_errors
from cert_mppi_ros.koopman import KoopmanModel, PoseFrame
from cert_mppi_ros.koopman.estimator import LiftedKalmanFilter
from cert_mppi_ros.koopman.state_filter import StateKalmanFilter
from cert_mppi_ros.koopman.training import KoopmanConfig, KoopmanFitter
from cert_mppi_ros.plants.scenario import double_lane_change_scenario

SHIPPED_POSE = SHIPPED_MODELS_DIR / "koopman_bicycle_pose.npz"
NOISE = np.array([0.1, 0.1, 0.02, 0.1])  # the plant node's default odometry noise (bicycle)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("pose_data")
    train = generate_dataset(
        DatasetSpec("bicycle", trajectories=60, duration=6.0, seed=3, shard_size=30), root / "a"
    )
    test = generate_dataset(
        DatasetSpec("bicycle", trajectories=12, duration=6.0, seed=4, shard_size=12), root / "b"
    )
    return train, test


@pytest.fixture(scope="module")
def fitted(data):
    train, test = data
    config = KoopmanConfig(frame="pose", bilinear=True, anchor_steps=100, eval_trajectories=8)
    fitter = KoopmanFitter(train, config, test=test, progress=False)
    return fitter, fitter.fit()


def with_matrices(model, **changes):
    """A copy of ``model`` with some of A, B, E, F, K replaced."""
    m = {"A": model.A, "B": model.B, "E": model.E, "F": model.F, "K": model.K} | changes
    return KoopmanModel(
        m["A"], m["B"], m["E"], model.dictionary, model.disturbance_map, model.dt,
        process_cov=model.Q, measurement_cov=model.R, control_low=model.control_low,
        control_high=model.control_high, metadata=model.metadata, cross=m["F"], coupling=m["K"],
        frame=model.frame,
    )  # fmt: skip


def random_inputs(seed, batch=6, steps=50):
    rng = np.random.default_rng(seed)
    x0 = np.c_[
        rng.normal(0.0, 300.0, (batch, 2)), rng.uniform(-3.0, 3.0, batch), rng.uniform(3.0, 12.0, batch)
    ]
    controls = np.stack([rng.uniform(-0.3, 0.3, (batch, steps)), rng.uniform(-2.0, 2.0, (batch, steps))], -1)
    xi = np.tile([0.9, 3.0], (batch, steps, 1))
    return x0, controls, xi


def move_world(states, angle, shift):
    """The same states in a world rotated by ``angle`` and shifted by ``shift``."""
    c, s = np.cos(angle), np.sin(angle)
    out = states.copy()
    out[..., 0] = c * states[..., 0] - s * states[..., 1] + shift[0]
    out[..., 1] = s * states[..., 0] + c * states[..., 1] + shift[1]
    out[..., 2] = states[..., 2] + angle
    return out


def test_public_api_and_shapes(fitted):
    _, model = fitted
    x0, controls, xi = random_inputs(0)
    states = model.predict(x0, controls, xi)
    assert states.shape == (6, 51, 4) and np.array_equal(states[:, 0], x0)
    assert model.frame == PoseFrame("pose", 0, 1, 2) and model.is_bilinear
    # one step of the lifted recursion from x0's own frame is exactly the model's step
    assert np.allclose(model.step(0.0, x0, controls[:, 0], xi[:, 0], model.dt), states[:, 1], atol=1e-12)
    with pytest.raises(ShapeError, match="controls expected shape"):
        model.predict(x0, controls[:, :, :1], xi)
    with pytest.raises(ShapeError, match="xi expected shape"):
        model.predict(x0, controls, xi[:, :10])
    with pytest.raises(ShapeError, match="x0 expected shape"):
        model.predict(x0[:, :3], controls, xi)


@pytest.mark.parametrize("source", ["fitted", "shipped"])
def test_the_torch_step_on_the_reduced_regressors_is_the_full_step(fitted, source):
    torch = pytest.importorskip("torch")
    model = fitted[1] if source == "fitted" else KoopmanModel.load(SHIPPED_POSE)
    keep, coupled, out = model.origin_reduction()
    # at its own pose a state's pose monomials vanish: far fewer regressors than the full form
    assert len(coupled) <= len(keep) < model.lifted_dim and out.shape[1] < model.theta.shape[1] / 2
    x0, controls, xi = random_inputs(5, batch=64, steps=1)
    w = model.disturbance_map(0.0, xi[:, 0])
    full = model.regressors(model.lift(x0), model.clip_control(controls[:, 0]), w) @ model._out.T
    expected = model.frame.to_world(full, x0)
    tensors = [torch.as_tensor(a) for a in (x0, controls[:, 0], w)]
    got = model.step_disturbance(*tensors).numpy()
    assert np.allclose(got, expected, rtol=1e-12, atol=1e-9)
    assert np.allclose(model.step_disturbance(x0, controls[:, 0], w), expected, rtol=1e-12, atol=1e-9)


def test_a_reduction_its_probes_do_not_describe_is_refused(fitted, monkeypatch):
    model = with_matrices(fitted[1])
    lift = model.lift
    calls = []

    def lift_that_changes(state, anchor=None):  # the second probe set sees another lifting
        calls.append(1)
        z = lift(state, anchor)
        return z if len(calls) == 1 else z + (np.arange(z.shape[1]) % 3 == 0)

    monkeypatch.setattr(model, "lift", lift_that_changes)
    with pytest.raises(ArtifactError, match="not described by its probes"):
        model.origin_reduction()


@pytest.mark.parametrize("angle, shift", [(0.0, (200.0, 0.0)), (0.7, (-1e3, 350.0)), (-2.9, (0.0, -40.0))])
def test_predictions_shift_and_rotate_with_the_world(fitted, angle, shift):
    _, model = fitted
    x0, controls, xi = random_inputs(1)
    here = model.predict(x0, controls, xi)
    there = model.predict(move_world(x0, angle, shift), controls, xi)
    assert np.abs(move_world(here, angle, shift) - there).max() < 1e-9
    step_here = model.step(0.0, x0, controls[:, 0], xi[:, 0], model.dt)
    step_there = model.step(0.0, move_world(x0, angle, shift), controls[:, 0], xi[:, 0], model.dt)
    assert np.abs(move_world(step_here, angle, shift) - step_there).max() < 1e-9


def test_the_world_model_is_not_invariant_but_the_pose_model_is():
    """What the issue measured on the shipped world-frame model: a shifted world changes its prediction."""
    world = KoopmanModel.load(SHIPPED_MODELS_DIR / "koopman_bicycle.npz")
    x0, controls, xi = random_inputs(2)
    x0[:, :2] = 0.0
    moved = world.predict(move_world(x0, 0.0, (200.0, 0.0)), controls, xi)
    assert np.abs(move_world(world.predict(x0, controls, xi), 0.0, (200.0, 0.0)) - moved).max() > 0.1


def test_the_friction_drop_changes_the_1s_prediction(fitted):
    _, model = fitted
    x0, controls, xi = random_inputs(3)
    x0[:, 3] = 10.0
    controls[:, :, 0] = 0.15  # a turn that asks for more lateral acceleration than mu = 0.3 gives
    dry = model.predict(x0, controls, xi)
    drop = xi.copy()
    drop[:, 10:, 0] = 0.3
    wet = model.predict(x0, controls, drop)
    assert np.abs(wet[:, 50, :2] - dry[:, 50, :2]).max() > 0.02  # [m] after 1 s
    calm = xi.copy()
    calm[:, :, 1] = 0.0
    assert np.abs(model.predict(x0, controls, calm)[:, 50, :2] - dry[:, 50, :2]).max() > 0.05  # wind


def test_steering_enters_through_the_speed():
    """d psi / d delta per step grows with the speed like the plant's dt v / L (0.08 at 10 m/s)."""
    model = KoopmanModel.load(SHIPPED_POSE)
    x = np.array([[0.0, 0.0, 0.0, 10.0], [0.0, 0.0, 0.0, 5.0]])
    xi = np.array([[0.9, 0.0], [0.9, 0.0]])
    slope = (
        model.step(0.0, x, np.array([[0.02, 0.0]] * 2), xi, model.dt)[:, 2]
        - model.step(0.0, x, np.array([[-0.02, 0.0]] * 2), xi, model.dt)[:, 2]
    ) / 0.04
    # within 20 % (the least-squares fit averages in the tyre-saturated samples of the data); a constant B
    # gives one slope for every speed (the shipped world-frame model: 0.036 per step at 10 m/s)
    assert slope == pytest.approx(model.dt * x[:, 3] / 2.5, rel=0.2)
    assert slope[0] / slope[1] > 1.4


def test_save_load_round_trip_and_tamper(fitted, tmp_path):
    _, model = fitted
    path = model.save(tmp_path / "pose.npz")
    back = KoopmanModel.load(path)
    x0, controls, xi = random_inputs(4)
    assert np.array_equal(back.predict(x0, controls, xi), model.predict(x0, controls, xi))
    assert back.frame == model.frame and np.array_equal(back.K, model.K)
    with np.load(path) as stored:
        fields = dict(stored)
    fields["K"] = fields["K"] * 1.01
    np.savez(tmp_path / "edited.npz", **fields)
    with pytest.raises(ArtifactError, match="digest"):
        KoopmanModel.load(tmp_path / "edited.npz")


def test_linear_consumers_refuse_a_pose_model(fitted):
    _, model = fitted
    with pytest.raises(ConfigError, match="bilinear in the pose frame"):
        LiftedKalmanFilter(model)
    cert = certify_model(model, "model")
    assert not cert.feasible and "needs a linear Koopman model" in cert.message


def test_the_graded_fit_is_as_accurate_and_its_invariant_block_is_iss(fitted):
    """The certified (graded) model predicts 2 s ahead within 10 % of the unstructured fit (issue 15's goal)."""
    fitter, model = fitted
    rows = model.metadata["invariant_features"]
    assert [model.dictionary.feature_names()[i] for i in rows] == ["v/s", "v/s^2", "v/s^3"]
    free = fitter.fit(structured=False)
    assert "invariant_features" not in free.metadata

    def position_2s(m):
        return fitter.evaluate(m)["multi_step"]["lifted"]["rmse_at_step"]["100"]["position"]

    assert position_2s(model) <= 1.1 * position_2s(free)
    cert = certify_invariant_block(model)
    assert cert.feasible and cert.rho < 1.0 and "ISS" in cert.statement
    assert set(cert.inputs) >= {"control_box", "disturbance_box"} and cert.region
    with pytest.raises(ConfigError, match="invariant_features"):
        certify_invariant_block(free)


def test_a_wrong_model_fails_the_invariant_block_certificate(fitted):
    _, model = fitted
    assert not certify_invariant_block(with_matrices(model, A=1.05 * model.A)).feasible
    coupled = model.A.copy()
    coupled[model.metadata["invariant_features"][0], 0] = 1e-3  # speed depending on the position
    with pytest.raises(ConfigError, match="not a subsystem"):
        certify_invariant_block(with_matrices(model, A=coupled))


def test_invariant_certificate_file_is_bound_and_re_derived(fitted, tmp_path):
    _, model = fitted
    path = model.save(tmp_path / "m.npz")
    file = write_invariant_certificate(certify_invariant_block(model), path)
    cert = load_invariant_certificate(file, path)
    assert verify_invariant_block(cert, KoopmanModel.load(path))[0]
    data = json.loads(file.read_text())
    data["rho"] = 0.5
    file.write_text(json.dumps(data))
    with pytest.raises(ArtifactError, match="modified"):
        load_invariant_certificate(file, path)
    other = with_matrices(model, A=model.A * (1 - 1e-4))
    ok, reason = verify_invariant_block(cert, other)
    assert not ok and "differs" in reason


def test_state_filter_certificate_accepts_the_model_and_refuses_wrong_ones(data, fitted):
    _, model = fitted
    _, test = data
    good = certify_state_filter(model, test, NOISE, trajectories=4)
    assert good.feasible, good.message
    assert all(
        good.estimation_rmse[name] < s for name, s in zip(model.dictionary.state_names, NOISE, strict=True)
    )
    with np.errstate(all="ignore"):
        bad = certify_state_filter(with_matrices(model, A=1.05 * model.A), test, NOISE, trajectories=4)
    assert not bad.feasible and "infeasible" in bad.message
    assert not certify_state_filter(
        with_matrices(model, B=1.5 * model.B), test, NOISE, trajectories=4
    ).feasible
    with pytest.raises(ConfigError, match="is 'bicycle', the model is 'duffing'"):
        certify_state_filter(KoopmanModel.load(SHIPPED_MODELS_DIR / "koopman_duffing.npz"), test, (0.1, 0.1))


def test_the_state_filter_sees_the_wind():
    """Double lane change with 3 m/s wind, pure pursuit: the shipped world-frame lifted filter's p_y is
    biased by the wind (RMSE > 0.06 m); the pose model's EKF is not (<= 0.03 m, the issue's target)."""
    lifted = KoopmanModel.load(SHIPPED_MODELS_DIR / "koopman_bicycle.npz")
    pose = KoopmanModel.load(SHIPPED_POSE)
    filters = {
        "lifted": LiftedKalmanFilter(lifted),
        "state": StateKalmanFilter(pose, measurement_cov=np.diag(NOISE**2)),
    }
    errors = {
        k: e[:, 1] for k, e in filter_errors(filters, double_lane_change_scenario(wind=3.0), NOISE, 0).items()
    }
    rmse = {name: float(np.sqrt(np.mean(np.square(e)))) for name, e in errors.items()}
    assert rmse["state"] <= 0.03 < 0.06 < rmse["lifted"], rmse


def test_cli_trains_certifies_and_the_monitor_checks_a_pose_model(data, tmp_path, capsys):
    train, test = data
    out = tmp_path / "pose.npz"
    args = ["train", "koopman", "--data", str(train), "--test", str(test), "--out", str(out)]
    assert main([*args, "--frame", "pose", "--bilinear", "--quiet", "--eval-trajectories", "4"]) == 0
    text = capsys.readouterr().out
    assert "subject=invariant-block feasible=True" in text and "subject=state-filter feasible=True" in text
    assert certificate_path(out).is_file()
    assert main(["certify", str(out), "--check"]) == 0
    results = [check.verify() for check in load_checks(out)]
    assert [r.name for r in results] == ["pose.invariant-block", "pose.state-filter"] and all(
        r.ok for r in results
    )
    assert main(["certify", str(out), "--subject", "estimator"]) == 2
    with pytest.raises(SystemExit):
        main([*args, "--frame", "sideways"])
