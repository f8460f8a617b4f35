"""Bounded-real Riccati certificates and the SDP fallback: P from the Riccati equation at (1 + eps) gamma*,
verified in numpy; engaged when the solver fails; never for a Schur-unstable A."""

import dataclasses
import json

import cvxpy as cp
import numpy as np
import pytest

from cert_mppi_ros.certify import certificate as certificate_module
from cert_mppi_ros.certify.certificate import Certificate, certify_system
from cert_mppi_ros.certify.hinf import exact_gain
from cert_mppi_ros.certify.lmi import gain_of, iss_matrix, verify_lmi
from cert_mppi_ros.certify.riccati import (
    EPS_SCHEDULE,
    bounded_real_storage,
    relative_margin,
    riccati_certificate_p,
)
from cert_mppi_ros.certify.sdp import DEFAULT_MARGIN, solve_iss_sdp
from cert_mppi_ros.core.errors import ConfigError


def random_system(n, p, rho, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    a *= rho / np.max(np.abs(np.linalg.eigvals(a)))
    return a, rng.normal(size=(n, p))


def seeded_systems():
    rng = np.random.default_rng(2024)
    for n in range(2, 13):
        for p in (1, 2, 3):
            yield n, p, float(rng.uniform(0.3, 0.98)), int(rng.integers(1_000_000))


@pytest.mark.parametrize(("n", "p", "rho", "seed"), list(seeded_systems()))
def test_riccati_p_passes_the_numpy_check_just_above_gamma_star(n, p, rho, seed):
    a, e = random_system(n, p, rho, seed)
    exact = exact_gain(a, e)
    ric = riccati_certificate_p(a, e, exact.gamma)
    assert ric.eps in EPS_SCHEDULE and ric.delta == DEFAULT_MARGIN
    assert ric.gamma == pytest.approx((1 + ric.eps) * exact.gamma, rel=1e-14)
    assert 0 < ric.gamma / exact.gamma - 1 <= 1e-3
    check = verify_lmi(ric.P, a, e, ric.gamma)  # the check an SDP P gets
    assert check.ok and check.min_eig_p > 0 and check.max_eig_normalized <= -ric.delta
    # strict by the project's relative margin: Psi <= -delta diag(P + I, gamma^2 I), and no more
    assert ric.achieved_margin == pytest.approx(ric.delta, rel=1e-3)
    assert exact.gamma * (1 - 1e-9) <= gain_of(ric.P, a, e) <= ric.gamma
    assert not verify_lmi(ric.P, a, e, 0.999 * exact.gamma).ok


def test_riccati_solution_is_singular_at_equality_and_the_margin_makes_it_strict():
    a, e = random_system(6, 2, 0.9, seed=11)
    gamma_star = exact_gain(a, e).gamma
    gamma = 1.01 * gamma_star
    P = bounded_real_storage(a, e, gamma)
    r = gamma**2 * np.eye(2) - e.T @ P @ e
    residual = a.T @ P @ a - P + np.eye(6) + a.T @ P @ e @ np.linalg.solve(r, e.T @ P @ a)
    assert np.linalg.norm(residual) <= 1e-9 * np.linalg.norm(P)
    assert np.linalg.eigvalsh(P)[0] >= 1 - 1e-9 and np.linalg.eigvalsh(r)[0] > 0
    # Psi is only semidefinite at the Riccati equality (nullity N): the numpy check rightly refuses it
    eig = np.linalg.eigvalsh(iss_matrix(P, a, e, gamma))
    assert abs(eig[-1]) <= 1e-9 * np.linalg.norm(P) and np.sum(np.abs(eig) <= 1e-9 * np.linalg.norm(P)) == 6
    assert not verify_lmi(P, a, e, gamma).ok
    # the perturbation: solve for (A, E)/sqrt(1 - d), weight (1 + d)/(1 - d) (I -> (1+d) I, P -> (1-d) P,
    # gamma^2 -> (1-d) gamma^2): then Psi_K(P, gamma) + d diag(P + I, gamma^2 I) is the singular term
    d = 1e-6
    s = 1 / np.sqrt(1 - d)
    Pd = bounded_real_storage(a * s, e * s, gamma, weight=(1 + d) / (1 - d))
    shifted = iss_matrix(Pd, a, e, gamma) + d * np.block(
        [[Pd + np.eye(6), np.zeros((6, 2))], [np.zeros((2, 6)), gamma**2 * np.eye(2)]]
    )
    assert abs(np.linalg.eigvalsh(shifted)[-1]) <= 1e-9 * np.linalg.norm(Pd)
    assert verify_lmi(Pd, a, e, gamma).ok
    assert relative_margin(Pd, a, e, gamma) == pytest.approx(d, rel=1e-4)


def test_weight_is_the_sdp_output_weight():
    a, e = random_system(4, 1, 0.7, seed=5)
    w = 2.5
    gamma_w = np.sqrt(w) * exact_gain(a, e).gamma  # the gain from w to sqrt(weight) z
    P = bounded_real_storage(a, e, 1.001 * gamma_w, weight=w)
    # Psi with w I in the (1,1) block is Psi_K of P / w at gamma / sqrt(w)
    eig = np.linalg.eigvalsh(iss_matrix(P / w, a, e, 1.001 * gamma_w / np.sqrt(w)))
    assert abs(eig[-1]) <= 1e-9 * np.linalg.norm(P)
    with pytest.raises(ConfigError, match=r"gamma=.* <= gamma\*="):
        bounded_real_storage(a, e, 0.999 * gamma_w, weight=w)


def test_below_gamma_star_and_bad_arguments_raise_clear_errors():
    a, e = random_system(5, 2, 0.8, seed=3)
    gamma_star = exact_gain(a, e).gamma
    for factor in (0.5, 1 - 1e-6, 1.0):
        with pytest.raises(ConfigError, match=r"gamma=.* <= gamma\*=.*no stabilizing solution"):
            bounded_real_storage(a, e, factor * gamma_star)
    with pytest.raises(ConfigError, match=r"^A: spectral radius 1\.01 >= 1 \(not Schur stable\)"):
        bounded_real_storage(np.diag([1.01, 0.5]), np.ones((2, 1)), 100.0)
    with pytest.raises(ConfigError, match=r"^gamma="):
        bounded_real_storage(a, e, -1.0)
    with pytest.raises(ConfigError, match=r"^weight="):
        bounded_real_storage(a, e, 2 * gamma_star, weight=0.0)
    with pytest.raises(ConfigError, match=r"^A: spectral radius"):
        riccati_certificate_p(np.diag([1.0, 0.5]), np.ones((2, 1)), 10.0)
    with pytest.raises(ConfigError, match=r"^A: spectral radius .* >= sqrt\(1 - delta\)"):
        riccati_certificate_p(np.diag([1 - 1e-9, 0.5]), np.ones((2, 1)))
    with pytest.raises(ConfigError, match=r"^gamma_star="):
        riccati_certificate_p(a, e, 0.0)
    with pytest.raises(ConfigError, match=r"^eps="):
        riccati_certificate_p(a, e, gamma_star, eps=[1e-6, -1.0])
    with pytest.raises(ConfigError, match=r"^margin="):
        riccati_certificate_p(a, e, gamma_star, margin=1.0)
    # a gamma* that is too small is never "certified": every attempt lies below the optimum
    with pytest.raises(ConfigError, match=r"^eps=.*no gamma .* below the strict problem's optimum"):
        riccati_certificate_p(a, e, 0.5 * gamma_star)
    # margin 0: the strictness floor DEFAULT_MARGIN still gives a strict LMI
    ric = riccati_certificate_p(a, e, gamma_star, margin=0.0)
    assert ric.delta == DEFAULT_MARGIN and verify_lmi(ric.P, a, e, ric.gamma).ok


def _solver_error(self, *args, **kwargs):
    raise cp.error.SolverError("simulated solver failure")


def _assert_riccati_certificate(result, a, e, reason):
    feasible, gamma, P, check, exact, sdp, message = result
    assert feasible and P is not None and check.ok
    assert message.startswith("feasible: bounded-real Riccati fallback at gamma = ")
    assert f"(solver: {reason}" in message
    assert 0 < gamma / exact["gamma"] - 1 <= 1e-3
    assert verify_lmi(P, a, e, gamma).ok  # the numpy check passed, and passes again here
    assert sdp["fallback"]["gamma"] == gamma and sdp["fallback"]["check"]["ok"]
    return feasible, gamma, P, check, exact, sdp, message


def test_fallback_engages_when_the_solver_raises(monkeypatch):
    a, e = random_system(6, 2, 0.9, seed=21)
    monkeypatch.setattr(cp.Problem, "solve", _solver_error)
    assert solve_iss_sdp(a, e).status.startswith("solver_error: simulated")
    result = _assert_riccati_certificate(certify_system(a, e), a, e, "solver_error: simulated")
    _, gamma, P, check, exact, sdp, message = result
    assert sdp["gamma"] is None and sdp["status"].startswith("solver_error")  # the SDP's record is kept
    # the Certificate built from it names the method and round-trips through strict JSON
    cert = Certificate(
        "model", True, gamma, P, check.to_dict(), exact, sdp, 0.9, DEFAULT_MARGIN, message, {"dim": 6}
    )
    data = json.loads(cert.to_json())
    assert data["method"].startswith("bounded-real Riccati") and "status solver_error" in data["method"]
    assert data["sdp"]["fallback"]["eps"] in EPS_SCHEDULE
    assert Certificate.from_dict(data).gamma == gamma


def test_fallback_engages_when_the_solver_reports_infeasible_or_a_bad_p(monkeypatch):
    a, e = random_system(5, 1, 0.8, seed=8)
    real = solve_iss_sdp

    def says_infeasible(*args, **kwargs):
        return dataclasses.replace(
            real(*args, **kwargs), feasible=False, gamma=None, P=None, status="infeasible"
        )

    monkeypatch.setattr(certificate_module, "solve_iss_sdp", says_infeasible)
    _assert_riccati_certificate(certify_system(a, e), a, e, "infeasible")

    def bad_p(*args, **kwargs):
        res = real(*args, **kwargs)
        return dataclasses.replace(res, P=-res.P, status="optimal_inaccurate")

    monkeypatch.setattr(certificate_module, "solve_iss_sdp", bad_p)
    _assert_riccati_certificate(
        certify_system(a, e), a, e, "optimal_inaccurate, but its P fails the numpy check"
    )


def test_solver_success_is_unchanged():
    a, e = random_system(4, 2, 0.8, seed=7)
    feasible, _, P, check, _, sdp, message = certify_system(a, e)
    assert feasible and check.ok and "fallback" not in sdp and "Riccati" not in message
    assert np.array_equal(P, solve_iss_sdp(a, e).P)


@pytest.mark.parametrize("rho", [1.0, 1.02])
def test_schur_unstable_a_stays_infeasible(monkeypatch, rho):
    a, e = np.diag([rho, 0.5]), np.ones((2, 1))
    for solver_fails in (False, True):
        if solver_fails:
            monkeypatch.setattr(cp.Problem, "solve", _solver_error)
        feasible, gamma, _, check, exact, sdp, message = certify_system(a, e)
        assert not feasible and gamma is None and not check.ok and not exact["stable"]
        assert "fallback" not in sdp and "Riccati" not in message and message.startswith("infeasible")


def test_stable_but_inside_the_strictness_margin_stays_infeasible():
    """rho(A) = 1 - 1e-9: Schur stable with a finite gamma*, but no P meets the relative margin 1e-7; the
    fallback says so instead of faking a certificate."""
    a, e = np.diag([1 - 1e-9, 0.5]), np.ones((2, 1))
    feasible, gamma, _, check, exact, sdp, message = certify_system(a, e)
    assert exact["stable"] and np.isfinite(exact["gamma"])
    assert not feasible and gamma is None and not check.ok and "fallback" not in sdp
    assert "bounded-real Riccati fallback failed: A: spectral radius" in message


def test_regression_random_system_that_cvxopt_fails():
    """A random stable system with gamma* = 5.44 (``random_system(3, 2, 0.5, seed=10)``, the primal
    formulation) on which CVXOPT 1.3.3 under cvxpy 1.9.3 raises "Solver 'CVXOPT' failed" today (found by a
    seeded search over N = 2..12, p = 1..3, rho in {0.3, 0.4, 0.5, 0.6}, seeds 0..11: 2 of 1584 systems
    fail; among 3000 systems with rho uniform in (0.3, 0.99), 13 do, all certified by the fallback). Before
    the fallback it was reported infeasible. Whatever the solver does on it, it must be certified."""
    a, e = random_system(3, 2, 0.5, seed=10)
    exact = exact_gain(a, e)
    assert exact.gamma == pytest.approx(5.4411019, rel=1e-7)
    sdp = solve_iss_sdp(a, e)
    feasible, gamma, P, check, _, sdp_dict, message = certify_system(a, e)
    assert feasible and check.ok and verify_lmi(P, a, e, gamma).ok
    assert 0 < gamma / exact.gamma - 1 <= 1e-3
    if sdp.status not in ("optimal", "optimal_inaccurate"):  # the failure this test pins
        assert "bounded-real Riccati fallback" in message and sdp_dict["fallback"]["eps"] == 1e-6
        assert sdp.status in message
