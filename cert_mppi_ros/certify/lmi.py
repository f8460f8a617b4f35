r"""The ISS LMI of the paper (eq. 7) and its numpy re-verification.

For ``z+ = A z + E w`` (the control enters linearly and does not change the gain), a matrix
``P = P^T > 0`` and ``gamma > 0`` with

.. math::
   \Psi = \begin{bmatrix} A^T P A - P + I & A^T P E \\ E^T P A & E^T P E - \gamma^2 I \end{bmatrix} \prec 0

give ``V(z+) - V(z) + ||z||^2 - gamma^2 ||w||^2 < 0`` for ``V = z^T P z``; summed from ``z_0 = 0`` this is
``||z||_{l2} <= gamma ||w||_{l2}``: the l2 gain from w to z itself (the ``+ I``) is at most gamma.

:func:`verify_lmi` is what the certificate monitor runs online: it builds Psi in numpy and returns its
largest eigenvalue and the smallest eigenvalue of P (well under a millisecond for N = 35).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.arrays import check_finite, check_shape
from ..core.errors import ConfigError, ShapeError


def check_system(A: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coerce ``A`` (N, N) and ``E`` (N, p) to float64 and check shapes and finiteness."""
    A = np.asarray(A, dtype=np.float64)
    E = np.asarray(E, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ShapeError(f"A: expected a square (N, N) matrix, got shape {A.shape}")
    if E.ndim == 1:
        E = E[:, None]
    check_shape("E", E, (A.shape[0], None))
    if E.shape[1] == 0:
        raise ShapeError(f"E: expected shape ({A.shape[0]}, p) with p >= 1, got {E.shape}")
    check_finite("A", A)
    check_finite("E", E)
    return A, E


def iss_matrix(P: np.ndarray, A: np.ndarray, E: np.ndarray, gamma: float) -> np.ndarray:
    """``Psi_K`` of eq. (7), shape (N + p, N + p)."""
    n = A.shape[0]
    pa, pe = P @ A, P @ E
    top = np.concatenate([A.T @ pa - P + np.eye(n), A.T @ pe], 1)
    bottom = np.concatenate([pe.T @ A, E.T @ pe - gamma**2 * np.eye(E.shape[1])], 1)
    psi = np.concatenate([top, bottom], 0)
    return 0.5 * (psi + psi.T)


@dataclass(frozen=True)
class LmiCheck:
    """Result of :func:`verify_lmi`.

    ``max_eig_psi`` is the largest eigenvalue of Psi_K (eq. 7) and ``min_eig_p`` the smallest of P.
    ``ok`` is decided on the congruent, gamma-normalized matrix ``diag(I, I/gamma) Psi_K diag(I, I/gamma)``
    (same inertia, but entries of size ||P|| rather than gamma^2): ``ok`` iff its largest eigenvalue
    ``max_eig_normalized < -tolerance`` and ``min_eig_p > tolerance_p`` (round-off bounds, see
    :func:`verify_lmi`).
    """

    ok: bool
    max_eig_psi: float
    min_eig_p: float
    max_eig_normalized: float
    tolerance: float

    def to_dict(self) -> dict[str, float | bool]:
        return {
            "ok": self.ok,
            "max_eig_psi": self.max_eig_psi,
            "min_eig_p": self.min_eig_p,
            "max_eig_normalized": self.max_eig_normalized,
            "tolerance": self.tolerance,
        }


def verify_lmi(
    P: np.ndarray, A: np.ndarray, E: np.ndarray, gamma: float, rtol: float | None = None
) -> LmiCheck:
    """Re-verify a certificate ``(P, gamma)`` for ``(A, E)`` in numpy (the certificate monitor's check).

    Parameters
    ----------
    P : (N, N) symmetric candidate (symmetrized before use); A : (N, N); E : (N, p); gamma : > 0.
    rtol : relative round-off allowance; default ``2 (N + p) eps``. The normalized matrix must clear zero by
        ``tolerance = rtol (1 + ||P||_2 (1 + ||A||_F^2 + ||E||_F^2 / gamma^2))``, a bound on the error of
        forming and diagonalizing it, and P by ``rtol ||P||_2``.

    Returns
    -------
    LmiCheck. Non-finite inputs or gamma <= 0 give ``ok=False`` (NaN eigenvalues for non-finite input)
    rather than an exception, so a monitor can report them.

    Raises
    ------
    ShapeError if the shapes disagree; ConfigError if gamma is not a number.
    """
    P = np.asarray(P, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    E = np.asarray(E, dtype=np.float64)
    n = A.shape[0] if A.ndim == 2 else -1
    check_shape("A", A, (n, n))
    check_shape("E", E, (n, None))
    check_shape("P", P, (n, n))
    try:
        gamma = float(gamma)
    except (TypeError, ValueError):
        raise ConfigError(f"gamma={gamma!r} must be a number") from None
    nan = float("nan")
    if not (np.isfinite(P).all() and np.isfinite(A).all() and np.isfinite(E).all() and np.isfinite(gamma)):
        return LmiCheck(False, nan, nan, nan, nan)
    p = E.shape[1]
    if rtol is None:
        rtol = 2.0 * (n + p) * np.finfo(float).eps
    Ps = 0.5 * (P + P.T)
    eig_p = np.linalg.eigvalsh(Ps)
    min_p, norm_p = float(eig_p[0]), float(np.abs(eig_p).max())
    if gamma <= 0:
        return LmiCheck(False, nan, min_p, nan, nan)
    psi = iss_matrix(Ps, A, E, gamma)
    max_psi = float(np.linalg.eigvalsh(psi)[-1])
    scaling = np.concatenate([np.ones(n), np.full(p, 1.0 / gamma)])
    max_norm = float(np.linalg.eigvalsh(psi * scaling[:, None] * scaling[None, :])[-1])
    tol = rtol * (1.0 + norm_p * (1.0 + float(np.sum(A * A)) + float(np.sum(E * E)) / gamma**2))
    ok = max_norm < -tol and min_p > rtol * norm_p
    return LmiCheck(bool(ok), max_psi, min_p, max_norm, float(tol))


def gain_of(P: np.ndarray, A: np.ndarray, E: np.ndarray) -> float:
    r"""The smallest gamma for which ``P`` makes ``Psi`` negative semidefinite (``inf`` if none).

    With ``Psi_11 = A^T P A - P + I < 0``, Schur's complement gives
    ``gamma^2 = lambda_max(E^T P E - E^T P A Psi_11^{-1} A^T P E)``.
    """
    P = 0.5 * (np.asarray(P, dtype=np.float64) + np.asarray(P, dtype=np.float64).T)
    n = A.shape[0]
    psi11 = A.T @ P @ A - P + np.eye(n)
    if not np.isfinite(psi11).all() or np.linalg.eigvalsh(psi11)[-1] >= 0:
        return float("inf")
    ape = A.T @ P @ E
    schur = E.T @ P @ E - ape.T @ np.linalg.solve(psi11, ape)
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (schur + schur.T))[-1], 0.0)))
