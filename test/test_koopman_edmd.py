"""EDMD with inputs from streamed moments: exact recovery, invariant subspaces, streaming = batch, errors."""

import itertools

import numpy as np
import pytest

from cert_mppi_ros.core.errors import ConfigError, NonFiniteError, ShapeError
from cert_mppi_ros.koopman.dictionary import DictionarySpec
from cert_mppi_ros.koopman.edmd import Moments, fit_edmd, residual_covariance, residual_rms


def _linear_data(rng, a, b, e, steps=400):
    n, m, p = a.shape[0], b.shape[1], e.shape[1]
    x = np.zeros((steps + 1, n))
    x[0] = rng.normal(size=n)
    u = rng.normal(size=(steps, m))
    w = rng.normal(size=(steps, p))
    for k in range(steps):
        x[k + 1] = a @ x[k] + b @ u[k] + e @ w[k]
    return x, u, w


def test_recovers_an_exactly_linear_system():
    rng = np.random.default_rng(0)
    a = np.array([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.0, 0.05, 0.7]])
    b = rng.normal(size=(3, 2))
    e = rng.normal(size=(3, 1))
    x, u, w = _linear_data(rng, a, b, e)
    mom = Moments(3, 2, 1)
    mom.add(x[:-1], u, w, x[1:])
    fit = fit_edmd(mom, regularization=0.0)
    np.testing.assert_allclose(fit.A, a, atol=1e-10)
    np.testing.assert_allclose(fit.B, b, atol=1e-10)
    np.testing.assert_allclose(fit.E, e, atol=1e-10)
    # residuals from moments cancel to ~sqrt(eps) * RMS(Y): exact data give ~1e-8, not 0
    assert residual_rms(mom, fit)["norm_rms"] < 1e-6


def test_finite_koopman_invariant_subspace():
    # x1+ = a x1 + u, x2+ = b x2 + c x1^2 is nonlinear, but span{x1, x2, x1^2} is invariant when u = 0:
    # (x1^2)+ = a^2 x1^2. EDMD on that dictionary must find the exact lifted linear model.
    a, b, c = 0.9, 0.5, 0.3
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, size=(500, 2))
    x_next = np.column_stack([a * x[:, 0], b * x[:, 1] + c * x[:, 0] ** 2])
    spec = DictionarySpec(state_names=("x1", "x2"), scale=(1.0, 1.0), monomials=((1, 0), (0, 1), (2, 0)))
    mom = Moments(3, 1, 0)
    mom.add(
        spec.lift(x),
        np.zeros((500, 1)) + rng.normal(size=(500, 1)) * 0,
        np.zeros((500, 0)),
        spec.lift(x_next),
    )
    fit = fit_edmd(mom, regularization=1e-14)
    expected = np.array([[a, 0, 0], [0, b, c], [0, 0, a**2]])
    np.testing.assert_allclose(fit.A, expected, atol=1e-8)
    assert np.max(np.abs(residual_covariance(mom, fit))) < 1e-14


def test_streaming_equals_batch_and_subset():
    rng = np.random.default_rng(2)
    a = np.diag([0.9, 0.5])
    x, u, w = _linear_data(rng, a, np.ones((2, 1)), np.ones((2, 1)), steps=300)
    whole, parts = Moments(2, 1, 1), Moments(2, 1, 1)
    whole.add(x[:-1], u, w, x[1:])
    for lo in range(0, 300, 70):
        parts.add(x[lo : lo + 70][: 300 - lo], u[lo : lo + 70], w[lo : lo + 70], x[lo + 1 : lo + 71])
    assert parts.count == whole.count == 300
    np.testing.assert_allclose(parts.G, whole.G, rtol=1e-12)
    np.testing.assert_allclose(parts.H, whole.H, rtol=1e-12)
    np.testing.assert_allclose(fit_edmd(parts, 1e-6).A, fit_edmd(whole, 1e-6).A, rtol=1e-10, atol=1e-12)
    sub = whole.subset([1])
    direct = Moments(1, 1, 1)
    direct.add(x[:-1, 1:], u, w, x[1:, 1:])
    np.testing.assert_allclose(sub.G, direct.G, rtol=1e-12)
    np.testing.assert_allclose(sub.H, direct.H, rtol=1e-12)


def test_regularization_shrinks_towards_zero():
    rng = np.random.default_rng(3)
    x, u, w = _linear_data(rng, np.diag([0.99, 0.9]), np.ones((2, 1)), np.zeros((2, 1)))
    mom = Moments(2, 1, 1)
    mom.add(x[:-1], u, w, x[1:])
    rho = [np.max(np.abs(np.linalg.eigvals(fit_edmd(mom, lam).A))) for lam in (1e-8, 1e-2, 1e-1, 1.0)]
    assert all(r1 > r2 for r1, r2 in itertools.pairwise(rho))


def test_bad_input_errors():
    mom = Moments(2, 1, 1)
    with pytest.raises(ShapeError, match=r"z_next: expected shape \(4, 2\), got \(4, 3\)"):
        mom.add(np.zeros((4, 2)), np.zeros((4, 1)), np.zeros((4, 1)), np.zeros((4, 3)))
    bad = np.zeros((4, 2))
    bad[2, 1] = np.nan
    with pytest.raises(NonFiniteError, match="index"):
        mom.add(bad, np.zeros((4, 1)), np.zeros((4, 1)), np.zeros((4, 2)))
    with pytest.raises(ConfigError, match="no snapshot pairs"):
        fit_edmd(mom)
    mom.add(np.ones((1, 2)), np.ones((1, 1)), np.ones((1, 1)), np.ones((1, 2)))
    with pytest.raises(ConfigError, match="singular"):
        fit_edmd(mom, regularization=0.0)
    with pytest.raises(ConfigError, match="regularization"):
        fit_edmd(mom, regularization=-1.0)
