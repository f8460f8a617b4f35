r"""ISS of the invariant block of a pose-frame bilinear Koopman model, over the whole input box, in numpy.

A pose-frame model (:mod:`cert_mppi_ros.koopman.frame`) cannot be ISS as a whole: its relative position and
heading integrate (eigenvalues at 1), whatever the coordinates. What can be ISS, and what this certifies,
is its **invariant block**, the observables of the states that do not depend on the pose (the bicycle's
speed: ``z_I = [v/s, (v/s)^2, (v/s)^3]``), which the fit regresses on ``z_I`` and the inputs only
(:class:`~cert_mppi_ros.koopman.training.KoopmanFitter`), so that, exactly, in the model that runs,

.. math::  z_I^+ = A_I(q)\, z_I + G_I\, q,\qquad A_I(q) = A_{II} + \sum_k q_k K_{k,II},\quad
           G_I = [B_I\ E_I\ F_I],\quad q = [u;\ w;\ u \otimes w;\ u^3;\ u \otimes w^2].

On the box ``U x W`` (control limits x normalized extrinsic box ``[-1, 1]^p``) every ``|q_k|`` is at most
``qbar_k`` (the monomial of the bounds' moduli), so, entrywise and for every input in the box,
``|A_I(q)| <= M = |A_II| + sum_k qbar_k |K_k,II|`` and ``|G_I q| <= |G_I| qbar`` (triangle inequality: sound,
nothing sampled).

**The Lyapunov function** is a weighted max-norm ``V(z) = ||D z||_inf`` with ``D = diag(d) > 0``. With
``rho = ||D M D^{-1}||_inf < 1`` and ``b = ||D |G_I| qbar||_inf``, for EVERY input sequence in the box,

.. math::  \|D z_I(t)\|_\infty \le \rho^t \|D z_I(0)\|_\infty + \frac{1 - \rho^t}{1 - \rho}\, b,

an ISS estimate (exponential decay of the initial condition, a bounded effect of the input), and the
ultimate box ``|z_{I,i}| <= b / ((1 - rho) d_i)``. ``d`` is chosen by a cascade (the graded fit makes
``A_I`` lower triangular with an input-independent diagonal; a diagonal entry of ``M`` >= 1 makes the
certificate infeasible), and every number is re-derived from the model by :func:`verify_invariant_block`.

Why not the l2-gain LMI at the box's vertices: the speed's stability margin is its drag, ``1 - alpha =
c_d dt = 4e-4`` per step, against input couplings of ``~1e-2``; the LMI is then so ill-conditioned that
CLARABEL reports it infeasible and SCS returns "optimal_inaccurate" gains from 460 to 5677 depending on a
diagonal pre-scaling (measured on a bilinear model of this kind). The max-norm certificate needs no solver
(and the cubic input terms make ``A_I(q)`` non-affine, so vertices would not suffice anyway).

What it does NOT say: nothing about the pose block (positions and heading integrate: not ISS), nothing
about how accurate the model is (see the model's ``metadata['prediction']``), and nothing outside the box.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import ArtifactError, ConfigError
from ..koopman.model import KoopmanModel, input_features

FORMAT = "cert_mppi_ros.koopman_invariant_block_certificate/1"
SUBJECT = "invariant-block"
CONTRACTION_SHARE = 0.5  # each row keeps this share of its diagonal's margin 1 - alpha for the coupling
RELATIVE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class InvariantBlock:
    """The invariant block of a model: rows (lifted indices), their names, the entrywise worst case ``M``
    (n_I, n_I) of ``|A_I(q)|`` and ``|G_I| qbar`` (n_I,) over the input box, and the box itself."""

    rows: tuple[int, ...]
    names: tuple[str, ...]
    worst_matrix: np.ndarray
    worst_input: np.ndarray
    input_row_sums: np.ndarray
    input_bounds: np.ndarray
    control_box: tuple[tuple[float, float], ...]
    disturbance_box: tuple[tuple[float, float], ...]


def invariant_block(model: KoopmanModel) -> InvariantBlock:
    """Extract the block of ``model.metadata['invariant_features']`` (ConfigError if the model has none,
    or if a row of the block is coupled to an observable outside it: then the block is not a subsystem)."""
    rows = model.metadata.get("invariant_features")
    if not model.frame.is_pose or not rows:
        raise ConfigError(
            "the invariant-block certificate needs a pose-frame Koopman model with metadata "
            "'invariant_features' (cert-mppi train koopman --frame pose)"
        )
    rows = [int(r) for r in rows]
    if len(set(rows)) != len(rows) or any(not 0 <= r < model.lifted_dim for r in rows):
        raise ConfigError(f"invariant_features {rows} must be distinct lifted indices < {model.lifted_dim}")
    big, nq = model.lifted_dim, model.feature_dim if model.is_bilinear else 0
    others = [j for j in range(big) if j not in rows]
    blocks = [model.K[:, k * big : (k + 1) * big] for k in range(nq)]
    coupled = max(
        [np.abs(model.A[np.ix_(rows, others)]).max(initial=0.0)]
        + [np.abs(b[np.ix_(rows, others)]).max(initial=0.0) for b in blocks]
    )
    if coupled > 0.0:
        raise ConfigError(
            f"the invariant rows {rows} depend on observables outside the block (max |coefficient| "
            f"{coupled:.3g}): not a subsystem, nothing to certify"
        )
    low, high = model.control_low, model.control_high
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ConfigError("the invariant-block certificate needs finite control limits (the input box)")
    if model.disturbance_map.kind != "affine":
        raise ConfigError("the invariant-block certificate needs the affine (normalized) disturbance map")
    control_box = tuple((float(a), float(b)) for a, b in zip(low, high, strict=True))
    disturbance_box = tuple((-1.0, 1.0) for _ in range(model.disturbance_dim))
    u_bar = np.maximum(np.abs(low), np.abs(high))[None]
    w_bar = np.ones((1, model.disturbance_dim))
    q_bar = input_features(u_bar, w_bar)[0]  # every feature is a monomial: |q_k| <= q_bar_k on the box
    worst = np.abs(model.A[np.ix_(rows, rows)])
    for k in range(nq):
        worst = worst + q_bar[k] * np.abs(blocks[k][np.ix_(rows, rows)])
    gain = np.concatenate([model.B[rows], model.E[rows], model.F[rows]], 1)
    names = model.dictionary.feature_names()
    return InvariantBlock(
        rows=tuple(rows),
        names=tuple(names[r] for r in rows),
        worst_matrix=worst,
        worst_input=np.abs(gain) @ q_bar[: gain.shape[1]],
        input_row_sums=np.abs(gain).sum(1),
        input_bounds=q_bar,
        control_box=control_box,
        disturbance_box=disturbance_box,
    )


def cascade_weights(worst_matrix: np.ndarray, share: float = CONTRACTION_SHARE) -> np.ndarray | None:
    """Weights ``d`` (n,) with ``||D M D^{-1}||_inf < 1`` for a nonnegative lower-triangular ``M`` whose
    diagonal is < 1: row i gets ``d_i = share (1 - m_ii) / sum_{j<i} m_ij / d_j`` (capped at 1), so its
    off-diagonal row sum is ``share`` of its margin. None if ``M`` is not lower triangular or a diagonal
    entry is >= 1 (then no such cascade exists)."""
    worst = np.asarray(worst_matrix, dtype=np.float64)
    n = worst.shape[0]
    if np.abs(np.triu(worst, 1)).max(initial=0.0) > 0.0 or np.any(np.diag(worst) >= 1.0):
        return None
    d = np.ones(n)
    for i in range(1, n):
        coupling = float(np.sum(worst[i, :i] / d[:i]))
        d[i] = 1.0 if coupling == 0.0 else min(1.0, share * (1.0 - worst[i, i]) / coupling)
    return d


@dataclass(frozen=True)
class InvariantBlockCertificate:
    """What :func:`certify_invariant_block` proves (see the module docstring and ``statement``)."""

    feasible: bool
    statement: str
    system: dict[str, Any]
    inputs: dict[str, Any]
    outputs: dict[str, Any]
    region: dict[str, Any]
    weights: list[float] | None
    rho: float | None
    input_bound: float | None
    ultimate_bound: dict[str, float] | None
    gain_inf: float | None
    worst_diagonal: float
    message: str
    model_file: str | None = None
    model_sha256: str | None = None
    content_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "subject": SUBJECT, **asdict(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> InvariantBlockCertificate:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ArtifactError(f"invariant-block certificate: format={got!r}, expected {FORMAT!r}")
        names = set(cls.__dataclass_fields__)
        try:
            return cls(**{k: v for k, v in data.items() if k in names})
        except TypeError as exc:
            raise ArtifactError(f"invariant-block certificate: malformed ({exc})") from None


def certify_invariant_block(model: KoopmanModel) -> InvariantBlockCertificate:
    """Certify the invariant block of ``model`` (module docstring); infeasible (with the reason) when no
    cascade weights exist, e.g. a diagonal entry >= 1 (a wrong or unstable model)."""
    block = invariant_block(model)
    worst = block.worst_matrix
    scale = np.asarray(model.dictionary.scale)
    speed_index = [i for i in range(model.state_dim) if not _is_pose_index(model, i)]
    statement = (
        f"For the invariant block z_I = [{', '.join(block.names)}] of the pose-frame bilinear Koopman model "
        "(z_I+ = A_I(q) z_I + G_I q, q = [u, w, u (x) w, u^3, u (x) w^2], as the model evaluates it), every "
        f"input sequence with u in {[list(b) for b in block.control_box]} (the control limits) and w in "
        f"{[list(b) for b in block.disturbance_box]} (the normalized extrinsic box: "
        f"{model.disturbance_map.describe()}) and every initial z_I satisfy "
        "||D z_I(t)||_inf <= rho^t ||D z_I(0)||_inf + (1 - rho^t) / (1 - rho) * b (ISS in the max norm); "
        "ultimately |z_I,i| <= b / ((1 - rho) d_i). Nothing is claimed about the pose block (relative position "
        "and heading integrate) or about the model's accuracy."
    )
    common: dict[str, Any] = {
        "statement": statement,
        "system": {
            "model": "pose-frame bilinear Koopman predictor, invariant block",
            "rows": list(block.rows),
            "observables": list(block.names),
            "dim": len(block.rows),
            "worst_case_matrix": worst.tolist(),
        },
        "inputs": {
            "q": "[u, w, u (x) w, u^3, u (x) w^2]",
            "control_box": [list(b) for b in block.control_box],
            "disturbance_box": [list(b) for b in block.disturbance_box],
            "disturbance": model.disturbance_map.describe(),
            "q_bounds": block.input_bounds.tolist(),
        },
        "outputs": {"z_I": list(block.names), "norm": "weighted max norm ||D z_I||_inf"},
        "region": {"states": "all z_I (the block is linear in z_I for fixed q)", "inputs": "the box above"},
        "worst_diagonal": float(np.max(np.diag(worst))),
    }
    d = cascade_weights(worst)
    if d is None:
        reason = (
            f"a diagonal entry of the worst-case |A_I| is {np.max(np.diag(worst)):.6g} >= 1"
            if np.max(np.diag(worst)) >= 1.0
            else "A_I is not lower triangular (not a graded fit)"
        )
        return InvariantBlockCertificate(
            feasible=False,
            weights=None,
            rho=None,
            input_bound=None,
            ultimate_bound=None,
            gain_inf=None,
            message=f"infeasible: {reason}",
            **common,
        )
    rho = _weighted_inf_norm(worst, d)
    b = float(np.max(block.worst_input * d))
    g_norm = float(np.max(block.input_row_sums * d))  # ||D G_I||_inf: the gain of sup ||q||_inf
    ultimate = {name: float(b / ((1.0 - rho) * d[i])) for i, name in enumerate(block.names)}
    first = block.rows[0]
    speed = None
    if speed_index and model.dictionary.monomials[first][speed_index[0]] == 1:
        speed = ultimate[block.names[0]] * float(scale[speed_index[0]])
        ultimate[f"{model.dictionary.state_names[speed_index[0]]} [state units]"] = speed
    feasible = rho < 1.0
    message = (
        f"feasible: rho = {rho:.8g}, b = {b:.6g}"
        + (f"; ultimate bound on the speed {speed:.4g} m/s" if speed is not None else "")
        if feasible
        else f"infeasible: rho = {rho:.8g} >= 1"
    )
    return InvariantBlockCertificate(
        feasible=feasible,
        weights=d.tolist(),
        rho=rho,
        input_bound=b,
        ultimate_bound=ultimate,
        gain_inf=float(g_norm / ((1.0 - rho) * d.min())) if feasible else None,
        message=message,
        **common,
    )


def _is_pose_index(model: KoopmanModel, index: int) -> bool:
    frame = model.frame
    return index in (frame.x, frame.y, frame.heading)


def _weighted_inf_norm(matrix: np.ndarray, d: np.ndarray) -> float:
    return float(np.max(np.sum(np.abs(matrix) * d[:, None] / d[None, :], axis=1)))


def certificate_path(model_path: str | Path) -> Path:
    from .certificate import sidecar_path

    return sidecar_path(model_path, SUBJECT)


def write_invariant_certificate(
    cert: InvariantBlockCertificate, model_path: str | Path, path: str | Path | None = None
) -> Path:
    """Bind ``cert`` to the model file (name, sha256) and its content (sha256) and write it beside it."""
    from .certificate import write_bound_certificate

    return write_bound_certificate(cert, model_path, SUBJECT, path)


def load_invariant_certificate(path: str | Path, model_path: str | Path) -> InvariantBlockCertificate:
    """Read a certificate and check its content hash and that it is about ``model_path`` (ArtifactError)."""
    from .certificate import read_bound_json

    return InvariantBlockCertificate.from_dict(read_bound_json(path, model_path, "invariant-block"))


def verify_invariant_block(cert: InvariantBlockCertificate, model: KoopmanModel) -> tuple[bool, str]:
    """Re-derive the certificate from ``model`` and compare every number (1e-9 relative) and the statement;
    ``(ok, reason)``. An infeasible certificate never verifies."""
    if not cert.feasible:
        return False, f"the certificate is infeasible: {cert.message}"
    try:
        fresh = certify_invariant_block(model)
    except ConfigError as exc:
        return False, f"cannot re-derive: {exc}"
    if not fresh.feasible:
        return False, f"the model's invariant block is not certifiable: {fresh.message}"
    for name in ("rho", "input_bound", "gain_inf"):
        if _differs(getattr(cert, name), getattr(fresh, name)):
            return (
                False,
                f"{name} = {getattr(cert, name)!r} differs from the re-derived {getattr(fresh, name)!r}",
            )
    if len(cert.weights or []) != len(fresh.weights or []) or any(
        _differs(a, b) for a, b in zip(cert.weights or [], fresh.weights or [], strict=False)
    ):
        return False, "the weights D differ from the re-derived ones"
    if cert.statement != fresh.statement or cert.system != fresh.system or cert.inputs != fresh.inputs:
        return False, "the statement (system, inputs) differs from the one the model supports"
    return True, fresh.message


def _differs(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is not b
    a, b = float(a), float(b)
    if a == b:
        return False
    if not (math.isfinite(a) and math.isfinite(b)):
        return True
    return abs(a - b) > RELATIVE_TOLERANCE * max(abs(a), abs(b))
