r"""LMI certificates of the neural ODEs: Omega of eq. (4) (CSODE ISS) and the ICODE contraction LMIs.

Each problem is built from arrays, solved with cvxpy (Clarabel by default), and the solution is re-verified
in numpy (eigenvalues of the LMI at the returned P); ``feasible`` is true only if that check passes. The
result records the solver, its status and the margins.

**Omega (eq. 4)**, exactly as printed in the paper, for ``A = A_theta`` (r, r), sector bound ``kappa``:

.. math::

    \Omega(P, \lambda) = \begin{bmatrix}
        \mathrm{He}(P A) + \lambda\kappa I + P & -\lambda I + P A^T \\
        -\lambda I + A P & -2\lambda\kappa^{-1} I \end{bmatrix} \prec 0,
    \qquad P = P^T \succ 0,\ \lambda > 0,

and ``gamma_NN = ||P||_2^{1/2} / lambda_min(P)^{1/2}``. Omega is homogeneous in (P, lambda), so we fix the scale
by ``P >= I`` and minimize ``t`` subject to ``P <= t I``, i.e. minimize the condition number that ``gamma_NN``
is the square root of. A first problem minimizes the largest eigenvalue ``s`` of Omega over
``I <= P <= p_max I`` and reports it when it is not negative (infeasible, by how much).

**Contraction of ICODE (eq. 5)**: ``dz = A(s) z + B0 u + g(z, s)`` with ``A(s) = A0 + sum_j s_j N_j`` affine
in the extrinsic features ``s`` in the box ``[-1, 1]^q`` and ``||dg/dz||_2 <= L``. A common ``P`` with

.. math::

    \mathrm{He}(P A(v)) + 2 c P + 2 L t I \preceq -\varepsilon I \quad \text{at every vertex } v,
    \qquad I \preceq P \preceq t I

proves that the model contracts at rate ``c`` in the metric ``P`` for every ``s`` in the box (``He(P A(s))`` is
affine in ``s``, so the vertices suffice, and ``He(P dg/dz) <= 2 ||P|| L I``). Bisection on ``c`` finds the
largest certified rate ``c*`` (the model is contracting iff ``c* > 0``); the certificate is then solved at
``c*/2`` for a well-conditioned ``P`` (overshoot ``sqrt(t)``).
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..core.arrays import check_finite, check_shape
from ..core.errors import ConfigError


def _solve(problem: Any, solver: str) -> None:
    """Solve quietly: an 'optimal_inaccurate' status is recorded and every solution is re-checked in numpy."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        problem.solve(solver=solver)


def omega_matrix(A: Any, P: Any, lam: Any, kappa: float) -> Any:
    """Omega of eq. (4) as a (2r, 2r) array for numpy or torch ``A``, ``P`` (r, r) and scalar ``lam``."""
    from ..core.arrays import namespace

    xp = namespace(A)
    r = A.shape[0]
    eye = xp.eye(r, dtype=A.dtype) if xp is np else xp.eye(r, dtype=A.dtype, device=A.device)
    top_left = P @ A + (P @ A).T + lam * kappa * eye + P
    top_right = -lam * eye + P @ A.T
    bottom = -2.0 * lam / kappa * eye
    if xp is np:
        return np.block([[top_left, top_right], [top_right.T, bottom]])
    return xp.cat([xp.cat([top_left, top_right], 1), xp.cat([top_right.T, bottom], 1)], 0)


def _sym(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + m.T)


@dataclass(frozen=True)
class OmegaCertificate:
    """Result of :func:`solve_omega`. ``P`` is None when infeasible; ``slack`` is phase 1's max eigenvalue."""

    feasible: bool
    status: str
    solver: str
    kappa: float
    slack: float
    P: np.ndarray | None = None
    lam: float | None = None
    gamma_nn: float | None = None
    omega_max_eig: float | None = None
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["P"] = None if self.P is None else self.P.tolist()
        return out


