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

and the paper's ``gamma_NN = ||P||_2^{1/2} / lambda_min(P)^{1/2} = sqrt(cond P)``, which is an overshoot
constant of ``V = z^T P z``, not an input-output gain: it is reported as ``overshoot_sqrt_cond_p``, and
``gamma_nn`` is now the true L2 gain from :func:`l2_gain_lmi` (below). Omega is homogeneous in (P, lambda),
so we fix the scale by ``P >= I`` and minimize ``t`` subject to ``P <= t I``, i.e. minimize the condition
number that the overshoot constant is the square root of. A first problem minimizes the largest eigenvalue ``s`` of Omega over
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

**L2 gain of the CSODE (S-procedure)**: :func:`l2_gain_lmi` certifies ``||y||_2 <= gamma ||u||_2`` from
``z(0) = 0`` for the Lur'e system ``dz = A z + phi + B u``, ``y = C z``, for every ``phi`` in the sector of
Assumption 1 (``phi^T (z - phi/kappa) >= 0``) or in the norm sector ``||phi|| <= kappa ||z||``; the
derivation is in its docstring. The CSODE certificate reports it for Theorem 1's disturbance channel
(``B = C = I``: ``gamma_nn``, ``gamma_l2``) and for the control channel (``B = B_theta``).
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
    """Result of :func:`solve_omega`. ``P`` is None when infeasible; ``slack`` is phase 1's max eigenvalue.

    ``overshoot_sqrt_cond_p = sqrt(cond P)`` is what the paper calls ``gamma_NN``: an overshoot constant of
    ``V = z^T P z`` (``||z(t)|| <= sqrt(cond P) ||z(0)||`` while ``V`` decreases), *not* an input-output gain.
    ``gamma_nn`` is now the true L2 gain of Theorem 1's disturbance channel, ``w -> z`` for
    ``dz = A z + Phi + w`` with any ``Phi`` in the sector of Assumption 1 (:func:`l2_gain_lmi` with
    ``B = C = I``; its whole result is ``l2_gain``). It does not depend on Omega: it is reported (not None)
    whenever its own LMI is feasible and re-verified, also when Omega is infeasible. Artifacts written before
    this change store ``gamma_nn = sqrt(cond P)`` (about 1.000 for the shipped CSODEs).
    """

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
    overshoot_sqrt_cond_p: float | None = None
    l2_gain: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["P"] = None if self.P is None else self.P.tolist()
        return out


def solve_omega(
    A: np.ndarray,
    kappa: float,
    solver: str = "CLARABEL",
    p_max: float = 1e6,
    margin: float = 1e-6,
    l2_gain: bool = True,
) -> OmegaCertificate:
    """Solve eq. (4) for ``A`` (r, r) and ``kappa`` > 0; see the module docstring.

    With ``l2_gain`` (default) the L2 gain ``w -> z`` of :func:`l2_gain_lmi` (``B = C = I``, sector of
    Assumption 1) is solved too and reported as ``gamma_nn`` (see :class:`OmegaCertificate`).

    Returns
    -------
    OmegaCertificate
        ``feasible`` only if the numpy re-check of ``lambda_max(Omega(P, lambda)) < 0`` and ``P > 0`` passes.
    """
    cert = _solve_omega(A, kappa, solver, p_max, margin)
    if not l2_gain:
        return cert
    from dataclasses import replace

    r = np.asarray(A).shape[0]
    l2 = l2_gain_lmi(
        A,
        np.eye(r),
        kappa,
        solver=solver,
        system="the CSODE latent dynamics dz = A_theta z + Phi_theta(z, xi) + w "
        "(w: Theorem 1's additive disturbance), output z",
        names=("Phi_theta", "w", "z"),
    )
    return replace(cert, gamma_nn=l2.gamma, l2_gain=l2.to_dict())


