r"""EDMD with inputs (paper eq. 6) from streamed sufficient statistics.

For snapshot pairs ``(z_k, u_k, w_k) -> z_{k+1}``, stack the regressors ``X_k = [z_k; u_k; w_k]`` (d,)
and targets ``Y_k = z_{k+1}`` (N,). The Tikhonov-regularized least-squares fit

.. math::  \Theta = \arg\min_\Theta \sum_k \|Y_k - \Theta^T X_k\|^2 + \lambda \bar g \|\Theta\|_F^2
           = (G + \lambda \bar g I)^{-1} H,\qquad [A\ B\ E] = \Theta^T,

needs only ``G = sum X X^T`` (d, d), ``H = sum X Y^T`` (d, N) and ``YY = sum Y Y^T`` (N, N), accumulated
chunk by chunk (:class:`Moments`), so memory is bounded by one chunk whatever the number of pairs. ``lambda``
is relative: ``g_bar = trace(G) / d`` makes it independent of the number of pairs and the feature scale.
Residuals of any fit follow from the same moments:
``sum r r^T = YY - H^T Theta - Theta^T H + Theta^T G Theta``. That difference cancels: residuals below
about ``sqrt(eps) * RMS(Y)`` (~1e-8 relative) are not resolved, which is far below any residual of a real fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla

from ..core.arrays import check_finite, check_shape
from ..core.errors import ConfigError, ShapeError

if TYPE_CHECKING:
    from typing import TypedDict

    class ResidualStats(TypedDict):
        """What :func:`residual_rms` returns."""

        per_feature: list[float]
        norm_rms: float
        relative: float


class Moments:
    """Running sums ``G = sum X X^T``, ``H = sum X Y^T``, ``YY = sum Y Y^T`` and the pair count (float64)."""

    def __init__(self, lifted_dim: int, control_dim: int, disturbance_dim: int) -> None:
        for name, v in (("lifted_dim", lifted_dim), ("control_dim", control_dim)):
            if int(v) < 1:
                raise ConfigError(f"Moments: {name}={v!r} must be >= 1")
        if int(disturbance_dim) < 0:
            raise ConfigError(f"Moments: disturbance_dim={disturbance_dim!r} must be >= 0")
        self.lifted_dim, self.control_dim, self.disturbance_dim = (
            int(lifted_dim),
            int(control_dim),
            int(disturbance_dim),
        )
        d = self.regressor_dim
        self.G = np.zeros((d, d))
        self.H = np.zeros((d, self.lifted_dim))
        self.YY = np.zeros((self.lifted_dim, self.lifted_dim))
        self.count = 0

    @property
    def regressor_dim(self) -> int:
        return self.lifted_dim + self.control_dim + self.disturbance_dim

    def add(self, z: np.ndarray, u: np.ndarray, w: np.ndarray, z_next: np.ndarray) -> None:
        """Add T pairs: z (T, N), u (T, m), w (T, p), z_next (T, N). Raises ShapeError / NonFiniteError."""
        t = z.shape[0] if getattr(z, "ndim", 0) == 2 else -1
        check_shape("Moments.add z", z, (t, self.lifted_dim))
        check_shape("Moments.add u", u, (t, self.control_dim))
        check_shape("Moments.add w", w, (t, self.disturbance_dim))
        check_shape("Moments.add z_next", z_next, (t, self.lifted_dim))
        x = np.concatenate([z, u, w], 1).astype(np.float64, copy=False)
        y = np.asarray(z_next, dtype=np.float64)
        check_finite("Moments.add regressors [z, u, w]", x)
        check_finite("Moments.add z_next", y)
        self.G += x.T @ x
        self.H += x.T @ y
        self.YY += y.T @ y
        self.count += t

    def subset(self, features: Sequence[int]) -> Moments:
        """Moments of the sub-dictionary made of lifted features ``features`` (inputs are kept)."""
        features = list(features)
        if any(not 0 <= f < self.lifted_dim for f in features) or len(set(features)) != len(features):
            raise ConfigError(f"Moments.subset: features must be distinct indices in [0, {self.lifted_dim})")
        out = Moments(len(features), self.control_dim, self.disturbance_dim)
        rows = features + list(range(self.lifted_dim, self.regressor_dim))
        out.G = self.G[np.ix_(rows, rows)].copy()
        out.H = self.H[np.ix_(rows, features)].copy()
        out.YY = self.YY[np.ix_(features, features)].copy()
        out.count = self.count
        return out


@dataclass(frozen=True)
class EdmdFit:
    """``z+ = A z + B u + E w``; A (N, N), B (N, m), E (N, p); ``regularization`` is the relative lambda."""

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    regularization: float

    @property
    def theta(self) -> np.ndarray:
        """(d, N) coefficient matrix ``[A B E]^T``."""
        return np.concatenate([self.A, self.B, self.E], 1).T


def fit_edmd(moments: Moments, regularization: float = 1e-8) -> EdmdFit:
    """Solve the regularized normal equations (module docstring) for ``[A B E]``.

    Raises
    ------
    ConfigError
        if there are fewer pairs than regressors with ``regularization == 0``, or lambda < 0.
    """
    if not (np.isfinite(regularization) and regularization >= 0):
        raise ConfigError(f"regularization={regularization!r} must be finite and >= 0")
    if moments.count == 0:
        raise ConfigError("fit_edmd: no snapshot pairs were accumulated")
    d, n = moments.regressor_dim, moments.lifted_dim
    g_bar = np.trace(moments.G) / d
    lhs = moments.G + regularization * g_bar * np.eye(d)
    try:
        factor = sla.cho_factor(lhs, check_finite=False)
        theta = sla.cho_solve(factor, moments.H, check_finite=False)
    except np.linalg.LinAlgError:
        raise ConfigError(
            f"fit_edmd: the regularized Gram matrix ({d}x{d}, {moments.count} pairs, lambda={regularization:g}) "
            "is singular; increase the regularization or the data"
        ) from None
    m, p = moments.control_dim, moments.disturbance_dim
    at = theta.T
    return EdmdFit(
        A=at[:, :n].copy(),
        B=at[:, n : n + m].copy(),
        E=at[:, n + m : n + m + p].copy(),
        regularization=float(regularization),
    )


def fit_edmd_structured(
    moments: Moments, regularization: float, blocks: Sequence[tuple[Sequence[int], Sequence[int]]]
) -> EdmdFit:
    """:func:`fit_edmd` with a sparsity structure: for each ``(rows, columns)`` of ``blocks`` the targets
    ``rows`` (lifted indices) are regressed on the regressor ``columns`` only (their other coefficients are
    zero); targets in no block on all regressors. The same relative Tikhonov lambda (``trace(G) / d`` of the
    full Gram matrix) is used throughout."""
    full = fit_edmd(moments, regularization)
    d, n = moments.regressor_dim, moments.lifted_dim
    g_bar = np.trace(moments.G) / d
    theta = full.theta.copy()
    for rows, columns in blocks:
        rows, columns = list(rows), list(columns)
        if any(not 0 <= r < n for r in rows) or any(not 0 <= c < d for c in columns) or not columns:
            raise ConfigError(
                f"fit_edmd_structured: rows must lie in [0, {n}) and (non-empty) columns in [0, {d})"
            )
        sub = moments.G[np.ix_(columns, columns)] + regularization * g_bar * np.eye(len(columns))
        try:
            coef = sla.cho_solve(sla.cho_factor(sub, check_finite=False), moments.H[np.ix_(columns, rows)])
        except np.linalg.LinAlgError:
            raise ConfigError(
                f"fit_edmd_structured: the regularized Gram matrix of {len(columns)} structured regressors "
                f"is singular (lambda={regularization:g}); increase the regularization or the data"
            ) from None
        theta[:, rows] = 0.0
        theta[np.ix_(columns, rows)] = coef
    at = theta.T
    m, p = moments.control_dim, moments.disturbance_dim
    return EdmdFit(
        A=at[:, :n].copy(),
        B=at[:, n : n + m].copy(),
        E=at[:, n + m : n + m + p].copy(),
        regularization=float(regularization),
    )


def residual_covariance(moments: Moments, fit: EdmdFit) -> np.ndarray:
    """``(1/T) sum r r^T`` (N, N) of the residuals ``r = Y - Theta^T X`` of ``fit`` on ``moments``' pairs."""
    theta = fit.theta
    if theta.shape != (moments.regressor_dim, moments.lifted_dim):
        raise ShapeError(
            f"residual_covariance: fit has theta {theta.shape}, moments expect "
            f"{(moments.regressor_dim, moments.lifted_dim)}"
        )
    th = moments.H.T @ theta
    cov = moments.YY - th - th.T + theta.T @ moments.G @ theta
    cov = 0.5 * (cov + cov.T) / max(moments.count, 1)
    return cov


def residual_rms(moments: Moments, fit: EdmdFit) -> ResidualStats:
    """Residual statistics: per lifted coordinate RMS, RMS of ||r|| and the relative residual
    ``||Y - Theta^T X||_F / ||Y||_F``."""
    cov = residual_covariance(moments, fit)
    diag = np.maximum(np.diag(cov), 0.0)
    total = float(np.sqrt(diag.sum()))
    target = float(np.sqrt(np.trace(moments.YY) / max(moments.count, 1)))
    return {
        "per_feature": np.sqrt(diag).tolist(),
        "norm_rms": total,
        "relative": total / target if target > 0 else float("nan"),
    }
