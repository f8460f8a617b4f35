r"""A certificate of eq. (7) without an SDP: the stabilizing solution of the bounded-real Riccati equation.

The SDP fallback of :func:`~cert_mppi_ros.certify.certificate.certify_system`: when the SDP solver fails,
reports a wrong status or returns a P that fails the numpy check, ``P`` is built here from ``gamma*``
(:func:`~cert_mppi_ros.certify.hinf.exact_gain`) and verified in numpy exactly like an SDP's P, so whether a
stable system is certified never depends on one solver's luck.

The equation. With ``R = gamma^2 I - E^T P E > 0``, Schur's complement of
:func:`~cert_mppi_ros.certify.lmi.iss_matrix` (weight ``w`` on the ``I`` of the (1,1) block, the SDP's output
weight convention of :mod:`cert_mppi_ros.certify.sdp`)

.. math::
   \Psi_w = \begin{bmatrix} A^T P A - P + w I & A^T P E \\ E^T P A & E^T P E - \gamma^2 I \end{bmatrix}
   \preceq 0 \iff A^T P A - P + w I + A^T P E R^{-1} E^T P A \preceq 0,

and the discrete bounded-real lemma says: for Schur-stable A, ``gamma > gamma_w* = sqrt(w) ||(zI - A)^{-1}
E||_inf`` iff the equality

.. math:: P = A^T P A + w I + A^T P E\, (\gamma^2 I - E^T P E)^{-1} E^T P A

has a stabilizing solution ``P > 0`` (``R > 0``, ``A + E R^{-1} E^T P A`` Schur stable). It is the DARE
``A^T X A - X - A^T X B (R_d + B^T X B)^{-1} B^T X A + Q = 0`` of :func:`scipy.linalg.solve_discrete_are`
(the extended symplectic pencil of van Dooren, with QZ) with ``B = E``, ``Q = w I`` and the *indefinite*
``R_d = -gamma^2 I``; :func:`bounded_real_storage` calls it and checks the solution (finite, ``P > 0``,
``R > 0``, closed loop Schur stable, residual), since scipy does not check these for an indefinite R_d.

Strictness. At the Riccati equality ``Psi_w`` is singular (nullity N: ``[v; R^{-1} E^T P A v]`` for every v),
and raising gamma alone does not cure it (directions with ``E^T P A v = 0`` keep a zero eigenvalue). The
perturbation is the SDP's own relative margin ``delta`` (module :mod:`~cert_mppi_ros.certify.sdp`): the
Riccati equation is solved for ``(A, E) / sqrt(1 - delta)`` with weight ``(1 + delta) / (1 - delta)``, i.e.
``I -> (1 + delta) I``, ``P -> (1 - delta) P`` and ``gamma^2 -> (1 - delta) gamma^2`` in Psi, so its P satisfies

.. math:: \Psi_K(P, \gamma) = -\delta\, \mathrm{diag}(P + I, \gamma^2 I) + (\text{a singular } \preceq 0\text{ term})
   \preceq -\delta\, \mathrm{diag}(P + I, \gamma^2 I),

strict by ``delta`` (the gamma-normalized matrix that :func:`~cert_mppi_ros.certify.lmi.verify_lmi` checks
has its largest eigenvalue at most ``-delta``). ``delta = max(margin, DEFAULT_MARGIN)`` (the SDP's margin, with
a floor so that ``margin = 0`` still gives a strict LMI). The perturbed system's optimum
``gamma_delta* = sqrt(w) ||G_delta||_inf`` exceeds gamma* by ``O(delta / (1 - rho))``, which is why
:func:`riccati_certificate_p` tries ``gamma = (1 + eps) gamma*`` over an increasing schedule of ``eps`` and
keeps the first P that passes ``verify_lmi(P, A, E, gamma)`` (the check an SDP P gets).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla

from ..core.errors import ConfigError
from .hinf import exact_gain
from .lmi import LmiCheck, check_system, iss_matrix, verify_lmi
from .sdp import DEFAULT_MARGIN

EPS_SCHEDULE = (1e-6, 3e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2)  # gamma = (1 + eps) gamma*, in order
RESIDUAL_RTOL = 1e-6  # largest accepted ||Riccati residual||_2 / (||P||_2 + weight)
METHOD = "bounded-real Riccati (scipy.linalg.solve_discrete_are, indefinite R = -gamma^2 I)"


def _spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def bounded_real_storage(
    A: np.ndarray, E: np.ndarray, gamma: float, weight: float = 1.0, gamma_star: float | None = None
) -> np.ndarray:
    """The stabilizing solution P (N, N) of ``P = A^T P A + w I + A^T P E (gamma^2 I - E^T P E)^{-1} E^T P A``.

    Parameters
    ----------
    A : (N, N) Schur stable; E : (N, p); gamma : the level, must exceed ``gamma_w*``; weight : ``w > 0``, the
        coefficient of I in the (1,1) block of Psi (the SDP's output weight).
    gamma_star : ``gamma_w* = sqrt(w) ||(zI - A)^{-1} E||_inf`` if already known (else computed by
        :func:`~cert_mppi_ros.certify.hinf.exact_gain`).

    Returns
    -------
    P, symmetric positive definite, with ``gamma^2 I - E^T P E > 0`` and ``A + E R^{-1} E^T P A`` Schur
    stable. ``Psi_w(P, gamma)`` is then negative *semi*definite and singular (module docstring).

    Raises
    ------
    ShapeError/NonFiniteError for bad (A, E). ConfigError naming ``gamma`` or ``weight`` when not positive
    and finite, ``A`` when it is not Schur stable, ``gamma`` when ``gamma <= gamma_w*`` (no stabilizing
    solution exists) or when the solve fails or its solution fails a check (gamma too close to gamma_w* for
    double precision).
    """
    A, E = check_system(A, E)
    try:
        gamma, weight = float(gamma), float(weight)
    except (TypeError, ValueError):
        raise ConfigError(f"gamma={gamma!r} and weight={weight!r} must be numbers") from None
    if not (np.isfinite(gamma) and gamma > 0):
        raise ConfigError(f"gamma={gamma!r} must be positive and finite")
    if not (np.isfinite(weight) and weight > 0):
        raise ConfigError(f"weight={weight!r} must be positive and finite")
    n, p = E.shape
    rho = _spectral_radius(A)
    if rho >= 1.0:
        raise ConfigError(
            f"A: spectral radius {rho:.9g} >= 1 (not Schur stable): the bounded-real Riccati equation has no "
            "stabilizing solution for any gamma"
        )
    if gamma_star is None:
        gamma_star = float(np.sqrt(weight) * exact_gain(A, E).gamma)
    if gamma <= gamma_star:
        raise ConfigError(
            f"gamma={gamma:.12g} <= gamma*={gamma_star:.12g} (sqrt(weight) times the H-infinity norm of "
            "(zI - A)^{-1} E): no stabilizing solution of the bounded-real Riccati equation exists"
        )
    where = f"gamma={gamma:.12g} (gamma*={gamma_star:.12g}" + (
        f", gamma/gamma* - 1 = {gamma / gamma_star - 1:.3g})" if gamma_star > 0 else ")"
    )
    try:
        P = sla.solve_discrete_are(A, E, weight * np.eye(n), -(gamma**2) * np.eye(p))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"{where}: scipy.linalg.solve_discrete_are failed ({exc})") from None
    P = 0.5 * (P + P.T)
    if not np.isfinite(P).all():
        raise ConfigError(f"{where}: the Riccati solution is not finite")
    eig_p = np.linalg.eigvalsh(P)
    r = gamma**2 * np.eye(p) - E.T @ P @ E
    r = 0.5 * (r + r.T)
    eig_r = np.linalg.eigvalsh(r)
    if eig_p[0] <= 0 or eig_r[0] <= 1e-12 * gamma**2:
        raise ConfigError(
            f"{where}: the Riccati solution is not the stabilizing one (min eig P = {eig_p[0]:.3g}, "
            f"min eig (gamma^2 I - E^T P E) = {eig_r[0]:.3g})"
        )
    gain = np.linalg.solve(r, E.T @ P @ A)  # worst-case disturbance feedback w = gain z
    rho_cl = _spectral_radius(A + E @ gain)
    residual = A.T @ P @ A - P + weight * np.eye(n) + (A.T @ P @ E) @ gain
    rel = float(np.linalg.norm(residual, 2) / (eig_p[-1] + weight))
    if rho_cl >= 1.0 or rel > RESIDUAL_RTOL:
        raise ConfigError(
            f"{where}: the Riccati solution fails its check (closed-loop spectral radius {rho_cl:.9g}, relative "
            f"residual {rel:.3g})"
        )
    return P


@dataclass(frozen=True)
class RiccatiCertificate:
    """What :func:`riccati_certificate_p` found: ``P`` certified at ``gamma = (1 + eps) gamma*`` by ``check``
    (:func:`~cert_mppi_ros.certify.lmi.verify_lmi`, the same check as an SDP's P), solved with strictness
    ``delta``; ``achieved_margin`` is the largest m with ``Psi_K <= -m diag(P + I, gamma^2 I)`` (numpy);
    ``attempts`` lists every eps tried and its outcome."""

    P: np.ndarray
    gamma: float
    gamma_star: float
    eps: float
    delta: float
    achieved_margin: float
    check: LmiCheck
    attempts: list[dict[str, Any]] = field(default_factory=list)
    time_s: float = 0.0
    method: str = METHOD

    @property
    def relative_difference(self) -> float:
        return self.gamma / self.gamma_star - 1.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "gamma": self.gamma,
            "gamma_star": self.gamma_star,
            "relative_difference": self.relative_difference,
            "eps": self.eps,
            "delta": self.delta,
            "achieved_margin": self.achieved_margin,
            "check": self.check.to_dict(),
            "attempts": self.attempts,
            "time_s": self.time_s,
        }


def relative_margin(P: np.ndarray, A: np.ndarray, E: np.ndarray, gamma: float) -> float:
    """The largest m with ``Psi_K(P, gamma) <= -m diag(P + I, gamma^2 I)`` (negative if Psi is not < 0):
    ``-lambda_max(D^{-1/2} Psi D^{-1/2})``, ``D = diag(P + I, gamma^2 I)``. Needs ``P + I > 0``."""
    n, p = E.shape
    Ps = 0.5 * (P + P.T)
    low = np.linalg.cholesky(Ps + np.eye(n))  # D_11 = L L^T
    psi = iss_matrix(Ps, A, E, gamma)
    inv = np.zeros((n + p, n + p))
    inv[:n, :n] = np.linalg.inv(low)
    inv[n:, n:] = np.eye(p) / gamma
    scaled = inv @ psi @ inv.T
    return float(-np.linalg.eigvalsh(0.5 * (scaled + scaled.T))[-1])


def riccati_certificate_p(
    A: np.ndarray,
    E: np.ndarray,
    gamma_star: float | None = None,
    eps: float | Sequence[float] | None = None,
    margin: float = DEFAULT_MARGIN,
) -> RiccatiCertificate:
    """A numpy-verified certificate (P, gamma) of eq. (7) at ``gamma = (1 + eps) gamma*`` (module docstring).

    Parameters
    ----------
    A : (N, N) Schur stable; E : (N, p).
    gamma_star : exact_gain's gamma* of (A, E) (computed when None).
    eps : the relative increments of gamma to try, in order (a number or a sequence; default
        :data:`EPS_SCHEDULE`, 1e-6, 3e-6, ... 1e-2); the first whose P passes the numpy check is kept.
    margin : the SDP's relative strictness margin (in [0, 1)); the Riccati equation is solved with strictness
        ``delta = max(margin, DEFAULT_MARGIN)``.

    Raises
    ------
    ShapeError/NonFiniteError for bad (A, E); ConfigError naming ``A`` (not Schur stable, or not within the
    strictness: ``rho(A) >= sqrt(1 - delta)``), ``gamma_star`` (not positive and finite), ``margin``, ``eps``,
    or, when no eps of the schedule gave a P that passes the check, ``eps`` with every attempt's outcome.
    """
    start = time.perf_counter()
    A, E = check_system(A, E)
    if not (np.isfinite(margin) and 0 <= margin < 1):
        raise ConfigError(f"margin={margin!r} must be in [0, 1)")
    schedule = EPS_SCHEDULE if eps is None else tuple(np.atleast_1d(np.asarray(eps, dtype=np.float64)))
    if len(schedule) == 0 or not all(np.isfinite(x) and x > 0 for x in schedule):
        raise ConfigError(f"eps={eps!r} must be positive finite numbers")
    rho = _spectral_radius(A)
    if rho >= 1.0:
        raise ConfigError(
            f"A: spectral radius {rho:.9g} >= 1 (not Schur stable): no P > 0 satisfies eq. (7) for any gamma"
        )
    if gamma_star is None:
        gamma_star = exact_gain(A, E).gamma
    gamma_star = float(gamma_star)
    if not (np.isfinite(gamma_star) and gamma_star > 0):
        raise ConfigError(f"gamma_star={gamma_star!r} must be positive and finite")
    delta = max(float(margin), DEFAULT_MARGIN)
    shrink = 1.0 / np.sqrt(1.0 - delta)
    a_d, e_d, weight = A * shrink, E * shrink, (1.0 + delta) / (1.0 - delta)
    if rho * shrink >= 1.0:
        raise ConfigError(
            f"A: spectral radius {rho:.12g} >= sqrt(1 - delta) with strictness delta={delta:g}: no P satisfies "
            "eq. (7) within the strictness margin"
        )
    gamma_d = float(np.sqrt(weight) * exact_gain(a_d, e_d).gamma)  # optimum of the perturbed problem
    attempts: list[dict[str, Any]] = []
    for e_rel in schedule:
        gamma = (1.0 + float(e_rel)) * gamma_star
        entry: dict[str, Any] = {"eps": float(e_rel), "gamma": gamma}
        attempts.append(entry)
        if gamma <= gamma_d:
            entry["outcome"] = f"below the strict problem's optimum {gamma_d:.12g}"
            continue
        try:
            P = bounded_real_storage(a_d, e_d, gamma, weight=weight, gamma_star=gamma_d)
        except ConfigError as exc:
            entry["outcome"] = f"riccati: {exc}"
            continue
        check = verify_lmi(P, A, E, gamma)
        entry["outcome"] = "verified" if check.ok else "numpy check failed"
        entry["max_eig_normalized"] = check.max_eig_normalized
        if check.ok:
            return RiccatiCertificate(
                P,
                gamma,
                gamma_star,
                float(e_rel),
                delta,
                relative_margin(P, A, E, gamma),
                check,
                attempts,
                time.perf_counter() - start,
            )
    raise ConfigError(
        f"eps={[float(x) for x in schedule]}: no gamma = (1 + eps) gamma* (gamma*={gamma_star:.12g}) gave a "
        f"Riccati P that passes the numpy check: "
        + "; ".join(f"eps={a['eps']:g}: {a['outcome']}" for a in attempts)
    )
