"""LMI certificates on hand-built matrices with known answers (Omega of eq. 4, ICODE contraction)."""

import numpy as np
import pytest
import torch

from cert_mppi_ros.certify.neural_lmi import (
    box_vertices,
    contraction_residuals,
    omega_matrix,
    solve_contraction,
    solve_omega,
)
from cert_mppi_ros.core.errors import ConfigError


def test_omega_matrix_matches_eq4_blocks_for_numpy_and_torch():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    M = rng.normal(size=(3, 3))
    P = M @ M.T + np.eye(3)
    lam, kappa = 0.7, 2.0
    omega = omega_matrix(A, P, lam, kappa)
    np.testing.assert_allclose(omega[:3, :3], P @ A + A.T @ P + lam * kappa * np.eye(3) + P)
    np.testing.assert_allclose(omega[:3, 3:], -lam * np.eye(3) + P @ A.T)
    np.testing.assert_allclose(omega[3:, :3], -lam * np.eye(3) + A @ P)
    np.testing.assert_allclose(omega[3:, 3:], -2 * lam / kappa * np.eye(3))
    np.testing.assert_allclose(omega, omega.T)
    as_torch = omega_matrix(torch.as_tensor(A), torch.as_tensor(P), lam, kappa)
    np.testing.assert_allclose(as_torch.numpy(), omega)


def test_omega_feasible_for_a_stable_symmetric_matrix_with_overshoot_one():
    # A = -2 I: P = I is optimal (the condition number cannot go below 1), so sqrt(cond P) = 1 (the paper's
    # gamma_NN). The L2 gain w -> z (now gamma_nn) is that of the worst sector member phi = kappa z:
    # 1 / (2 - kappa) = 1/1.9, up to the certificate's 1e-4 relative margin.
    cert = solve_omega(-2.0 * np.eye(3), kappa=0.1)
    assert cert.feasible and cert.solver == "CLARABEL"
    assert cert.overshoot_sqrt_cond_p == pytest.approx(1.0, abs=1e-4)
    assert cert.gamma_nn == pytest.approx(1.0 / 1.9, rel=2e-4) and cert.gamma_nn >= 1.0 / 1.9
    assert cert.l2_gain["feasible"] and cert.l2_gain["gamma"] == cert.gamma_nn
    assert cert.omega_max_eig < 0
    # the returned point satisfies the LMI in numpy
    assert np.linalg.eigvalsh(omega_matrix(-2.0 * np.eye(3), cert.P, cert.lam, 0.1)).max() < 0


def test_omega_infeasible_for_an_unstable_matrix():
    # He(PA) + P = 3P > 0 for A = I whatever P > 0: the (1,1) block can never be negative.
    cert = solve_omega(np.eye(2), kappa=0.1)
    assert not cert.feasible and cert.P is None and cert.gamma_nn is None
    assert cert.overshoot_sqrt_cond_p is None and not cert.l2_gain["feasible"]
    assert cert.slack > 0 and "infeasible" in cert.message


def test_omega_rejects_bad_arguments():
    with pytest.raises(ConfigError, match="kappa"):
        solve_omega(-np.eye(2), kappa=0.0)
    with pytest.raises(ConfigError, match="square"):
        solve_omega(np.ones((2, 3)), kappa=1.0)


def test_box_vertices():
    v = box_vertices(2)
    assert v.shape == (4, 2) and set(map(tuple, v)) == {(-1, -1), (-1, 1), (1, -1), (1, 1)}


def test_contraction_rate_of_known_systems():
    eye = np.eye(3)
    # dz = -z: rate 1 (He(PA) + 2cP <= 0 iff c <= 1 for P = I, and no P does better)
    cert = solve_contraction(-eye, np.zeros((2, 3, 3)), lipschitz=0.0)
    assert cert.contracting and cert.vertices == 4
    assert cert.max_rate == pytest.approx(1.0, abs=5e-3)
    # with A(s) = -I + s 0.5 I, s in [-1, 1], and ||dg/dz|| <= 0.2: worst vertex -0.5, minus 0.2 -> 0.3
    cert = solve_contraction(-eye, 0.5 * eye[None], lipschitz=0.2)
    assert cert.max_rate == pytest.approx(0.3, abs=5e-3)
    assert cert.rate == pytest.approx(0.5 * cert.max_rate)
    assert max(cert.vertex_max_eig) < 0
    assert max(contraction_residuals(-eye, 0.5 * eye[None], 0.2, cert.rate, cert.P)) < 0


def test_contraction_needs_a_common_metric():
    # each vertex matrix is Hurwitz, yet the pair has no common quadratic Lyapunov function
    A1 = np.array([[-0.1, 1.0], [-10.0, -0.1]])
    A2 = np.array([[-0.1, 10.0], [-1.0, -0.1]])
    A0, N = 0.5 * (A1 + A2), 0.5 * (A2 - A1)[None]
    assert np.linalg.eigvals(A1).real.max() < 0 and np.linalg.eigvals(A2).real.max() < 0
    cert = solve_contraction(A0, N, lipschitz=0.0)
    assert not cert.contracting and cert.max_rate <= 0 and "not contracting" in cert.message


def test_contraction_of_an_unstable_system_is_refused():
    cert = solve_contraction(np.eye(2), np.zeros((1, 2, 2)), lipschitz=0.0)
    assert not cert.contracting
    assert cert.max_rate == pytest.approx(-1.0, abs=5e-3)
    with pytest.raises(ConfigError, match="lipschitz"):
        solve_contraction(-np.eye(2), np.zeros((1, 2, 2)), lipschitz=-1.0)


@pytest.mark.parametrize(
    ("kappa", "a", "feasible"),
    [(0.25, 0.70, False), (0.25, 0.85, True), (0.5, 1.45, False), (0.5, 1.70, True), (1.0, 10.0, False)],
)
def test_omega_for_scaled_identity_matches_the_analytic_boundary(kappa, a, feasible):
    # For A = -a I, eq. (4) decouples along the eigenvectors of P; the Schur complement minimized over
    # lambda gives p (1 - a (2 - (1 + sqrt 3) kappa)) < 0: feasible iff kappa < 2 / (1 + sqrt 3) and
    # a > 1 / (2 - (1 + sqrt 3) kappa). kappa = 0.25 -> a > 0.759; kappa = 0.5 -> a > 1.577; kappa = 1: never.
    cert = solve_omega(-a * np.eye(2), kappa=kappa)
    assert cert.feasible is feasible, cert.message
