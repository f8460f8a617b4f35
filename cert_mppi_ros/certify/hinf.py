r"""Exact optimal ISS gain ``gamma*`` without an SDP: the H-infinity norm of ``G(zeta) = (zeta I - A)^{-1} E``.

By the discrete bounded-real lemma, the infimum of gamma over the LMI of eq. (7) equals
``||G||_inf = max_omega sigma_max((e^{j omega} I - A)^{-1} E)`` when ``A`` is Schur stable (and is infinite
otherwise). It is computed by the level-set iteration of Bruinsma & Steinbuch (1990) in its discrete form:

1. **Lower bound by frequency sweep**: ``sigma_max`` on a grid of frequencies plus the angles of A's
   eigenvalues (where lightly damped peaks sit), and 0 and pi.
2. **Symplectic-pencil test**: for a level gamma, ``sigma_max(G(e^{j omega})) = gamma`` exactly at the
   unit-circle generalized eigenvalues ``lambda = e^{j omega}`` of the pencil ``L - lambda M`` with
   ``L = [[A, E E^T / gamma^2], [0, I]]`` and ``M = [[I, 0], [I, A^T]]`` (the ``I`` in M is ``C^T C`` for
   the output ``z``). No unit-circle eigenvalue at ``gamma`` means ``gamma > ||G||_inf``.
3. **Iteration**: test ``gamma = (1 + 2 rtol) * lower``; if unit-circle eigenvalues exist, evaluate sigma_max
   at the midpoints between consecutive crossing frequencies, raise the lower bound to the largest value,
   repeat (quadratic convergence, typically 2-5 tests). Stops when no crossing remains (upper bound
   certified) or when the midpoints bring no improvement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ..core.errors import ConfigError
from .lmi import check_system


@dataclass(frozen=True)
class GainResult:
    """``gamma`` (the attained lower bound, within rtol of the true norm), the bracket ``[lower, upper]``
    (upper certified by the pencil test, or equal to the last tested level when ``stopped`` says
    'no improvement'), the peak frequency [rad/sample], the sweep's lower bound, and the tests made."""

    gamma: float
    lower: float
    upper: float
    peak_frequency: float
    sweep_lower_bound: float
    pencil_tests: int
    spectral_radius: float
    stable: bool
    stopped: str
    time_s: float
    method: str = "frequency-sweep lower bound + symplectic-pencil level-set iteration (Bruinsma-Steinbuch)"

    def to_dict(self) -> dict[str, float | int | bool | str | None]:
        def f(x: float) -> float | None:
            return None if not np.isfinite(x) else float(x)

        return {
            "gamma": f(self.gamma),
            "lower": f(self.lower),
            "upper": f(self.upper),
            "peak_frequency": f(self.peak_frequency),
            "sweep_lower_bound": f(self.sweep_lower_bound),
            "pencil_tests": self.pencil_tests,
            "spectral_radius": self.spectral_radius,
            "stable": self.stable,
            "stopped": self.stopped,
            "time_s": self.time_s,
            "method": self.method,
        }


def sigma_max(A: np.ndarray, E: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """``sigma_max((e^{j omega} I - A)^{-1} E)`` for each omega (K,) [rad/sample]; shape (K,)."""
    omegas = np.atleast_1d(np.asarray(omegas, dtype=np.float64))
    n = A.shape[0]
    lhs = np.exp(1j * omegas)[:, None, None] * np.eye(n) - A
    g = np.linalg.solve(lhs, np.broadcast_to(E.astype(complex), (len(omegas), *E.shape)))
    if g.shape[2] <= g.shape[1]:
        gram = np.conj(np.swapaxes(g, 1, 2)) @ g
    else:
        gram = g @ np.conj(np.swapaxes(g, 1, 2))
    return np.sqrt(np.maximum(np.linalg.eigvalsh(gram)[:, -1], 0.0))


def sweep_frequencies(A: np.ndarray, points: int = 48) -> np.ndarray:
    """Grid for the lower bound: ``points`` frequencies in [0, pi] (denser near 0), A's eigen-angles, pi."""
    grid = np.pi * np.linspace(0.0, 1.0, points) ** 2
    angles = np.abs(np.angle(np.linalg.eigvals(A)))
    return np.unique(np.concatenate([grid, angles, [0.0, np.pi]]))


def unit_circle_crossings(A: np.ndarray, E: np.ndarray, gamma: float, tol: float = 1e-6) -> np.ndarray:
    """Frequencies in [0, pi] where ``sigma_max(G) = gamma``: angles of the pencil's unit-circle eigenvalues."""
    n = A.shape[0]
    eye, zero = np.eye(n), np.zeros((n, n))
    lmat = np.block([[A, (E @ E.T) / gamma**2], [zero, eye]])
    mmat = np.block([[eye, zero], [eye, A.T]])
    alpha, beta = sla.eigvals(lmat, mmat, homogeneous_eigvals=True, check_finite=False)
    mag_a, mag_b = np.abs(alpha), np.abs(beta)
    on = np.abs(mag_a - mag_b) <= tol * np.maximum(mag_b, 1e-300)
    on &= mag_b > 0
    lam = alpha[on] / beta[on]
    return np.unique(np.round(np.abs(np.angle(lam)), 12))


def exact_gain(A: np.ndarray, E: np.ndarray, rtol: float = 1e-9, max_tests: int = 60) -> GainResult:
    """``gamma* = ||(zeta I - A)^{-1} E||_inf`` (module docstring). Returns ``gamma = inf`` and
    ``stable=False`` when the spectral radius of A is >= 1 (no P > 0 can satisfy eq. 7 then)."""
    start = time.perf_counter()
    A, E = check_system(A, E)
    if not (np.isfinite(rtol) and 0 < rtol < 1e-2):
        raise ConfigError(f"rtol={rtol!r} must be in (0, 1e-2)")
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if rho >= 1.0:
        inf = float("inf")
        return GainResult(
            inf, inf, inf, float("nan"), inf, 0, rho, False, "unstable", time.perf_counter() - start
        )
    omegas = sweep_frequencies(A)
    values = sigma_max(A, E, omegas)
    k = int(np.argmax(values))
    lower, peak = float(values[k]), float(omegas[k])
    sweep_lb = lower
    if lower == 0.0:
        return GainResult(0.0, 0.0, 0.0, 0.0, 0.0, 0, rho, True, "E = 0", time.perf_counter() - start)
    tests, stopped, upper = 0, "max tests", float("inf")
    while tests < max_tests:
        level = (1.0 + 2.0 * rtol) * lower
        crossings = unit_circle_crossings(A, E, level)
        tests += 1
        if len(crossings) == 0:
            upper, stopped = level, "no unit-circle eigenvalue"
            break
        points = np.unique(np.concatenate([[0.0], crossings, [np.pi]]))
        mids = 0.5 * (points[:-1] + points[1:])
        cand = np.concatenate([mids, crossings])
        vals = sigma_max(A, E, cand)
        j = int(np.argmax(vals))
        if vals[j] <= lower * (1.0 + rtol):
            upper, stopped = level, "no improvement"
            break
        lower, peak = float(vals[j]), float(cand[j])
    return GainResult(
        lower, lower, upper, peak, sweep_lb, tests, rho, True, stopped, time.perf_counter() - start
    )