def solve_omega(
    A: np.ndarray, kappa: float, solver: str = "CLARABEL", p_max: float = 1e6, margin: float = 1e-6
) -> OmegaCertificate:
    """Solve eq. (4) for ``A`` (r, r) and ``kappa`` > 0; see the module docstring.

    Returns
    -------
    OmegaCertificate
        ``feasible`` only if the numpy re-check of ``lambda_max(Omega(P, lambda)) < 0`` and ``P > 0`` passes.
    """
    import cvxpy as cp

    A = check_finite("A", check_shape("A", np.asarray(A, dtype=float), (None, None)))
    r = A.shape[0]
    if A.shape != (r, r):
        raise ConfigError(f"A: expected a square matrix, got shape {A.shape}")
    if not (np.isfinite(kappa) and kappa > 0):
        raise ConfigError(f"kappa={kappa!r} must be a finite number > 0")
    eye = np.eye(r)
    P = cp.Variable((r, r), symmetric=True)
    lam = cp.Variable(nonneg=True)
    omega = cp.bmat(
        [
            [P @ A + A.T @ P + lam * kappa * eye + P, -lam * eye + P @ A.T],
            [-lam * eye + A @ P, -2.0 * lam / kappa * eye],
        ]
    )
    omega = 0.5 * (omega + omega.T)
    s = cp.Variable()
    phase1 = cp.Problem(
        cp.Minimize(s), [omega << s * np.eye(2 * r), P >> eye, P << p_max * eye, lam <= p_max]
    )
    try:
        _solve(phase1, solver)
    except cp.SolverError as exc:
        return OmegaCertificate(False, "solver_error", solver, float(kappa), float("nan"), message=str(exc))
    slack = float(s.value) if s.value is not None else float("nan")
    if phase1.status not in ("optimal", "optimal_inaccurate") or not slack < -margin:
        return OmegaCertificate(
            False,
            str(phase1.status),
            solver,
            float(kappa),
            slack,
            message=f"infeasible: min over I <= P <= {p_max:g} I of lambda_max(Omega) is {slack:.4g} (not < 0)",
        )
    t = cp.Variable()
    phase2 = cp.Problem(
        cp.Minimize(t),
        [omega << -margin * np.eye(2 * r), P >> eye, P << t * eye, t <= p_max, lam <= p_max],
    )
    try:
        _solve(phase2, solver)
    except cp.SolverError as exc:
        return OmegaCertificate(False, "solver_error", solver, float(kappa), slack, message=str(exc))
    if P.value is None:
        return OmegaCertificate(
            False, str(phase2.status), solver, float(kappa), slack, message="phase 2 failed"
        )
    P_val, lam_val = _sym(np.asarray(P.value)), float(lam.value)
    omega_eig = float(np.linalg.eigvalsh(omega_matrix(A, P_val, lam_val, kappa)).max())
    p_eig = np.linalg.eigvalsh(P_val)
    ok = omega_eig < 0 and p_eig.min() > 0 and lam_val > 0
    gamma = float(np.sqrt(p_eig.max() / p_eig.min())) if p_eig.min() > 0 else None
    return OmegaCertificate(
        bool(ok),
        str(phase2.status),
        solver,
        float(kappa),
        slack,
        P_val,
        lam_val,
        gamma,
        omega_eig,
        "feasible (re-verified in numpy)" if ok else "solver returned a point that fails the numpy re-check",
    )


def box_vertices(dim: int) -> np.ndarray:
    """The 2^dim vertices of [-1, 1]^dim, shape (2^dim, dim)."""
    return np.array(list(itertools.product((-1.0, 1.0), repeat=dim))).reshape(-1, dim)


@dataclass(frozen=True)
class ContractionCertificate:
    """Result of :func:`solve_contraction` (see the module docstring)."""

    contracting: bool
    status: str
    solver: str
    max_rate: float
    lipschitz: float
    vertices: int
    rate: float | None = None
    P: np.ndarray | None = None
    condition_number: float | None = None
    vertex_max_eig: list[float] = field(default_factory=list)
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["P"] = None if self.P is None else self.P.tolist()
        return out


def _contraction_problem(A0, N, lipschitz, rate, solver, t_max, margin):
    import cvxpy as cp

    r = A0.shape[0]
    eye = np.eye(r)
    P = cp.Variable((r, r), symmetric=True)
    t = cp.Variable()
    constraints = [P >> eye, P << t * eye, t <= t_max]
    for v in box_vertices(N.shape[0]):
        Av = A0 + np.tensordot(v, N, axes=1)
        lhs = P @ Av + Av.T @ P + 2.0 * rate * P + 2.0 * lipschitz * t * eye
        constraints.append(0.5 * (lhs + lhs.T) << -margin * eye)
    problem = cp.Problem(cp.Minimize(t), constraints)
    try:
        _solve(problem, solver)
    except cp.SolverError:
        return None, "solver_error"
    if problem.status not in ("optimal", "optimal_inaccurate") or P.value is None:
        return None, str(problem.status)
    return _sym(np.asarray(P.value)), str(problem.status)


