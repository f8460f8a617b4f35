"""The S-procedure L2 gain of the CSODE (``lmi.l2_gain_lmi``): the bounded-real lemma at kappa = 0, a simulation
check that no input and no sector nonlinearity exceeds the certified gain, infeasibility, shipped models."""

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from cert_mppi_ros.certify.neural_lmi import l2_gain_lmi, l2_gain_matrix, solve_omega
from cert_mppi_ros.core.errors import ConfigError


def _sigma_max(A, B, C, w):
    return float(np.linalg.svd(C @ np.linalg.solve(1j * w * np.eye(len(A)) - A, B), compute_uv=False)[0])


def hinf_norm(A, B, C):
    """H-infinity norm and peak frequency of (A, B, C): dense sweep, then a bounded refinement."""
    grid = np.concatenate([[0.0], np.logspace(-3, 3, 3000)])
    values = [_sigma_max(A, B, C, w) for w in grid]
    i = int(np.argmax(values))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(
        lambda w: -_sigma_max(A, B, C, w), bounds=(lo, hi), method="bounded", options={"xatol": 1e-10}
    )
    if -res.fun > values[i]:
        return float(-res.fun), float(res.x)
    return float(values[i]), float(grid[i])


def random_stable(seed, n=3, m=2, margin=1.0):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    A = M - (np.linalg.eigvals(M).real.max() + margin) * np.eye(n)
    return A, rng.normal(size=(n, m)), rng


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_kappa_zero_is_the_bounded_real_lemma(seed):
    A, B, rng = random_stable(seed, n=4, m=2, margin=0.3)
    C = rng.normal(size=(2, 4)) if seed % 2 else np.eye(4)
    cert = l2_gain_lmi(A, B, 0.0, C=C)
    assert cert.feasible, cert.message
    hinf, _ = hinf_norm(A, B, C)
    assert cert.gamma == pytest.approx(hinf, rel=1e-3)
    assert cert.gamma_optimal == pytest.approx(hinf, rel=1e-4)
    assert cert.gamma >= hinf * (1 - 1e-6)  # the verified value is an upper bound
    assert l2_gain_matrix(A, B, 0.0, cert.P, 0.0, cert.gamma, C).shape == (6, 6)
    assert np.linalg.eigvalsh(l2_gain_matrix(A, B, 0.0, cert.P, 0.0, cert.gamma, C)).max() < 0


def test_scaled_identity_has_the_analytic_gain_and_sector_ordering():
    # dz = -a z + phi + u, y = z: the worst sector member is phi = kappa z, gain 1 / (a - kappa); both sector
    # forms give it; infeasible from kappa = a on.
    for sector in ("assumption1", "norm"):
        cert = l2_gain_lmi(-2.0 * np.eye(2), np.eye(2), 0.5, sector=sector)
        assert cert.feasible and cert.gamma == pytest.approx(1 / 1.5, rel=2e-4) and cert.gamma >= 1 / 1.5
        assert cert.lam > 0 and "kappa = 0.5" in cert.statement
    # Assumption 1's sector lies inside the norm ball ||phi|| <= kappa ||z||: its gain cannot be larger
    A, B, _ = random_stable(4)
    inner, outer = l2_gain_lmi(A, B, 0.3), l2_gain_lmi(A, B, 0.3, sector="norm")
    assert inner.gamma <= outer.gamma * (1 + 1e-3)
    # phi = 0 and phi = kappa z are in the sector: the gain is at least their H-infinity norms
    assert inner.gamma >= hinf_norm(A, B, np.eye(3))[0]
    assert inner.gamma >= hinf_norm(A + 0.3 * np.eye(3), B, np.eye(3))[0] * (1 - 1e-6)


