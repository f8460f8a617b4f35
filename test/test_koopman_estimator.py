"""Lifted Kalman filter: measurement models, steady-state gain, exact error dynamics, the residual bound, and
the shipped estimator certificates against fresh trajectories."""

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from cert_mppi_ros.certify.certificate import (
    Certificate,
    certificate_path,
    certify_model,
    load_certificate,
    verify_certificate,
)
from cert_mppi_ros.certify.hinf import exact_gain
from cert_mppi_ros.core.errors import ArtifactError, ConfigError, NonFiniteError, ShapeError
from cert_mppi_ros.data.dataset import Dataset, DatasetSpec, generate_dataset
from cert_mppi_ros.koopman.dictionary import DictionarySpec, default_base, polynomial_dictionary
from cert_mppi_ros.koopman.disturbance import DisturbanceMap, default_disturbance
from cert_mppi_ros.koopman.estimator import (
    LiftedKalmanFilter,
    error_system,
    lifted_jacobian,
    lifted_measurement_cov,
    measurement_matrix,
    run_filter,
    scaled_measurement_cov,
    steady_state_filter,
)
from cert_mppi_ros.koopman.model import KoopmanModel
from cert_mppi_ros.koopman.training import trajectory_disturbance
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.simulate import simulate_batch

MODELS = Path(__file__).resolve().parent.parent / "cert_mppi_ros" / "models"

A = np.array([[0.98, 0.05], [-0.1, 0.9]])
B = np.array([[0.0], [0.05]])
E = np.array([[0.0], [0.1]])
Q = np.diag([1e-4, 4e-4])
R = np.diag([0.05, 0.1]) ** 2
AFFINE = DisturbanceMap(kind="affine", extrinsic_dim=1, names=("w",), offset=(0.0,), scale=(1.0,))


def linear_model():
    spec = DictionarySpec(state_names=("q", "q_dot"), scale=(1.0, 1.0), monomials=((1, 0), (0, 1)))
    return KoopmanModel(
        A, B, E, spec, AFFINE, dt=0.02, process_cov=Q, measurement_cov=R, metadata={"benchmark": "toy"}
    )


def simulate(steps=3000, seed=0):
    rng = np.random.default_rng(seed)
    x = np.zeros((steps + 1, 2))
    u = np.sin(0.01 * np.arange(steps))[:, None]
    w = rng.normal(size=(steps, 1))
    r = rng.multivariate_normal(np.zeros(2), Q, size=steps)
    for k in range(steps):
        x[k + 1] = A @ x[k] + B @ u[k] + E @ w[k] + r[k]
    v = rng.multivariate_normal(np.zeros(2), R, size=steps + 1)
    return x, u, w, r, v