def contraction_residuals(
    A0: np.ndarray, N: np.ndarray, lipschitz: float, rate: float, P: np.ndarray
) -> list[float]:
    """Largest eigenvalue of ``He(P A(v)) + 2 c P + 2 L ||P|| I`` at each vertex (all < 0 certifies)."""
    norm = float(np.linalg.eigvalsh(P).max())
    out = []
    for v in box_vertices(N.shape[0]):
        Av = A0 + np.tensordot(v, N, axes=1)
        m = P @ Av + Av.T @ P + 2.0 * rate * P + 2.0 * lipschitz * norm * np.eye(len(A0))
        out.append(float(np.linalg.eigvalsh(_sym(m)).max()))
    return out


def solve_contraction(
    A0: np.ndarray,
    N: np.ndarray,
    lipschitz: float,
    solver: str = "CLARABEL",
    t_max: float = 1e4,
    margin: float = 1e-6,
    tolerance: float = 1e-3,
) -> ContractionCertificate:
    """Largest contraction rate certified by a common P over the vertices of the xi box (ICODE, eq. 5).

    Parameters
    ----------
    A0 : (r, r) ; N : (q, r, r) interaction matrices ; lipschitz : bound L >= 0 on ||dg/dz||_2
    t_max : bound on the condition number of P ; tolerance : bisection tolerance on the rate [1/s]
    """
    A0 = check_finite("A0", np.asarray(A0, dtype=float))
    N = check_finite("N", np.asarray(N, dtype=float))
    r = A0.shape[0]
    if A0.shape != (r, r) or N.ndim != 3 or N.shape[1:] != (r, r):
        raise ConfigError(f"A0 {A0.shape} must be (r, r) and N {N.shape} must be (q, r, r) with r = {r}")
    if not (np.isfinite(lipschitz) and lipschitz >= 0):
        raise ConfigError(f"lipschitz={lipschitz!r} must be finite and >= 0")
    vertices = box_vertices(N.shape[0])
    # Upper bound: He(P A) + 2cP < 0 needs A + cI Hurwitz at every vertex. Lower bound: P = I works.
    hi = min(-float(np.linalg.eigvals(A0 + np.tensordot(v, N, axes=1)).real.max()) for v in vertices)
    lo = min(-float(np.linalg.eigvalsh(_sym(A0 + np.tensordot(v, N, axes=1))).max()) for v in vertices)
    lo -= lipschitz + 1e-3
    hi = max(hi, lo)
    P_lo, status = _contraction_problem(A0, N, lipschitz, lo, solver, t_max, margin)
    if P_lo is None:
        return ContractionCertificate(
            False,
            status,
            solver,
            float("nan"),
            float(lipschitz),
            len(vertices),
            message="no rate is feasible",
        )
    while hi - lo > tolerance * max(1.0, abs(lo)):
        mid = 0.5 * (lo + hi)
        P_mid, _ = _contraction_problem(A0, N, lipschitz, mid, solver, t_max, margin)
        if P_mid is None:
            hi = mid
        else:
            lo = mid
    max_rate = lo
    if max_rate <= 0:
        return ContractionCertificate(
            False,
            status,
            solver,
            float(max_rate),
            float(lipschitz),
            len(vertices),
            message=f"not contracting: the largest certified rate is {max_rate:.4g} 1/s (<= 0)",
        )
    rate = 0.5 * max_rate
    P, status = _contraction_problem(A0, N, lipschitz, rate, solver, t_max, margin)
    if P is None:
        return ContractionCertificate(
            False, status, solver, float(max_rate), float(lipschitz), len(vertices), message="re-solve failed"
        )
    residuals = contraction_residuals(A0, N, lipschitz, rate, P)
    eig = np.linalg.eigvalsh(P)
    ok = max(residuals) < 0 and eig.min() > 0
    return ContractionCertificate(
        bool(ok),
        status,
        solver,
        float(max_rate),
        float(lipschitz),
        len(vertices),
        float(rate),
        P,
        float(eig.max() / eig.min()),
        residuals,
        "contracting (re-verified in numpy)" if ok else "solver returned a P that fails the numpy re-check",
    )
