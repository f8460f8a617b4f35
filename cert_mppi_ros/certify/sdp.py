r"""The ISS SDP of eq. (7) with cvxpy: minimize gamma^2 subject to Psi_K < 0 (with a margin) and P > 0.

Two formulations of the same problem (the optimal values agree; tests check it):

``primal``
    variables ``P`` (N(N+1)/2 of them) and ``g = gamma^2``; constraints ``Psi(P, g) <= 0`` (with the margin
    below) and ``P >= eps I``. Its cost grows like N^6: fine for N <= ~25.
``reduced-dual``
    the Lagrange dual, ``max tr(Z_11)`` over ``Z = [[Z_11, Z_12], [Z_12^T, Z_22]] >= 0`` with
    ``tr Z_22 = 1`` and ``Z_11 = [A E] Z [A E]^T`` (the stationary covariance of ``z+ = A z + E w`` with
    ``E||w||^2 = 1``). When A is Schur stable that Stein equation is solved for ``Z_11`` as a linear map of
    ``(Z_12, Z_22)`` (the technique of Vandenberghe, Balakrishnan et al. for KYP SDPs), leaving
    ``N p + p(p+1)/2`` variables instead of ``N(N+1)/2``: 143 instead of 2485 at N = 70, p = 2. The
    primal ``P`` is recovered from the multiplier ``Y = -Psi`` of the (margin-free) PSD constraint through the
    Stein equation ``P - A^T P A = Y_11 + I``.

``auto`` picks the formulation with fewer variables.

Strictness margin ``eps`` (default 1e-7, relative): the SDP enforces

.. math:: \Psi_K(P, \gamma) \preceq -\varepsilon\, \mathrm{diag}(P + I,\ \gamma^2 I),

i.e. the decrease ``V(z+) <= (1 - eps) V(z) - (1 + eps)||z||^2 + (1 - eps) gamma^2 ||w||^2``. It is solved
as the margin-free problem for ``(A, E) / sqrt(1 - eps)`` with output weight ``(1 + eps)/(1 - eps)``.
A relative margin is needed because P is large for slow modes (||P|| ~ 1/(1 - rho^2)): an absolute margin
of that size would drown in round-off of the numpy check. The price is a gamma slightly above the exact
gamma*: the relative difference recorded in a certificate is of order ``eps / (1 - rho)``.

The problem is also scaled by an input scale ``s`` (``E -> E / s``, the largest sigma_max of the transfer
function at 0, pi and A's eigen-angles) so the solver sees gamma ~ 1; P is unchanged by this scaling.
A Schur-unstable A is infeasible for every gamma (``P - A^T P A >= I`` with ``P > 0`` forces
``rho(A) < 1``); ``auto`` then reports it without a solve unless the primal is small enough to let the
solver prove it.

The default solver is CVXOPT (an interior-point method whose cost is dominated by the number of
variables, which the reduced dual makes small); Clarabel and SCS also work.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from ..core.errors import ConfigError
from .hinf import sigma_max
from .lmi import check_system

FORMULATIONS = ("auto", "primal", "reduced-dual")
DEFAULT_MARGIN = 1e-7
_AUTO_PRIMAL_LIMIT = 600  # primal variables up to which an unstable A is sent to the solver


def default_solver() -> str:
    """CVXOPT when installed (fastest here), else CLARABEL."""
    import cvxpy as cp

    return "CVXOPT" if "CVXOPT" in cp.installed_solvers() else "CLARABEL"


class SteinSolver:
    """Solves ``X - A X A^T = Q`` for many right-hand sides with one real Schur decomposition.

    Uses the Cayley transform ``A_c = (A + I)^{-1} (A - I)``, which turns the Stein equation into the
    Lyapunov equation ``A_c X + X A_c^T = -2 (A + I)^{-1} Q (A + I)^{-T}``, solved by LAPACK ``trsyl`` in
    the Schur basis. Requires that -1 is not an eigenvalue of A (true when A is Schur stable).
    """

    def __init__(self, A: np.ndarray) -> None:
        n = A.shape[0]
        lu = sla.lu_factor(A + np.eye(n))
        self._ainv = sla.lu_solve(lu, np.eye(n))  # (A + I)^{-1}
        ac = self._ainv @ (A - np.eye(n))
        self._t, self._u = sla.schur(ac, output="real")
        (self._trsyl,) = sla.get_lapack_funcs(("trsyl",), (self._t,))

    def solve(self, Q: np.ndarray) -> np.ndarray:
        c = -2.0 * (self._u.T @ (self._ainv @ Q @ self._ainv.T) @ self._u)
        y, scale, info = self._trsyl(self._t, self._t, c, trana="N", tranb="T", isgn=1)
        if info < 0:
            raise ConfigError(f"SteinSolver: LAPACK trsyl rejected argument {-info}")
        return self._u @ (y / scale) @ self._u.T


@contextlib.contextmanager
def _fast_cvxopt_conversion() -> Iterator[None]:
    """cvxpy hands its constraint matrix to CVXOPT as triplets (``cvxopt.spmatrix(data, rows, cols)``),
    which took 1.8 s of a 3 s solve at N = 70 (741k non-zeros, a dense block); converting such a dense
    matrix through ``cvxopt.sparse(cvxopt.matrix(dense))`` takes 15 ms. For the duration of one solve,
    dense-ish matrices go that way (the same matrix reaches the same solver); the original function is
    restored afterwards."""
    import cvxopt
    import cvxpy.interface as intf
    import scipy.sparse as sp

    original = intf.sparse2cvxopt

    def convert(value: Any) -> Any:
        if sp.issparse(value):
            rows, cols = value.shape
            if rows * cols <= 20_000_000 and value.nnz >= 0.05 * rows * cols:
                return cvxopt.sparse(cvxopt.matrix(np.asarray(value.toarray(), dtype=np.float64)), tc="d")
        return original(value)

    intf.sparse2cvxopt = convert
    try:
        yield
    finally:
        intf.sparse2cvxopt = original


def _spectral_infeasible(margin: float, start: float, message: str) -> SdpResult:
    """The result for a system the spectral-radius test already rules out (no solver is called)."""
    return SdpResult(
        False,
        None,
        None,
        "infeasible",
        "none",
        "spectral test",
        margin,
        1.0,
        0,
        time.perf_counter() - start,
        0.0,
        message,
    )


@dataclass(frozen=True)
class SdpResult:
    """What the SDP returned: ``gamma`` = sqrt of the optimal value (None unless solved), ``P`` (N, N)."""

    feasible: bool
    gamma: float | None
    P: np.ndarray | None
    status: str
    solver: str
    formulation: str
    margin: float
    input_scale: float
    variables: int
    setup_time_s: float
    solve_time_s: float
    message: str = ""

    def to_dict(self) -> dict[str, object]:
        return {
            "feasible": self.feasible,
            "gamma": self.gamma,
            "status": self.status,
            "solver": self.solver,
            "formulation": self.formulation,
            "margin": self.margin,
            "input_scale": self.input_scale,
            "variables": self.variables,
            "setup_time_s": self.setup_time_s,
            "solve_time_s": self.solve_time_s,
            "message": self.message,
        }


def _input_scale(A: np.ndarray, E: np.ndarray) -> float:
    omegas = np.concatenate([[0.0, np.pi], np.abs(np.angle(np.linalg.eigvals(A)))])
    s = float(np.max(sigma_max(A, E, omegas)))
    return s if np.isfinite(s) and s > 0 else 1.0


def _primal(A: np.ndarray, E: np.ndarray, weight: float, p_floor: float) -> tuple[Any, Any, int]:
    """min g s.t. [A E]^T P [A E] - blkdiag(P, 0) + weight blkdiag(I, 0) - g blkdiag(0, I) <= 0, P >= p_floor I."""
    import cvxpy as cp

    n, p = E.shape
    nt = n + p
    rows = np.concatenate([A, E], 1)  # (n, nt), row i = r_i
    iu, ju = np.triu_indices(n)
    m = len(iu)
    # F_k = R^T S_k R - blkdiag(S_k, 0) for S_k = e_i e_j^T + e_j e_i^T (i < j) or e_i e_i^T
    outer = rows[iu][:, :, None] * rows[ju][:, None, :]
    f = outer + np.where((iu != ju)[:, None, None], np.swapaxes(outer, 1, 2), 0.0)
    f[np.arange(m), iu, ju] -= 1.0
    off = iu != ju
    f[np.arange(m)[off], ju[off], iu[off]] -= 1.0
    basis = np.zeros((m, n, n))
    basis[np.arange(m), iu, ju] = 1.0
    basis[np.arange(m), ju, iu] = 1.0
    fmat = np.concatenate([f.reshape(m, -1).T, np.zeros((nt * nt, 1))], 1)
    gdiag = np.zeros((nt, nt))
    gdiag[n:, n:] = -np.eye(p)
    fmat[:, -1] = gdiag.reshape(-1)
    f0 = np.zeros((nt, nt))
    f0[:n, :n] = weight * np.eye(n)
    x = cp.Variable(m + 1)
    psi = cp.reshape(fmat @ x + f0.reshape(-1), (nt, nt), order="C")
    pmat = cp.reshape(basis.reshape(m, -1).T @ x[:m], (n, n), order="C")
    cons = [-psi >> 0, pmat - p_floor * np.eye(n) >> 0]
    prob = cp.Problem(cp.Minimize(x[m]), cons)

    def extract() -> tuple[float, np.ndarray]:
        xv = np.asarray(x.value)
        P = np.zeros((n, n))
        P[iu, ju] = xv[:m]
        P[ju, iu] = xv[:m]
        return float(xv[m]), P

    return prob, extract, m + 1


def _reduced_dual(A: np.ndarray, E: np.ndarray, weight: float, p_floor: float) -> tuple[Any, Any, int]:
    """The dual of :func:`_primal` in (Z_12, Z_22); the P floor is implied by Schur stability."""
    import cvxpy as cp

    del p_floor

    n, p = E.shape
    nt = n + p
    stein = SteinSolver(A)
    mats = []
    for i in range(n):
        ai = A[:, i]
        for j in range(p):
            x: np.ndarray | cp.Variable = stein.solve(np.outer(ai, E[:, j]))
            mat = np.zeros((nt, nt))
            mat[:n, :n] = x + x.T
            mat[i, n + j] = mat[n + j, i] = 1.0
            mats.append(mat)
    for i in range(p):
        for j in range(i, p):
            z22 = np.zeros((p, p))
            z22[i, j] = z22[j, i] = 1.0
            mat = np.zeros((nt, nt))
            s = stein.solve(E @ z22 @ E.T)
            mat[:n, :n] = 0.5 * (s + s.T)
            mat[n:, n:] = z22
            mats.append(mat)
    basis = np.stack(mats)  # (k, nt, nt)
    k = len(mats)
    cost = weight * np.trace(basis[:, :n, :n], axis1=1, axis2=2)
    tr22 = np.trace(basis[:, n:, n:], axis1=1, axis2=2)
    x = cp.Variable(k)
    mx = cp.reshape(basis.reshape(k, -1).T @ x, (nt, nt), order="C")
    psd = mx >> 0
    prob = cp.Problem(cp.Maximize(cost @ x), [psd, tr22 @ x == 1])
    stein_t = SteinSolver(A.T)

    def extract() -> tuple[float, np.ndarray]:
        y = np.asarray(psd.dual_value)
        y = 0.5 * (y + y.T)
        P = stein_t.solve(y[:n, :n] + weight * np.eye(n))
        return float(prob.value), 0.5 * (P + P.T)

    return prob, extract, k


def solve_iss_sdp(
    A: np.ndarray,
    E: np.ndarray,
    margin: float = DEFAULT_MARGIN,
    solver: str | None = None,
    formulation: str = "auto",
    verbose: bool = False,
) -> SdpResult:
    """Minimize gamma^2 s.t. eq. (7) with margin ``eps`` (module docstring); returns an :class:`SdpResult`.

    Raises ShapeError/NonFiniteError for bad (A, E), ConfigError for a bad margin/solver/formulation.
    The returned P is the solver's, *not yet verified*: run :func:`~cert_mppi_ros.certify.lmi.verify_lmi`.
    """
    import cvxpy as cp

    A, E = check_system(A, E)
    if not (np.isfinite(margin) and 0 <= margin < 1):
        raise ConfigError(f"margin={margin!r} must be in [0, 1)")
    if formulation not in FORMULATIONS:
        raise ConfigError(f"formulation={formulation!r} is unknown; expected one of {FORMULATIONS}")
    solver = solver or default_solver()
    if solver not in cp.installed_solvers():
        raise ConfigError(f"solver={solver!r} is not installed; installed: {cp.installed_solvers()}")
    n, p = E.shape
    start = time.perf_counter()
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    primal_vars, dual_vars = n * (n + 1) // 2 + 1, n * p + p * (p + 1) // 2
    chosen = formulation
    if formulation == "auto":
        if rho >= 1.0:
            chosen = "primal" if primal_vars <= _AUTO_PRIMAL_LIMIT else "none"
        else:
            chosen = "primal" if primal_vars <= dual_vars else "reduced-dual"
    if chosen == "reduced-dual" and rho >= 1.0:
        raise ConfigError(f"the reduced dual needs a Schur-stable A; spectral radius is {rho:.6g}")
    if chosen == "none":
        return _spectral_infeasible(
            margin, start, f"spectral radius {rho:.6g} >= 1: no P > 0 satisfies A^T P A - P + I < 0"
        )
    # margin: solve the margin-free problem for A/sqrt(1-eps), E/sqrt(1-eps), output weight (1+eps)/(1-eps)
    shrink = 1.0 / np.sqrt(1.0 - margin)
    a_m, e_m, weight = A * shrink, E * shrink, (1.0 + margin) / (1.0 - margin)
    rho_m = rho * shrink
    if chosen == "reduced-dual" and rho_m >= 1.0:
        return _spectral_infeasible(
            margin,
            start,
            f"spectral radius {rho:.9g} >= sqrt(1 - margin): infeasible within the strictness margin",
        )
    scale = _input_scale(a_m, e_m) if rho_m < 1.0 else 1.0
    build = _primal if chosen == "primal" else _reduced_dual
    prob, extract, nvars = build(a_m, e_m / scale, weight, margin)
    setup = time.perf_counter() - start
    t0 = time.perf_counter()
    try:
        with _fast_cvxopt_conversion() if solver == "CVXOPT" else contextlib.nullcontext():
            prob.solve(solver=solver, verbose=verbose)
        status = str(prob.status)
    except cp.error.SolverError as exc:
        status = f"solver_error: {exc}"
    solve_time = time.perf_counter() - t0
    if status not in ("optimal", "optimal_inaccurate"):
        msg = f"spectral radius {rho:.6g}" + (" >= 1" if rho >= 1 else "")
        return SdpResult(
            False, None, None, status, solver, chosen, margin, scale, nvars, setup, solve_time, msg
        )
    g, P = extract()
    gamma = float(np.sqrt(max(g * (1.0 - margin), 0.0))) * scale / shrink
    return SdpResult(
        bool(np.isfinite(P).all()),
        gamma,
        P,
        status,
        solver,
        chosen,
        margin,
        scale,
        nvars,
        setup,
        solve_time,
        f"spectral radius {rho:.6g}",
    )