# sector nonlinearities phi = kappa s(z) with s^T (z - s) >= 0 (Assumption 1's sector, hence ||phi|| <= kappa ||z||)
def _rotation(theta, n):
    R = np.eye(n)
    R[:2, :2] = [[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]
    return R


NONLINEARITIES = {
    "linear": lambda t, z: z,
    "zero": lambda t, z: 0.0 * z,
    "tanh": lambda t, z: np.tanh(z),
    "saturation": lambda t, z: np.clip(z, -0.3, 0.3),
    "state_gain": lambda t, z: (0.5 + 0.5 * np.sin(3.0 * z[:, :1])) * z,
    "rotation": lambda t, z: np.cos(np.pi / 4) * z @ _rotation(np.pi / 4, z.shape[1]).T,
    "rotating": lambda t, z: max(np.cos(0.7 * t), 0.0) * z @ _rotation(0.7 * t, z.shape[1]).T,
}


def _inputs(rng, m, omega, v):
    """Callables t -> (K, m): the worst-case sinusoid at the peak frequency (right singular vector v),
    sinusoids around it, a step, and random band-limited signals (sums of random sinusoids below 3 rad/s)."""
    amp, phase = np.abs(v), np.angle(v)
    freqs = rng.uniform(0.05, 3.0, size=(3, 8))
    phases = rng.uniform(0, 2 * np.pi, size=(3, 8, m))
    weights = rng.normal(size=(3, 8, m))
    step_dir = rng.normal(size=m)

    def u(t):
        rows = [amp * np.cos(omega * t + phase), amp * np.cos(0.8 * omega * t + phase)]
        rows.append(amp * np.cos(1.25 * omega * t + phase))
        rows.append(step_dir * (t >= 0))
        for k in range(3):
            rows.append((weights[k] * np.cos(freqs[k][:, None] * t + phases[k])).sum(0))
        return np.stack(rows)

    return u, 7


def _simulate(A, B, C, kappa, s, u, K, T, dt):
    """RK4 from z(0) = 0; returns the running ratio sqrt(int_0^t |y|^2) / sqrt(int_0^t |u|^2) at every step
    (trapezoid) for each of the K inputs, and the worst sector margin seen."""
    n = len(A)
    steps = int(round(T / dt))
    z = np.zeros((K, n))

    def f(t, z):
        return z @ A.T + kappa * s(t, z) + u(t) @ B.T

    y_prev, u_prev = z @ C.T, u(0.0)
    Iy, Iu = np.zeros(K), np.zeros(K)
    worst_ratio, worst_margin = np.zeros(K), np.inf
    for i in range(steps):
        t = i * dt
        k1 = f(t, z)
        k2 = f(t + dt / 2, z + dt / 2 * k1)
        k3 = f(t + dt / 2, z + dt / 2 * k2)
        k4 = f(t + dt, z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        phi = kappa * s(t + dt, z)
        if kappa > 0:
            worst_margin = min(worst_margin, float((phi * (z - phi / kappa)).sum(1).min()))
        y_new, u_new = z @ C.T, u(t + dt)
        Iy += dt / 2 * ((y_prev**2).sum(1) + (y_new**2).sum(1))
        Iu += dt / 2 * ((u_prev**2).sum(1) + (u_new**2).sum(1))
        y_prev, u_prev = y_new, u_new
        if i > 10:
            worst_ratio = np.maximum(worst_ratio, np.sqrt(Iy / Iu))
    return worst_ratio, np.sqrt(Iy / Iu), worst_margin


@pytest.mark.parametrize("seed", [1, 0])
def test_no_simulated_input_or_sector_nonlinearity_exceeds_the_certified_gain(seed):
    kappa = 0.2
    A, B, rng = random_stable(seed)
    C = np.eye(3)
    cert = l2_gain_lmi(A, B, kappa)
    assert cert.feasible, cert.message
    # the worst linear sector member phi = kappa z and its peak frequency / input direction
    A_lin = A + kappa * np.eye(3)
    hinf_lin, omega = hinf_norm(A_lin, B, C)
    _, _, vh = np.linalg.svd(C @ np.linalg.solve(1j * omega * np.eye(3) - A_lin, B))
    u, K = _inputs(rng, B.shape[1], omega, vh[0].conj())
    T = 40.0
    for name, s in NONLINEARITIES.items():
        running, final, margin = _simulate(A, B, C, kappa, s, u, K, T, dt=1e-2)
        assert margin >= -1e-12, f"{name} leaves the sector"
        assert running.max() <= cert.gamma * (1 + 1e-6), (name, running.max(), cert.gamma)
        if name == "linear":
            # the certificate is not vacuous: the worst-case sinusoid (or step, omega = 0) comes close
            assert final.max() >= 0.8 * cert.gamma, (final, cert.gamma, hinf_lin)


def test_a_sector_that_destabilizes_is_infeasible():
    # A = -I: phi = kappa z is in the sector, so from kappa = 1 on a member makes the loop unstable
    cert = l2_gain_lmi(-np.eye(2), np.eye(2), 1.5)
    assert not cert.feasible and cert.gamma is None and cert.P is None
    assert "infeasible" in cert.message and cert.statement
    A, B, _ = random_stable(2, margin=0.5)
    assert l2_gain_lmi(A, B, 0.1).feasible
    assert not l2_gain_lmi(A, B, 5.0).feasible
    # an unstable A: phi = 0 is in the sector, so no finite gain; refused before the SDP
    cert = l2_gain_lmi(np.eye(2), np.eye(2), 0.1)
    assert not cert.feasible and cert.status == "not_hurwitz" and "Hurwitz" in cert.message


def test_bad_arguments():
    with pytest.raises(ConfigError, match="kappa"):
        l2_gain_lmi(-np.eye(2), np.eye(2), -1.0)
    with pytest.raises(ConfigError, match="sector"):
        l2_gain_lmi(-np.eye(2), np.eye(2), 0.1, sector="circle")
    with pytest.raises(ConfigError, match="square"):
        l2_gain_lmi(np.ones((2, 3)), np.eye(2), 0.1)


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_shipped_csode_l2_gains_are_feasible_and_recheck(benchmark):
    from cert_mppi_ros.neural.io import artifact_paths
    from cert_mppi_ros.neural.models import default_model_path, load_model

    path = default_model_path("csode", benchmark)
    if not all(p.exists() for p in artifact_paths(path)):
        pytest.skip(f"shipped model csode_{benchmark} is absent ({path})")
    model = load_model(path, "csode")
    A = model.A.detach().double().numpy()
    B = model.B.detach().double().numpy()
    n = len(A)
    for channel, BB in (("disturbance w (B = I)", np.eye(n)), ("control u~ (B_theta)", B)):
        cert = l2_gain_lmi(A, BB, model.kappa)
        assert cert.feasible, (channel, cert.message)
        assert np.isfinite(cert.gamma) and cert.gamma > 0 and f"gamma = {cert.gamma:.6g}" in cert.statement
        lmi = l2_gain_matrix(A, BB, model.kappa, cert.P, cert.lam, cert.gamma)
        assert np.linalg.eigvalsh(lmi).max() < 0 and np.linalg.eigvalsh(cert.P).min() > 0
        print(f"csode_{benchmark} {channel}: L2 gain {cert.gamma:.4f}")
    omega = solve_omega(A, model.kappa)
    assert omega.gamma_nn == pytest.approx(l2_gain_lmi(A, np.eye(n), model.kappa).gamma, rel=1e-3)


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_the_monitors_check_reports_the_l2_gain_of_an_old_artifact(benchmark):
    """The shipped CSODE artifacts store gamma_nn = sqrt(cond P) (trained before it was the L2 gain): the
    monitor's check re-derives the L2 gain w -> z from the weights instead of publishing that number."""
    from cert_mppi_ros.certify.checks import CsodeCheck
    from cert_mppi_ros.neural.io import artifact_paths, default_model_path
    from cert_mppi_ros.neural.models import load_model

    path = default_model_path("csode", benchmark)
    if not all(p.exists() for p in artifact_paths(path)):
        pytest.skip(f"shipped model csode_{benchmark} is absent ({path})")
    stored = load_model(path, "csode").metadata["metrics"]["certificate"]["omega"]
    check = CsodeCheck(path)
    if "l2_gain" in stored:
        assert check.gamma == pytest.approx(stored["gamma_nn"])
    else:
        model = load_model(path, "csode")
        A = model.A.detach().double().numpy()
        assert check.gamma == pytest.approx(l2_gain_lmi(A, np.eye(len(A)), model.kappa).gamma, rel=1e-9)
        assert check.gamma > 1.2 * stored["gamma_nn"]  # 1.81 / 1.70 vs the stored 1.000