def _solve_omega(A, kappa, solver, p_max, margin) -> OmegaCertificate:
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
    assert lam.value is not None  # solved together with P, whose value is set
    P_val, lam_val = _sym(np.asarray(P.value)), float(lam.value)
    omega_eig = float(np.linalg.eigvalsh(omega_matrix(A, P_val, lam_val, kappa)).max())
    p_eig = np.linalg.eigvalsh(P_val)
    ok = omega_eig < 0 and p_eig.min() > 0 and lam_val > 0
    overshoot = float(np.sqrt(p_eig.max() / p_eig.min())) if p_eig.min() > 0 else None
    return OmegaCertificate(
        bool(ok),
        str(phase2.status),
        solver,
        float(kappa),
        slack,
        P_val,
        lam_val,
        None,
        omega_eig,
        "feasible (re-verified in numpy)" if ok else "solver returned a point that fails the numpy re-check",
        overshoot,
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


# --------------------------------------------------------------------------------------------------------------
# L2 gain of the CSODE as a Lur'e system (S-procedure LMI)
# --------------------------------------------------------------------------------------------------------------

SECTORS = ("assumption1", "norm")


def _l2_blocks(A, B, C, kappa, sector, P, lam, g2, cp=None):
    """The S-procedure LMI of :func:`l2_gain_lmi` in the stacked variable ``(z, phi, u)`` (``(z, u)`` when
    ``kappa == 0``); numpy when ``cp`` is None, a cvxpy expression otherwise."""
    n, m = B.shape
    eye = np.eye(n)
    bmat = np.block if cp is None else cp.bmat
    top = P @ A + A.T @ P + C.T @ C
    PB = P @ B
    if kappa == 0:
        return bmat([[top, PB], [PB.T, -g2 * np.eye(m)]])
    if sector == "assumption1":
        top, cross, mid = top, P + lam * eye, -2.0 * lam / kappa * eye
    else:
        top, cross, mid = top + lam * kappa**2 * eye, P, -lam * eye
    zero = np.zeros((n, m))
    return bmat([[top, cross, PB], [cross.T, mid, zero], [PB.T, zero.T, -g2 * np.eye(m)]])


def l2_gain_matrix(
    A: np.ndarray,
    B: np.ndarray,
    kappa: float,
    P: np.ndarray,
    lam: float,
    gamma: float,
    C: np.ndarray | None = None,
    sector: str = "assumption1",
) -> np.ndarray:
    """The (symmetric) S-procedure LMI matrix of :func:`l2_gain_lmi` at ``(P, lam, gamma)``, in numpy."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    C = np.eye(A.shape[0]) if C is None else np.asarray(C, dtype=float)
    return _sym(_l2_blocks(A, B, C, float(kappa), sector, _sym(np.asarray(P, float)), float(lam), gamma**2))


@dataclass(frozen=True)
class L2GainCertificate:
    """Result of :func:`l2_gain_lmi`: the certified L2 gain ``gamma`` (None when infeasible).

    ``lmi_max_eig`` is the largest eigenvalue of the LMI at the returned ``(P, lam, gamma)`` computed in numpy
    (``< 0`` certifies), ``p_min_eig`` the smallest eigenvalue of ``P``; ``gamma_optimal`` is the SDP's optimum
    (the infimum of certifiable gains), ``gamma`` the value re-solved with a strict margin and verified, at most
    ``(1 + rel_margin)`` times larger. ``statement`` is one sentence: which system, input, output and region.
    """

    feasible: bool
    status: str
    solver: str
    kappa: float
    sector: str
    gamma: float | None = None
    gamma_optimal: float | None = None
    P: np.ndarray | None = None
    lam: float | None = None
    lmi_max_eig: float | None = None
    p_min_eig: float | None = None
    message: str = ""
    statement: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["P"] = None if self.P is None else self.P.tolist()
        return out


def l2_gain_lmi(
    A: np.ndarray,
    B: np.ndarray,
    kappa: float,
    C: np.ndarray | None = None,
    solver: str = "CLARABEL",
    sector: str = "assumption1",
    rel_margin: float = 1e-4,
    gamma_max: float = 1e6,
    system: str = "dz = A z + phi + B u, y = C z",
    names: tuple[str, str, str] = ("phi", "u", "y"),
) -> L2GainCertificate:
    r"""Smallest L2 gain from ``u`` to ``y`` certified by the S-procedure for ``dz = A z + phi + B u``, ``y = C z``.

    The nonlinearity ``phi(t)`` may be any signal that satisfies the sector pointwise in time (for the CSODE,
    ``phi = Phi_theta(z, xi)`` for any ``xi(t)``, provided Assumption 1 holds for all ``(z, xi)``):

    * ``sector="assumption1"`` (the code's and the paper's form, ``csode.sector_margin``):
      ``phi^T (z - phi / kappa) >= 0``, i.e. ``sigma(z, phi) = 2 phi^T z - 2 phi^T phi / kappa >= 0``
      (which implies ``||phi|| <= kappa ||z||``, and is the ball of radius ``kappa ||z|| / 2`` about
      ``kappa z / 2``);
    * ``sector="norm"``: ``||phi|| <= kappa ||z||``, i.e. ``kappa^2 z^T z - phi^T phi >= 0``.

    ``kappa = 0`` means ``phi = 0``: the bounded-real lemma of ``(A, B, C)``.

    **Derivation.** Let ``V = z^T P z`` with ``P > 0``. Along solutions, with ``xi = (z, phi, u)``,

    .. math::

        \dot V + y^T y - \gamma^2 u^T u = z^T (A^T P + P A + C^T C) z + 2 z^T P \phi + 2 z^T P B u
        - \gamma^2 u^T u .

    If for some ``lam >= 0`` this plus ``lam`` times the sector function is ``<= 0`` for *every*
    ``(z, phi, u)``, then ``dV/dt + y^T y - gamma^2 u^T u <= -lam * (sector function) <= 0`` on every
    trajectory whose ``phi`` is in the sector (S-procedure; lossless for one quadratic constraint). That is
    the LMI, for ``sector="assumption1"`` (adding ``lam * sigma``):

    .. math::

        \begin{bmatrix} A^T P + P A + C^T C & P + \lambda I & P B \\
        P + \lambda I & -2 \lambda \kappa^{-1} I & 0 \\ B^T P & 0 & -\gamma^2 I \end{bmatrix} \preceq 0,

    and for ``sector="norm"`` (adding ``lam (kappa^2 z^T z - phi^T phi)``):
    ``[[A^T P + P A + C^T C + lam kappa^2 I, P, P B], [P, -lam I, 0], [B^T P, 0, -gamma^2 I]] <= 0``.
    Integrating from ``z(0) = 0`` over ``[0, T]``: ``V(T) + ||y||_{L2[0,T]}^2 <= gamma^2 ||u||_{L2[0,T]}^2``,
    so ``||y||_2 <= gamma ||u||_2`` for every input, every ``T`` and every sector nonlinearity; from
    ``z(0) = z0`` the bound gains the offset ``z0^T P z0``. The region is global (the sector is assumed for
    all ``z``). The certificate is for the whole sector class, so it may exceed the gain of one particular
    ``phi``; for ``phi = 0`` (always in the sector) it is at least the H-infinity norm of ``(A, B, C)``,
    hence ``A`` must be Hurwitz.

    **Solution.** cvxpy minimizes ``gamma^2`` subject to the LMI ``<= 0``, ``P >= 0``, ``lam >= 0``
    (optimum ``gamma_optimal``); then, at ``gamma = (1 + rel_margin) gamma_optimal`` (growing by 10x up to
    1e-2 if needed), a second problem maximizes ``t`` with the LMI ``<= -t I``, ``P >= t I``, and the returned
    ``(P, lam, gamma)`` is re-verified in numpy (largest LMI eigenvalue < 0, ``P > 0``). ``feasible`` is true
    only if that check passes. ``A`` not Hurwitz, a solver failure or ``gamma_optimal > gamma_max`` give
    ``feasible = False`` with the reason and ``gamma = None``.

    ``system`` and ``names`` (the nonlinearity, input and output as ``system`` spells them) only word the
    ``statement``.
    """
    import cvxpy as cp

    A = check_finite("A", check_shape("A", np.asarray(A, dtype=float), (None, None)))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ConfigError(f"A: expected a square matrix, got shape {A.shape}")
    B = np.asarray(B, dtype=float)
    B = check_finite("B", check_shape("B", B.reshape(n, 1) if B.ndim == 1 else B, (n, None)))
    C = np.eye(n) if C is None else check_finite("C", check_shape("C", np.asarray(C, dtype=float), (None, n)))
    if not (np.isfinite(kappa) and kappa >= 0):
        raise ConfigError(f"kappa={kappa!r} must be a finite number >= 0")
    if sector not in SECTORS:
        raise ConfigError(f"sector={sector!r}: expected one of {SECTORS}")
    kappa = float(kappa)
    nl, inp, outp = names
    form = f"{nl}^T (z - {nl}/kappa) >= 0" if sector == "assumption1" else f"||{nl}|| <= kappa ||z||"

    over = "(z, xi)" if "xi" in system else "z"
    where = (
        f"with {nl} = 0 (kappa = 0)"
        if kappa == 0
        else f"with any {nl} satisfying {form} (kappa = {kappa:g}) for all {over} (global) at every time"
    )

    def sentence(gamma: float | None) -> str:
        bound = "no finite gamma is certified such that" if gamma is None else f"with gamma = {gamma:.6g},"
        return (
            f"For {system}, from z(0) = 0 and {where}, {bound} ||{outp}||_L2[0,T] <= gamma ||{inp}||_L2[0,T] for every input "
            f"{inp} ({B.shape[1]} channel(s)) and every T >= 0 (output {outp}: {C.shape[0]} channel(s))."
        )

    statement = sentence(None)

    def fail(status: str, message: str, gamma_opt: float | None = None) -> L2GainCertificate:
        return L2GainCertificate(
            False,
            status,
            solver,
            kappa,
            sector,
            gamma_optimal=gamma_opt,
            message=message,
            statement=statement,
        )

    spectral = float(np.linalg.eigvals(A).real.max()) if n else -np.inf
    if not spectral < 0:
        return fail(
            "not_hurwitz",
            f"infeasible: A is not Hurwitz (max Re eig {spectral:.4g}) and phi = 0 is in the sector, "
            "so no finite L2 gain exists",
        )
    P = cp.Variable((n, n), symmetric=True)
    lam = cp.Variable(nonneg=True)
    g2 = cp.Variable(nonneg=True)
    size = n + (n if kappa > 0 else 0) + B.shape[1]
    lmi = _l2_blocks(A, B, C, kappa, sector, P, lam, g2, cp)
    lmi = 0.5 * (lmi + lmi.T)
    phase1 = cp.Problem(
        cp.Minimize(g2), [lmi << 0, P >> 0]
    )  # no bound on g2: a 1e12 bound upsets the scaling
    try:
        _solve(phase1, solver)
    except cp.SolverError as exc:
        return fail("solver_error", f"solver error: {exc}")
    if phase1.status not in ("optimal", "optimal_inaccurate") or g2.value is None:
        return fail(
            str(phase1.status),
            f"infeasible: no P >= 0, lam >= 0 satisfies the LMI for any gamma "
            f"(the sector with kappa = {kappa:g} admits a destabilizing phi)",
        )
    gamma_opt = float(np.sqrt(max(float(g2.value), 0.0)))
    if gamma_opt >= (1 - 1e-6) * gamma_max:
        return fail(
            str(phase1.status), f"infeasible: gamma reaches the bound gamma_max = {gamma_max:g}", gamma_opt
        )
    rho, last = rel_margin, "no strict solution found"
    while rho <= 1e-2 * (1 + 1e-9):
        gamma = (1.0 + rho) * max(gamma_opt, 1e-12)
        t = cp.Variable()
        lmi_g = _l2_blocks(A, B, C, kappa, sector, P, lam, gamma**2, cp)
        lmi_g = 0.5 * (lmi_g + lmi_g.T)
        phase2 = cp.Problem(cp.Maximize(t), [lmi_g << -t * np.eye(size), P >> t * np.eye(n), t <= 1.0])
        try:
            _solve(phase2, solver)
        except cp.SolverError as exc:
            last = f"solver error: {exc}"
            rho *= 10
            continue
        if P.value is not None:
            P_val = _sym(np.asarray(P.value))
            lam_val = 0.0 if kappa == 0 or lam.value is None else max(float(lam.value), 0.0)
            lmi_eig = float(
                np.linalg.eigvalsh(l2_gain_matrix(A, B, kappa, P_val, lam_val, gamma, C, sector)).max()
            )
            p_min = float(np.linalg.eigvalsh(P_val).min()) if n else np.inf
            if lmi_eig < 0 and p_min > 0:
                return L2GainCertificate(
                    True,
                    str(phase2.status),
                    solver,
                    kappa,
                    sector,
                    float(gamma),
                    gamma_opt,
                    P_val,
                    lam_val,
                    lmi_eig,
                    p_min,
                    f"feasible (re-verified in numpy at gamma = (1 + {rho:.0e}) gamma_optimal)",
                    sentence(float(gamma)),
                )
            last = f"the solver's point fails the numpy re-check (LMI max eig {lmi_eig:.3g}, P min eig {p_min:.3g})"
        else:
            last = f"phase 2 status {phase2.status}"
        rho *= 10
    return fail("recheck_failed", f"gamma_optimal = {gamma_opt:.6g} but {last}", gamma_opt)
