"""Lifted Kalman filter: steady-state gain, exact error dynamics, covariance, and the residual bound."""

import numpy as np
import pytest
import scipy.linalg as sla

from cert_mppi_ros.certify.certificate import certify_model
from cert_mppi_ros.core.errors import ConfigError, NonFiniteError, ShapeError
from cert_mppi_ros.koopman.dictionary import DictionarySpec
from cert_mppi_ros.koopman.disturbance import DisturbanceMap
from cert_mppi_ros.koopman.estimator import LiftedKalmanFilter, error_system, measurement_matrix
from cert_mppi_ros.koopman.model import KoopmanModel

A = np.array([[0.98, 0.05], [-0.1, 0.9]])
B = np.array([[0.0], [0.05]])
E = np.array([[0.0], [0.1]])
Q = np.diag([1e-4, 4e-4])
R = np.diag([0.05, 0.1]) ** 2


def linear_model():
    spec = DictionarySpec(state_names=("q", "q_dot"), scale=(1.0, 1.0), monomials=((1, 0), (0, 1)))
    dist = DisturbanceMap(kind="affine", extrinsic_dim=1, names=("w",), offset=(0.0,), scale=(1.0,))
    return KoopmanModel(
        A, B, E, spec, dist, dt=0.02, process_cov=Q, measurement_cov=R, metadata={"benchmark": "toy"}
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
    innov = []
    for k in range(len(u)):
        kf.predict(u[k], w[k])
        est = kf.update(x[k + 1] + v[k + 1])
        e_next = x[k + 1] - est.state
        np.testing.assert_allclose(e_next, a_e @ err[-1] + e_e @ np.concatenate([r[k], v[k + 1]]), atol=1e-12)
        err.append(e_next)
        innov.append(est.residual_norm)
        assert est.covariance.shape == (2, 2)
    err = np.array(err[100:])
    sample = err.T @ err / len(err)
    np.testing.assert_allclose(np.diag(sample), np.diag(kf.steady.posterior_cov), rtol=0.2)


def test_innovation_stays_below_the_certified_bound():
    model = linear_model()
    x, u, w, r, v = simulate(seed=1)
    # residual level d_bar: RMS of ||[r; v]|| (what training would measure)
    model.metadata["residual_norm_rms"] = float(np.sqrt(np.mean(np.sum(r**2, 1))))
    cert = certify_model(model, "estimator")
    assert cert.feasible
    bound = cert.residual()
    kf = LiftedKalmanFilter(model)
    kf.reset(x[0])
    norms = []
    for k in range(len(u)):
        kf.predict(u[k], w[k])
        norms.append(kf.update(x[k + 1] + v[k + 1]).residual_norm)
    norms = np.array(norms)
    for window in (20, 200, len(norms)):
        worst = max(
            np.sqrt(np.mean(norms[i : i + window] ** 2)) for i in range(0, len(norms) - window + 1, 10)
        )
        assert worst <= bound.bound(window)
    # a plant whose one-step residual is 30x the certified level drives the innovation above the bound
    kf.reset(x[0])
    y, big = x[0].copy(), []
    for k in range(600):
        y = A @ y + B @ u[k] + E @ w[k] + 30 * r[k]
        kf.predict(u[k], w[k])
        big.append(kf.update(y + v[k + 1]).residual_norm)
    assert np.sqrt(np.mean(np.array(big[100:]) ** 2)) > bound.bound(500)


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


def test_angle_innovation_is_wrapped():
    spec = DictionarySpec(state_names=("psi",), scale=(1.0,), angles=(0,), monomials=((1, 0, 0),))
    dist = DisturbanceMap(kind="affine", extrinsic_dim=1, names=("w",), offset=(0.0,), scale=(1.0,))
    model = KoopmanModel(
        np.eye(1),
        np.zeros((1, 1)),
        np.zeros((1, 1)),
        spec,
        dist,
        0.02,
        process_cov=1e-4 * np.eye(1),
        measurement_cov=1e-4 * np.eye(1),
    )
    kf = LiftedKalmanFilter(model)
    kf.reset(np.array([np.pi - 0.01]))
    kf.predict(np.zeros(1), np.zeros(1))
    est = kf.update(np.array([-np.pi + 0.01]))  # 0.02 rad ahead, not 2 pi - 0.02 behind
    assert est.innovation[0] == pytest.approx(0.02, abs=1e-9)