def cubic_duffing_model(steps=600, seed=0):
    """A degree-3 polynomial Koopman model of the Duffing plant, least squares on one simulated trajectory
    (no dataset, so no data spec in its metadata), and the trajectory (states, controls, w)."""
    rng = np.random.default_rng(seed)
    plant = make_plant("duffing")
    controls = np.repeat(rng.uniform(-2, 2, size=(1, steps // 25, 1)), 25, axis=1)
    extrinsic = np.full((1, steps, 1), 0.5)
    x = simulate_batch(plant, np.array([[1.5, 0.0]]), controls, extrinsic, 0.02)[0]
    spec = polynomial_dictionary(default_base("duffing", (1.0, 1.2)), 3)
    dmap = default_disturbance("duffing")
    w = trajectory_disturbance(dmap, extrinsic, 0.02)[0]
    z = spec.lift(x)
    regress = np.concatenate([z[:-1], controls[0], w], 1)
    theta = np.linalg.lstsq(regress, z[1:], rcond=None)[0].T
    n_lift = spec.size
    a, b, e = theta[:, :n_lift], theta[:, n_lift : n_lift + 1], theta[:, n_lift + 1 :]
    resid = z[1:] - regress @ theta.T
    model = KoopmanModel(
        a,
        b,
        e,
        spec,
        dmap,
        0.02,
        process_cov=resid.T @ resid / len(resid),
        measurement_cov=np.diag([0.02, 0.05]) ** 2,
    )
    return model, x, controls[0], w


def test_lifted_and_state_measurements_coincide_for_a_linear_dictionary():
    model = linear_model()
    lifted, state = LiftedKalmanFilter(model), LiftedKalmanFilter(model, measurement="state")
    np.testing.assert_array_equal(lifted.C, np.eye(2))
    np.testing.assert_array_equal(state.C, np.eye(2))
    np.testing.assert_allclose(lifted.R, scaled_measurement_cov(model), rtol=1e-8)
    np.testing.assert_allclose(lifted.steady.gain, state.steady.gain, rtol=1e-6)


def test_steady_state_gain_matches_the_riccati_solution_and_time_varying_filter():
    model = linear_model()
    kf = LiftedKalmanFilter(model)
    c = measurement_matrix(model)
    s = sla.solve_discrete_are(A.T, c.T, Q, R)
    np.testing.assert_allclose(kf.steady.gain, s @ c.T @ np.linalg.inv(c @ s @ c.T + R), rtol=1e-6)
    x, u, w, _, v = simulate(400)
    tv = LiftedKalmanFilter(model, steady_state=False)
    tv.reset(x[0], covariance=np.eye(2))
    for k in range(400):
        tv.predict(u[k], w[k])
        tv.update(x[k + 1] + v[k + 1])
    np.testing.assert_allclose(tv.lifted_covariance, kf.steady.posterior_cov, rtol=1e-6)


def test_error_dynamics_are_exact_and_covariance_is_consistent():
    model = linear_model()
    kf = LiftedKalmanFilter(model)
    x, u, w, r, v = simulate()
    kf.reset(x[0])
    a_e, e_e = error_system(A, measurement_matrix(model), kf.steady.gain)
    err = [np.zeros(2)]
    for k in range(len(u)):
        kf.predict(u[k], w[k])
        est = kf.update(x[k + 1] + v[k + 1])
        e_next = x[k + 1] - est.state
        np.testing.assert_allclose(e_next, a_e @ err[-1] + e_e @ np.concatenate([r[k], v[k + 1]]), atol=1e-12)
        err.append(e_next)
        assert est.covariance.shape == (2, 2)
    err = np.array(err[100:])
    sample = err.T @ err / len(err)
    np.testing.assert_allclose(np.diag(sample), np.diag(kf.steady.posterior_cov), rtol=0.2)


def test_jacobian_of_the_dictionary_matches_the_analytic_derivative():
    model, x, _, _ = cubic_duffing_model()
    jac = lifted_jacobian(model, x[::7])
    scale = np.asarray(model.dictionary.scale)
    b = x[::7] / scale
    expected = np.zeros_like(jac)
    for f, row in enumerate(model.dictionary.monomials):  # d/dx_j prod b_i^e_i = e_j b^(e - 1_j) / s_j
        for j in range(2):
            if row[j]:
                lowered = np.array(row) - np.eye(2, dtype=int)[j]
                expected[:, f, j] = row[j] * np.prod(b**lowered, 1) / scale[j]
    np.testing.assert_allclose(jac, expected, rtol=1e-7, atol=1e-9)
    cov = lifted_measurement_cov(model, states=x[::7])
    np.testing.assert_allclose(
        cov, np.einsum("sij,jk,slk->il", expected, model.R, expected) / len(b), rtol=1e-6
    )


def test_lifted_error_dynamics_are_exact_for_a_nonlinear_dictionary():
    """e = g(x) - z_hat obeys e+ = (I - K) A e + [I - K, -K] [r; g(y) - g(x)] with no linearization."""
    model, x, u, w = cubic_duffing_model()
    kf = LiftedKalmanFilter(model, reference_states=x[::5])
    a_e, e_e = error_system(model.A, kf.C, kf.steady.gain)
    rng = np.random.default_rng(3)
    y = x + rng.multivariate_normal(np.zeros(2), model.R, size=len(x))
    z, zy = model.lift(x), model.lift(y)
    kf.reset(y[0])
    err = z[0] - kf.lifted_state
    for k in range(len(u)):
        kf.predict(u[k], w[k])
        est = kf.update(y[k + 1])
        r = z[k + 1] - model.predict_lifted(z[k : k + 1], u[k : k + 1], w[k : k + 1])[0]
        predicted = a_e @ err + e_e @ np.concatenate([r, zy[k + 1] - z[k + 1]])
        err = z[k + 1] - kf.lifted_state
        np.testing.assert_allclose(err, predicted, atol=1e-10)
        nu = zy[k + 1] - model.predict_lifted(z[k : k + 1], u[k : k + 1], w[k : k + 1])[0]
        assert np.isfinite(est.residual_norm) and len(nu) == model.lifted_dim
    # the state-only filter leaves the higher observables to the model; the lifted one is much faster
    state = LiftedKalmanFilter(model, measurement="state")
    rho_lifted = np.max(np.abs(np.linalg.eigvals(a_e)))
    rho_state = np.max(np.abs(np.linalg.eigvals(error_system(model.A, state.C, state.steady.gain)[0])))
    assert rho_lifted < rho_state


def test_a_nonlinear_model_without_data_spec_needs_reference_states():
    model, *_ = cubic_duffing_model(steps=100)
    with pytest.raises(ConfigError, match="reference_states"):
        LiftedKalmanFilter(model)
    LiftedKalmanFilter(model, measurement="state")  # needs no states


def test_innovation_stays_below_the_certified_bound():
    model = linear_model()
    x, u, w, r, v = simulate(seed=1)
    # residual level d_bar: RMS of ||[r; v]|| (what training would measure)
    model.metadata["residual_norm_rms"] = float(np.sqrt(np.mean(np.sum(r**2, 1))))
    cert = certify_model(model, "estimator")
    assert cert.feasible
    bound = cert.residual()
    norms = run_filter(LiftedKalmanFilter(model), x + v, u, w).residual_norms
    for window in (20, 200, len(norms)):
        assert max_window_rms(norms, window) <= bound.bound(window)
    # a plant whose one-step residual is 30x the certified level drives the innovation above the bound
    kf = LiftedKalmanFilter(model)
    kf.reset(x[0])
    y, big = x[0].copy(), []
    for k in range(600):
        y = A @ y + B @ u[k] + E @ w[k] + 30 * r[k]
        kf.predict(u[k], w[k])
        big.append(kf.update(y + v[k + 1]).residual_norm)
    assert np.sqrt(np.mean(np.array(big[100:]) ** 2)) > bound.bound(500)


def max_window_rms(norms, window):
    c = np.concatenate([[0.0], np.cumsum(np.asarray(norms) ** 2)])
    return float(np.sqrt(np.max(c[window:] - c[:-window]) / window))


def test_certificates_record_the_measurement_and_reverify():
    model = linear_model()
    lifted, state = certify_model(model, "estimator"), certify_model(model, "estimator", measurement="state")
    assert lifted.estimator["measurement"] == "lifted" and state.estimator["measurement"] == "state"
    assert verify_certificate(lifted, model).ok and verify_certificate(state, model).ok
    data = state.to_dict()
    del data["estimator"]["measurement"]  # certificates written before the field existed: 'state'
    assert verify_certificate(Certificate.from_dict(data), model).ok
    data["estimator"]["measurement"] = "telepathy"
    with pytest.raises(ArtifactError, match="measurement"):
        Certificate.from_dict(data)
    with pytest.raises(ConfigError, match="measurement"):
        certify_model(model, "estimator", measurement="telepathy")


def test_model_certificate_is_not_a_residual_bound():
    cert = certify_model(linear_model(), "model")
    with pytest.raises(ConfigError, match="estimator"):
        cert.residual()


def test_filter_input_checks():
    kf = LiftedKalmanFilter(linear_model())
    with pytest.raises(ShapeError, match="state"):
        kf.reset(np.zeros(3))
    kf.reset(np.zeros(2))
    with pytest.raises(ShapeError, match="disturbance"):
        kf.predict(np.zeros(1), np.zeros(2))
    with pytest.raises(NonFiniteError, match="measurement"):
        kf.update(np.array([np.nan, 0.0]))
    with pytest.raises(ConfigError, match="positive definite"):
        LiftedKalmanFilter(linear_model(), measurement_cov=np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="measurement"):
        LiftedKalmanFilter(linear_model(), measurement="telepathy")
    with pytest.raises(ShapeError, match="reference_states"):
        LiftedKalmanFilter(linear_model(), reference_states=np.zeros((4, 3)))


@pytest.mark.parametrize("measurement", ["lifted", "state"])
def test_angle_innovation_is_wrapped(measurement):
    spec = DictionarySpec(state_names=("psi",), scale=(1.0,), angles=(0,), monomials=((1, 0, 0),))
    model = KoopmanModel(
        np.eye(1),
        np.zeros((1, 1)),
        np.zeros((1, 1)),
        spec,
        AFFINE,
        0.02,
        process_cov=1e-4 * np.eye(1),
        measurement_cov=1e-4 * np.eye(1),
    )
    kf = LiftedKalmanFilter(model, measurement=measurement)
    kf.reset(np.array([np.pi - 0.01]))
    kf.predict(np.zeros(1), np.zeros(1))
    est = kf.update(np.array([-np.pi + 0.01]))  # 0.02 rad ahead, not 2 pi - 0.02 behind
    assert est.innovation[0] == pytest.approx(0.02, abs=1e-9)
    assert est.residual_norm == pytest.approx(0.02, abs=1e-9)


# ---------------------------------------------------------------------------- the shipped certificates
@pytest.fixture(scope="module", params=["duffing", "bicycle"])
def shipped(request, tmp_path_factory):
    bench = request.param
    path = MODELS / f"koopman_{bench}.npz"
    model = KoopmanModel.load(path)
    cert = load_certificate(certificate_path(path, "estimator"), path)
    spec = DatasetSpec(bench, trajectories=3, duration=30.0, seed=11, shard_size=3)
    fresh = Dataset(generate_dataset(spec, tmp_path_factory.mktemp(bench) / "data", progress=False)).load()
    return bench, model, cert, LiftedKalmanFilter(model), fresh


def test_shipped_estimator_certificate_is_the_filter_the_node_runs(shipped):
    _, model, cert, kf, _ = shipped
    assert cert.estimator["measurement"] == "lifted" and verify_certificate(cert, model).ok
    # the node builds LiftedKalmanFilter(model): its gain must be the certified one
    np.testing.assert_allclose(np.asarray(cert.estimator["gain"]), kf.steady.gain, rtol=1e-9, atol=1e-12)
    # and measuring the lifted state must beat measuring only the state by a wide margin
    c_state = measurement_matrix(model, "state")
    gain_state = steady_state_filter(model.A, c_state, model.Q, scaled_measurement_cov(model)).gain
    gamma_state = exact_gain(*error_system(model.A, c_state, gain_state)).gamma
    assert cert.gamma_exact < 0.1 * gamma_state


def _innovations(model, kf, states, controls, extrinsic, seed):
    w = trajectory_disturbance(model.disturbance_map, extrinsic, model.dt)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(states)):
        v = rng.multivariate_normal(np.zeros(model.state_dim), model.R, size=states.shape[1])
        out.append(run_filter(kf, states[i] + v, controls[i], w[i]).residual_norms)
    return out


def test_shipped_bound_holds_nominally_and_a_gross_plant_change_crosses_it(shipped):
    bench, model, cert, kf, fresh = shipped
    bound = cert.residual()
    states, controls, extrinsic = (np.asarray(a, dtype=np.float64) for a in fresh)
    for norms in _innovations(model, kf, states, controls, extrinsic, seed=0):
        for window in (50, 250, len(norms)):
            assert max_window_rms(norms, window) <= bound.bound(window)
    if bench == "duffing":  # forcing 50x the largest amplitude in the training data (docs/koopman.md)
        big = 50.0 * extrinsic
        changed = simulate_batch(make_plant("duffing"), states[:, 0], controls, big, model.dt)
        worst = max(max_window_rms(n, 50) for n in _innovations(model, kf, changed, controls, big, seed=1))
        assert worst > bound.bound(50)


# ------------------------------------------------------------ stamps, jitter and the innovation gate
def test_model_steps_maps_jittered_gaps_to_the_period_grid_with_integer_arithmetic():
    from cert_mppi_ros.koopman.online import model_steps

    dt, tol, max_gap = 20_000_000, 10_000_000, 50_000_000
    assert model_steps(dt, dt, tol, max_gap) == 1
    assert model_steps(dt + 9_999_999, dt, tol, max_gap) == 1  # +-tolerance: one step
    assert model_steps(dt - 10_000_000, dt, tol, max_gap) == 1
    assert model_steps(9_999_999, dt, tol, max_gap) == 0  # under half a period: dropped
    assert model_steps(2 * dt + 3, dt, tol, max_gap) == 2  # one lost measurement: two steps
    assert model_steps(max_gap + 1, dt, tol, max_gap) == -1  # a gap: re-initialize
    assert model_steps(dt + 6_000_000, dt, 5_000_000, max_gap) == -1  # off the grid for a tighter tolerance
    big = 1_800_000_000 * 10**9  # wall-clock stamps: the gap, not the stamp, enters
    assert model_steps((big + dt + 7) - big, dt, tol, max_gap) == 1


def _online(model, **kwargs):
    from cert_mppi_ros.koopman.online import OnlineEstimator

    return OnlineEstimator(LiftedKalmanFilter(model), 20_000_000, **kwargs)


def test_online_estimator_exact_steps_equal_the_offline_filter_and_jitter_is_filtered():
    x, u, w, _, v = simulate(400, seed=3)
    model = linear_model()
    y = x + v
    offline = run_filter(LiftedKalmanFilter(model), y, u, w)
    online = _online(model, nis_gate=None)
    stamps = [5 * 10**17 + k * 20_000_000 for k in range(len(y))]  # exact periods, large stamps
    states = [
        online.step(s, y[k], u[k - 1] if k else np.zeros(1), w[min(k, len(w) - 1)]).estimate.state
        for k, s in enumerate(stamps)
    ]
    np.testing.assert_array_equal(np.array(states), offline.states)  # bit-identical to the offline filter
    jitter = np.random.default_rng(4).integers(-5_000_000, 5_000_000, size=len(y))  # gaps 10-30 ms
    online = _online(model, nis_gate=None)
    results = [
        online.step(s + int(jitter[k]), y[k], u[k - 1] if k else np.zeros(1), w[min(k, len(w) - 1)])
        for k, s in enumerate(stamps)
    ]
    assert [r.kind for r in results].count("update") == len(y) - 1 and online.resets == 1
    np.testing.assert_allclose(np.array([r.estimate.state for r in results]), offline.states)


def test_online_estimator_bridges_a_lost_measurement_drops_early_ones_and_resets_on_gaps():
    x, u, w, _, v = simulate(20, seed=5)
    y = x + v
    online = _online(linear_model(), max_gap_ns=50_000_000)
    assert online.step(0, y[0], np.zeros(1), w[0]).kind == "init"
    bridged = online.step(40_000_000, y[2], u[0], w[0])  # measurement 1 lost: two model steps, held u
    assert bridged.kind == "update" and bridged.model_steps == 2 and online.multi_steps == 1
    early = online.step(45_000_000, y[2], u[1], w[1])
    assert early.kind == "early" and early.estimate is None and online.counts["early"] == 1
    gap = online.step(100_000_000, y[5], u[4], w[4])
    assert gap.kind == "gap" and gap.reset and online.resets == 2
    np.testing.assert_array_equal(gap.estimate.state, y[5])


def test_the_innovation_gate_rejects_gross_faults_keeps_the_prediction_and_reinitializes_after_k():
    from cert_mppi_ros.koopman.estimator import chi_square_gate

    x, u, w, _, v = simulate(200, seed=6)
    y = x + v
    gate = chi_square_gate(1 - 1e-6, 2)
    assert gate == pytest.approx(27.631, rel=1e-4)  # chi-square quantile, 2 degrees of freedom
    online = _online(linear_model(), nis_gate=gate, reinit_after=3)
    nis = []
    for k in range(150):
        result = online.step(k * 20_000_000, y[k], u[k - 1] if k else np.zeros(1), w[k])
        if k:
            nis.append(result.nis)
    assert online.counts["rejected"] == 0 and 1.0 < np.mean(nis) < 3.0  # consistent: E[NIS] = 2
    before = online.kf.lifted_state
    bad = y[150] + [5.0, 0.0]  # 100 sigma
    rejected = online.step(150 * 20_000_000, bad, u[149], w[149])
    assert rejected.kind == "rejected" and rejected.estimate.rejected and rejected.nis > 100 * gate
    prior = linear_model().predict_lifted(before[None], u[149][None], w[149][None])[0]
    np.testing.assert_allclose(online.kf.lifted_state, prior)  # the fault did not enter the estimate
    kinds = [online.step(k * 20_000_000, y[k] + [5.0, 0], u[k - 1], w[k - 1]).kind for k in (151, 152)]
    assert kinds == ["rejected", "reinit"] and online.rejected_in_a_row == 0 and online.resets == 2
    np.testing.assert_array_equal(online.kf.estimate().state, y[152] + [5.0, 0])  # at the measurement


def test_online_estimator_parameter_checks():
    model = linear_model()
    with pytest.raises(ConfigError, match="period_tolerance"):
        _online(model, period_tolerance=0.7)
    with pytest.raises(ConfigError, match="nis_gate"):
        _online(model, nis_gate=-1.0)
    with pytest.raises(ConfigError, match="max_gap_ns"):
        _online(model, max_gap_ns=1)
    from cert_mppi_ros.koopman.online import OnlineEstimator

    with pytest.raises(ConfigError, match="model's dt"):
        OnlineEstimator(LiftedKalmanFilter(model), 10_000_000)
