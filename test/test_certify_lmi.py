"""ISS LMI (eq. 7): analytic gains, SDP vs exact method, infeasible systems, numpy verification."""

import numpy as np
import pytest

from cert_mppi_ros.certify.certificate import certify_system
from cert_mppi_ros.certify.hinf import exact_gain, sigma_max, unit_circle_crossings
from cert_mppi_ros.certify.lmi import gain_of, iss_matrix, verify_lmi
from cert_mppi_ros.certify.sdp import SteinSolver, solve_iss_sdp
from cert_mppi_ros.core.errors import ConfigError, NonFiniteError, ShapeError


def random_system(n, p, rho, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    a *= rho / np.max(np.abs(np.linalg.eigvals(a)))
    return a, rng.normal(size=(n, p))


@pytest.mark.parametrize(("a", "e"), [(0.5, 2.0), (-0.8, 0.3), (0.95, -1.0)])
def test_scalar_gain_is_e_over_one_minus_a(a, e):
    expected = abs(e) / (1 - abs(a))
    exact = exact_gain(np.array([[a]]), np.array([[e]]))
    assert exact.gamma == pytest.approx(expected, rel=1e-9)
    assert exact.lower <= expected <= exact.upper * (1 + 1e-12)
    for formulation in ("primal", "reduced-dual"):
        sdp = solve_iss_sdp(np.array([[a]]), np.array([[e]]), margin=0.0, formulation=formulation)
        assert sdp.status == "optimal"
        assert sdp.gamma == pytest.approx(expected, rel=1e-5)


def test_diagonal_mimo_gain_is_the_worst_channel():
    a = np.diag([0.3, -0.9, 0.6])
    exact = exact_gain(a, np.eye(3))
    assert exact.gamma == pytest.approx(1 / (1 - 0.9), rel=1e-9)
    assert exact.peak_frequency == pytest.approx(np.pi)


@pytest.mark.parametrize(("n", "p"), [(5, 1), (6, 3)])
def test_sdp_formulations_agree_with_exact_and_verify(n, p):
    a, e = random_system(n, p, 0.9, seed=n)
    exact = exact_gain(a, e)
    dense = np.max(sigma_max(a, e, np.linspace(0, np.pi, 20001)))
    assert dense <= exact.gamma * (1 + 1e-9) and exact.gamma <= dense * (1 + 1e-3)
    assert exact.sweep_lower_bound <= exact.gamma
    assert len(unit_circle_crossings(a, e, 0.99 * exact.gamma)) > 0
    assert len(unit_circle_crossings(a, e, 1.001 * exact.gamma)) == 0
    for formulation in ("primal", "reduced-dual"):
        free = solve_iss_sdp(a, e, margin=0.0, formulation=formulation)
        assert free.gamma == pytest.approx(exact.gamma, rel=1e-5)
        res = solve_iss_sdp(a, e, margin=1e-7, formulation=formulation)
        assert res.gamma >= exact.gamma * (1 - 1e-7)
        check = verify_lmi(res.P, a, e, res.gamma)
        assert check.ok and check.max_eig_psi < 0 and check.min_eig_p > 0
        # the P certifies every gamma above its own gain and none below the optimum
        g_p = gain_of(res.P, a, e)
        assert exact.gamma * (1 - 1e-6) <= g_p <= res.gamma
        assert not verify_lmi(res.P, a, e, 0.999 * exact.gamma).ok


@pytest.mark.parametrize("rho", [1.0, 1.05])
def test_spectral_radius_at_least_one_is_infeasible(rho):
    a = np.diag([rho, 0.5])
    e = np.ones((2, 1))
    assert not exact_gain(a, e).stable and exact_gain(a, e).gamma == np.inf
    primal = solve_iss_sdp(a, e, formulation="primal")
    assert not primal.feasible and "infeasible" in primal.status
    feasible, gamma, _, check, _, _, message = certify_system(a, e)
    assert not feasible and gamma is None and not check.ok and "infeasible" in message
    with pytest.raises(ConfigError, match="Schur-stable"):
        solve_iss_sdp(a, e, formulation="reduced-dual")


def test_large_unstable_system_is_reported_without_solver():
    a = np.eye(40) * 1.001
    res = solve_iss_sdp(a, np.ones((40, 1)))
    assert not res.feasible and res.solver == "none" and "spectral radius" in res.message


def test_verify_detects_a_wrong_certificate_and_bad_input():
    a, e = random_system(4, 2, 0.8, seed=7)
    res = solve_iss_sdp(a, e)
    assert verify_lmi(res.P, a, e, res.gamma).ok
    assert not verify_lmi(-res.P, a, e, res.gamma).ok
    assert not verify_lmi(res.P, 1.1 * a, e, res.gamma).ok
    bad = res.P.copy()
    bad[0, 0] = np.nan
    check = verify_lmi(bad, a, e, res.gamma)
    assert not check.ok and np.isnan(check.max_eig_psi)
    assert not verify_lmi(res.P, a, e, -res.gamma).ok
    with pytest.raises(ShapeError, match="P: expected shape"):
        verify_lmi(res.P[:3, :3], a, e, res.gamma)
    psi = iss_matrix(res.P, a, e, res.gamma)
    np.testing.assert_allclose(psi, psi.T)


def test_bad_systems_are_refused():
    with pytest.raises(ShapeError, match="square"):
        exact_gain(np.zeros((2, 3)), np.zeros((2, 1)))
    with pytest.raises(ShapeError, match="E"):
        solve_iss_sdp(np.eye(2) * 0.5, np.zeros((3, 1)))
    with pytest.raises(NonFiniteError, match="A"):
        exact_gain(np.array([[np.nan]]), np.array([[1.0]]))
    with pytest.raises(ConfigError, match="margin"):
        solve_iss_sdp(np.eye(2) * 0.5, np.ones((2, 1)), margin=2.0)


def test_stein_solver_residual():
    a, _ = random_system(7, 1, 0.97, seed=3)
    q = np.random.default_rng(4).normal(size=(7, 7))
    x = SteinSolver(a).solve(q)
    np.testing.assert_allclose(x - a @ x @ a.T, q, atol=1e-10)
