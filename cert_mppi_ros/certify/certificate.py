r"""ISS certificates of Koopman models: what they are about, how they are computed, stored and re-checked.

Subjects (``Certificate.subject``):

``model``
    the identified predictor itself, ``z+ = A z + B u + E w`` (paper eq. 7 on ``(A_K, E_K)``): gamma bounds
    the l2 gain from the disturbance w (see :mod:`cert_mppi_ros.koopman.disturbance`) to the lifted state.
    Meaningful for Duffing. A lifted bicycle model cannot pass: its positions and heading integrate
    (eigenvalues at 1), so it is not ISS in any coordinates that contain them.
``estimator``
    the error dynamics of the steady-state lifted Kalman filter,
    ``e+ = (I - K C) A e + [I - K C, -K] [r; v]`` (see :mod:`cert_mppi_ros.koopman.estimator`; by default
    the filter measures the lifted state ``g(y)``, so ``C = I`` and ``v = g(y) - g(x)``): gamma bounds the
    l2 gain from the model residual and measurement noise to the estimation error, i.e. the paper's third
    objective ("the map from w to the state error e = x - x_hat is ISS"). Meaningful for both
    benchmarks; the shipped bicycle certificate is of this kind. ``estimator['measurement']`` records
    which measurement the filter uses (certificates without the field are of the 'state' kind).

A certificate is computed by :func:`certify_model` (exact gamma* by the pencil method, the SDP, then a numpy
re-verification of the SDP's P), written as JSON beside the model by :func:`write_certificate` (with the
model file's sha256 and ``content_sha256``, a sha256 over the canonical JSON of everything else in the file)
and read back by :func:`load_certificate`, which refuses a certificate without that content hash, with one
that does not match its content (an edited number) or whose model hash does not match.
:func:`verify_certificate` is the monitor's online check of (P, gamma); :func:`derive_residual_bound`
re-derives every number of the residual bound from the loaded model (the gain, R, d_bar, the norms,
tr(P Sigma)) and checks gamma against the gain its P certifies, so nothing the monitor uses is taken
from the file unchecked.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.errors import ArtifactError, ConfigError
from ..core.files import atomic_write, sha256_file
from ..koopman.estimator import (
    MEASUREMENTS,
    ResidualBound,
    check_measurement,
    error_system,
    innovation_bound,
    measurement_matrix,
    measurement_model,
    steady_state_filter,
)
from ..koopman.model import KoopmanModel
from .hinf import exact_gain
from .lmi import LmiCheck, gain_of, verify_lmi
from .riccati import riccati_certificate_p
from .sdp import DEFAULT_MARGIN, solve_iss_sdp

if TYPE_CHECKING:
    from typing import TypedDict

    class _ModelHashes(TypedDict):
        """What :func:`_model_hashes` returns (Certificate fields of the same names)."""

        dictionary_sha256: str | None
        data_manifest_sha256: str | None
        data_content_hash: str | None


DERIVE_RTOL = 1e-6  # relative agreement of a stored residual-bound number with its re-derivation
GAMMA_RTOL = 1e-3  # gamma may exceed the gain its P certifies by this much (the SDP's margin is ~1e-7)

FORMAT = "cert_mppi_ros.koopman_certificate/1"
SUBJECTS = ("model", "estimator")
SUBJECT_TEXT = {
    "model": "Koopman predictor z+ = A z + B u + E w (eq. 7 on (A_K, E_K)); gain from w to z",
    "estimator": "steady-state lifted Kalman filter error e+ = (I-KC)A e + [I-KC, -K][r; v]; gain from "
    "(model residual r, measurement noise v) to estimation error e (C = I, v = g(y) - g(x) for the lifted "
    "measurement)",
}


def certificate_path(model_path: str | Path, subject: str) -> Path:
    """``MODEL.npz`` -> ``MODEL.<subject>.cert.json`` (beside the model)."""
    check_subject(subject)
    return sidecar_path(model_path, subject)


def sidecar_path(model_path: str | Path, subject: str) -> Path:
    """``MODEL.<ext>`` -> ``MODEL.<subject>.cert.json``: where every certificate kind lives, beside its model."""
    model_path = Path(model_path)
    return model_path.with_name(f"{model_path.stem}.{subject}.cert.json")


def check_subject(subject: str) -> str:
    if subject not in SUBJECTS:
        raise ConfigError(f"subject={subject!r} is unknown; expected one of {SUBJECTS}")
    return subject


@dataclass(frozen=True)
class SubjectSystem:
    """The linear system ``x+ = A x + E w`` a certificate is about, plus the estimator data when relevant:
    the filter's gain (N, M), measurement kind and matrix C (M, N), and, when the gain was designed here,
    the steady posterior covariance (N, N) and the measurement noise covariance R (M, M, scaled)."""

    A: np.ndarray
    E: np.ndarray
    gain: np.ndarray | None = None
    posterior_cov: np.ndarray | None = None
    measurement_cov: np.ndarray | None = None
    measurement: str | None = None
    measurement_matrix: np.ndarray | None = None


def subject_system(
    model: KoopmanModel, subject: str, gain: np.ndarray | None = None, measurement: str = "lifted"
) -> SubjectSystem:
    """``(A, E)`` of ``subject`` for ``model``. For 'estimator' the steady-state Kalman gain of the filter
    with this ``measurement`` ('lifted' or 'state') is designed from the model's Q and R, unless ``gain``
    (N, M) is given (as a stored certificate does; then nothing else is computed, so this is cheap)."""
    check_subject(subject)
    model.require_linear(f"the {subject!r} ISS certificate")
    if subject == "model":
        return SubjectSystem(model.A, model.E)
    c = measurement_matrix(model, check_measurement(measurement))
    if gain is None:
        meas = measurement_model(model, measurement)
        steady = steady_state_filter(model.A, c, model.Q, meas.R)
        a_e, e_e = error_system(model.A, c, steady.gain)
        return SubjectSystem(a_e, e_e, steady.gain, steady.posterior_cov, meas.R, measurement, c)
    gain = np.asarray(gain, dtype=np.float64)
    if gain.shape != (model.lifted_dim, c.shape[0]):
        raise ArtifactError(
            f"certificate estimator gain has shape {gain.shape}, the model's {measurement!r} measurement "
            f"needs {(model.lifted_dim, c.shape[0])}"
        )
    a_e, e_e = error_system(model.A, c, gain)
    return SubjectSystem(a_e, e_e, gain, None, None, measurement, c)


@dataclass(frozen=True)
class Certificate:
    """An ISS certificate (see the module docstring). ``gamma`` is the certified gain (None if infeasible);
    ``P`` the Lyapunov matrix; ``check`` the numpy re-verification at creation."""

    subject: str
    feasible: bool
    gamma: float | None
    P: np.ndarray | None
    check: dict[str, Any]
    exact: dict[str, Any]
    sdp: dict[str, Any]
    spectral_radius: float
    margin: float
    message: str
    system: dict[str, Any]
    estimator: dict[str, Any] | None = None
    residual_bound: dict[str, float] | None = None
    prediction: dict[str, Any] | None = None
    procedure: list[dict[str, Any]] | None = None
    model_file: str | None = None
    model_sha256: str | None = None
    dictionary_sha256: str | None = None
    data_manifest_sha256: str | None = None
    data_content_hash: str | None = None
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    created_by: str = ""
    content_sha256: str | None = None

    @property
    def gamma_exact(self) -> float | None:
        return self.exact.get("gamma")

    @property
    def relative_difference(self) -> float | None:
        """``(gamma_sdp - gamma_exact) / gamma_exact`` (None unless both exist)."""
        g_sdp, g_ex = self.sdp.get("gamma"), self.gamma_exact
        if g_sdp is None or g_ex is None or g_ex == 0:
            return None
        return (g_sdp - g_ex) / g_ex

    def residual(self) -> ResidualBound:
        """The innovation :class:`ResidualBound` of an estimator certificate."""
        if self.subject != "estimator" or self.residual_bound is None or not self.feasible:
            raise ConfigError(
                f"a residual bound needs a feasible 'estimator' certificate; this one is "
                f"subject={self.subject!r}, feasible={self.feasible}"
            )
        return ResidualBound(**self.residual_bound)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["P"] = None if self.P is None else np.asarray(self.P).tolist()
        out = {
            "format": FORMAT,
            "subject": self.subject,
            "subject_description": SUBJECT_TEXT[self.subject],
            "feasible": self.feasible,
            "gamma": self.gamma,
            "gamma_exact": self.gamma_exact,
            "gamma_exact_bracket": [self.exact.get("lower"), self.exact.get("upper")],
            "gamma_sweep_lower_bound": self.exact.get("sweep_lower_bound"),
            "gamma_sdp": self.sdp.get("gamma"),
            "relative_difference": self.relative_difference,
            "margins": {
                "lmi_strictness": self.margin,
                "max_eig_psi": self.check.get("max_eig_psi"),
                "min_eig_p": self.check.get("min_eig_p"),
                "verify_tolerance": self.check.get("tolerance"),
            },
            "solver": self.sdp.get("solver"),
            "solver_status": self.sdp.get("status"),
            "method": (
                f"{self.sdp['fallback']['method']} at gamma = (1 + {self.sdp['fallback']['eps']:g}) gamma*, "
                f"verified in numpy (fallback: SDP {self.sdp.get('formulation')}, cvxpy/{self.sdp.get('solver')} "
                f"status {self.sdp.get('status')})"
                if self.sdp.get("fallback")
                else f"SDP ({self.sdp.get('formulation')}, cvxpy/{self.sdp.get('solver')}) verified in numpy"
            )
            + f"; exact gamma* by {self.exact.get('method')}",
        }
        out.update({k: v for k, v in d.items() if k not in out})
        return out

    def to_json(self) -> str:
        return json.dumps(_sanitize(self.to_dict()), indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Certificate:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ArtifactError(f"certificate: format={got!r}, expected {FORMAT!r}")
        names = {f.name for f in cls.__dataclass_fields__.values()}
        try:
            kwargs = {k: data[k] for k in names if k in data}
            if kwargs.get("P") is not None:
                kwargs["P"] = np.asarray(kwargs["P"], dtype=np.float64)
            cert = cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise ArtifactError(f"certificate: malformed ({exc})") from None
        check_subject(cert.subject)
        if cert.estimator is not None and cert.estimator.get("measurement", "state") not in MEASUREMENTS:
            raise ArtifactError(
                f"certificate: estimator measurement={cert.estimator.get('measurement')!r}, expected one of "
                f"{MEASUREMENTS}"
            )
        if cert.feasible:
            n = cert.system.get("dim")
            if cert.P is None or cert.P.shape != (n, n) or not np.isfinite(cert.P).all():
                shape = None if cert.P is None else cert.P.shape
                raise ArtifactError(
                    f"certificate: feasible but P has shape {shape}, expected {(n, n)} finite"
                )
            if cert.gamma is None or not (np.isfinite(cert.gamma) and cert.gamma > 0):
                raise ArtifactError(f"certificate: feasible but gamma={cert.gamma!r}")
        return cert


def content_hash(data: dict[str, Any]) -> str:
    """sha256 (hex) of the canonical JSON (sorted keys, no whitespace) of a certificate's JSON dict
    without its ``content_sha256`` field."""
    import hashlib

    body = {k: v for k, v in data.items() if k != "content_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _sanitize(obj: Any) -> Any:
    """Non-finite floats -> None, numpy -> Python, recursively (certificates are strict JSON)."""
    if isinstance(obj, dict):
        return {k: _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_sanitize(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _sanitize(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def certify_system(
    A: np.ndarray,
    E: np.ndarray,
    margin: float = DEFAULT_MARGIN,
    solver: str | None = None,
    formulation: str = "auto",
) -> tuple[bool, float | None, np.ndarray | None, LmiCheck, dict, dict, str]:
    """Exact gamma*, SDP, numpy verification for one (A, E). Returns
    ``(feasible, gamma, P, check, exact_dict, sdp_dict, message)``.

    If the SDP's P fails the numpy check at the SDP's gamma but its (1,1) block is negative definite, the
    gamma certified by that P (:func:`~cert_mppi_ros.certify.lmi.gain_of`, times 1 + margin) is used and
    the message says so. If the solver fails (any status but optimal/optimal_inaccurate, a solver error, or
    a P that still fails the check) while exact_gain finds A Schur stable with a finite gamma* > 0, P is the
    bounded-real Riccati solution at ``gamma = (1 + eps) gamma*``
    (:func:`~cert_mppi_ros.certify.riccati.riccati_certificate_p`), verified in numpy like an SDP's P; the
    message says "bounded-real Riccati fallback" and ``sdp_dict['fallback']`` records it. A certificate is
    feasible only if the numpy check passes.
    """
    exact = exact_gain(A, E)
    sdp = solve_iss_sdp(A, E, margin=margin, solver=solver, formulation=formulation)
    nan = float("nan")
    if not sdp.feasible or sdp.P is None or sdp.gamma is None:
        check = LmiCheck(False, nan, nan, nan, nan)
        msg = f"infeasible: SDP status {sdp.status}; {sdp.message}"
        if exact.stable:
            msg += f" (but the exact method finds gamma*={exact.gamma:.6g}: solver failure)"
        failed: tuple[bool, float | None, np.ndarray | None, LmiCheck, str] = (False, None, None, check, msg)
        return _riccati_fallback(A, E, exact, sdp.to_dict(), margin, failed, sdp.status)
    gamma = sdp.gamma
    check = verify_lmi(sdp.P, A, E, gamma)
    msg = "feasible: SDP solution verified in numpy"
    if not check.ok:
        g_p = gain_of(sdp.P, A, E)
        if np.isfinite(g_p):
            gamma = g_p * (1.0 + margin)
            check = verify_lmi(sdp.P, A, E, gamma)
            msg = f"SDP P failed the check at the SDP's gamma; certified at the gamma of P ({gamma:.8g})"
        if not check.ok:
            failed = (False, None, sdp.P, check, "infeasible: SDP P fails the numpy check")
            reason = f"{sdp.status}, but its P fails the numpy check"
            return _riccati_fallback(A, E, exact, sdp.to_dict(), margin, failed, reason)
    return True, float(gamma), sdp.P, check, exact.to_dict(), sdp.to_dict(), msg


def _riccati_fallback(
    A: np.ndarray, E: np.ndarray, exact: Any, sdp: dict, margin: float, failed: tuple, reason: str
) -> tuple[bool, float | None, np.ndarray | None, LmiCheck, dict, dict, str]:
    """The bounded-real Riccati certificate when the SDP path failed (``reason``); ``failed`` = (feasible,
    gamma, P, check, message) of the failure, returned (with the fallback's error appended) if it fails too.
    The Riccati P is re-verified here with the same call as an SDP's P."""
    feasible, gamma, P, check, msg = failed
    if not (exact.stable and np.isfinite(exact.gamma) and exact.gamma > 0):
        return feasible, gamma, P, check, exact.to_dict(), sdp, msg
    try:
        ric = riccati_certificate_p(A, E, exact.gamma, margin=margin)
    except ConfigError as exc:
        return (
            feasible,
            gamma,
            P,
            check,
            exact.to_dict(),
            sdp,
            f"{msg}; bounded-real Riccati fallback failed: {exc}",
        )
    ric_check = verify_lmi(ric.P, A, E, ric.gamma)
    if not ric_check.ok:  # never feasible without the numpy check
        return feasible, gamma, P, check, exact.to_dict(), sdp, f"{msg}; the Riccati P fails the numpy check"
    msg = (
        f"feasible: bounded-real Riccati fallback at gamma = {ric.gamma:.8g} = (1 + {ric.eps:g}) gamma* "
        f"(solver: {reason}); verified in numpy"
    )
    return True, float(ric.gamma), ric.P, ric_check, exact.to_dict(), dict(sdp, fallback=ric.to_dict()), msg


def certify_model(
    model: KoopmanModel,
    subject: str,
    margin: float = DEFAULT_MARGIN,
    solver: str | None = None,
    formulation: str = "auto",
    created_by: str = "",
    measurement: str = "lifted",
) -> Certificate:
    """Certify ``subject`` of ``model`` (module docstring). The result is not yet bound to a file: use
    :func:`write_certificate`. A DARE failure for 'estimator' gives an infeasible certificate.
    ``measurement`` ('lifted' or 'state') selects the estimator's filter; it is ignored for 'model'."""
    check_subject(subject)
    check_measurement(measurement)
    t0 = time.perf_counter()
    try:
        system = subject_system(model, subject, measurement=measurement)
    except ConfigError as exc:
        nan = float("nan")
        return Certificate(
            subject,
            False,
            None,
            None,
            LmiCheck(False, nan, nan, nan, nan).to_dict(),
            {},
            {},
            float("nan"),
            margin,
            f"infeasible: {exc}",
            _system_info(model, subject, None),
            created_by=created_by,
            **_model_hashes(model),
        )
    feasible, gamma, P, check, exact, sdp, msg = certify_system(
        system.A, system.E, margin, solver, formulation
    )
    estimator = bound = None
    if subject == "estimator":
        # the gain was designed here (none given), so every estimator field of the system is set
        assert system.gain is not None and system.measurement_cov is not None
        assert system.measurement_matrix is not None and system.posterior_cov is not None
        r_bar = float(model.metadata.get("residual_norm_rms", np.sqrt(max(np.trace(model.Q), 0.0))))
        v_bar = float(np.sqrt(np.trace(system.measurement_cov)))
        estimator = {
            "measurement": system.measurement,
            "gain": system.gain.tolist(),
            "measurement_cov_scaled": system.measurement_cov.tolist(),
            "residual_rms": r_bar,
            "noise_rms": v_bar,
            "note": "steady-state Kalman gain from the model's Q (training residual covariance) and R "
            + (
                "propagated through the Jacobian of g (R_L = mean J R J^T over reference states simulated "
                "from the model's dataset spec)"
                if system.measurement == "lifted"
                else "(scaled state measurement)"
            ),
        }
        if feasible:
            assert gamma is not None and P is not None  # certify_system returns both when feasible
            rb = innovation_bound(
                gamma, model.A, system.measurement_matrix, np.hypot(r_bar, v_bar), P, system.posterior_cov
            )
            bound = asdict(rb)
    rho = float(np.max(np.abs(np.linalg.eigvals(system.A))))
    exact = dict(exact, total_time_s=time.perf_counter() - t0)
    return Certificate(
        subject=subject,
        feasible=feasible,
        gamma=gamma,
        P=P if feasible else None,
        check=check.to_dict(),
        exact=exact,
        sdp=sdp,
        spectral_radius=rho,
        margin=margin,
        message=msg,
        system=_system_info(model, subject, system),
        estimator=estimator,
        residual_bound=bound,
        prediction=model.metadata.get("prediction_summary"),
        created_by=created_by,
        **_model_hashes(model),
    )


def _system_info(model: KoopmanModel, subject: str, system: SubjectSystem | None) -> dict[str, Any]:
    info: dict[str, Any] = {
        "dim": model.lifted_dim,
        "lifted_dim": model.lifted_dim,
        "disturbance": model.disturbance_map.describe(),
        "benchmark": model.benchmark,
    }
    if system is not None:
        info["input_dim"] = int(system.E.shape[1])
    if subject == "model":
        info["w"] = model.disturbance_map.describe()
    elif system is not None and system.measurement == "state":
        info["w"] = "d = [r; v]: lifted one-step model residual (N) and scaled state measurement noise (n)"
    else:
        info["w"] = (
            "d = [r; v]: lifted one-step model residual (N) and lifted measurement noise g(y) - g(x) (N)"
        )
    return info


def _model_hashes(model: KoopmanModel) -> _ModelHashes:
    data = model.metadata.get("data", {})
    return {
        "dictionary_sha256": model.dictionary.sha256,
        "data_manifest_sha256": data.get("manifest_sha256"),
        "data_content_hash": data.get("content_hash"),
    }


def bind_certificate(cert: Any, model_path: str | Path) -> Any:
    """``cert`` (a frozen dataclass with ``model_file``, ``model_sha256``, ``content_sha256`` and
    ``to_json``) bound to the model file (name, sha256) and to its own content (sha256 of its canonical
    JSON). Every certificate kind is written this way."""
    model_path = Path(model_path)
    if not model_path.is_file():
        raise ArtifactError(f"model file {str(model_path)!r} does not exist")
    cert = replace(
        cert, model_file=model_path.name, model_sha256=sha256_file(model_path), content_sha256=None
    )
    return replace(cert, content_sha256=content_hash(json.loads(cert.to_json())))


def read_bound_json(path: str | Path, model_path: str | Path, what: str) -> dict[str, Any]:
    """The JSON of a certificate written by :func:`bind_certificate` (``what`` names it in errors), after
    checking its content hash and that its recorded model sha256 is ``model_path``'s (ArtifactError)."""
    path, model_path = Path(path), Path(model_path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: unreadable {what} certificate ({exc})") from None
    if not isinstance(data, dict) or data.get("content_sha256") is None:
        raise ArtifactError(f"{path}: {what} certificate has no content_sha256")
    if data["content_sha256"] != content_hash(data):
        raise ArtifactError(f"{path}: certificate content was modified after it was written (content_sha256)")
    actual = sha256_file(model_path)
    if data.get("model_sha256") != actual:
        raise ArtifactError(
            f"{path}: certificate is for a model with sha256 {data.get('model_sha256')}, but {model_path} has "
            f"{actual}"
        )
    return data


def write_bound_certificate(
    cert: Any, model_path: str | Path, subject: str, path: str | Path | None = None
) -> Path:
    """:func:`bind_certificate`, then write it atomically to ``path`` (default :func:`sidecar_path`)."""
    cert = bind_certificate(cert, model_path)
    target = Path(path) if path is not None else sidecar_path(model_path, subject)
    return atomic_write(target, lambda handle: handle.write(cert.to_json()))


def write_certificate(cert: Certificate, model_path: str | Path, path: str | Path | None = None) -> Path:
    """Bind ``cert`` to the model file (sha256, file name) and write it (default: beside the model)."""
    return write_bound_certificate(cert, model_path, check_subject(cert.subject), path)


def load_certificate(path: str | Path, model_path: str | Path) -> Certificate:
    """Read a certificate and check it belongs to ``model_path``.

    Raises
    ------
    ArtifactError
        if the file is missing or malformed, has no ``content_sha256`` or one that does not match its
        content (a number edited after it was written), or the sha256 of ``model_path`` differs from the one
        recorded (a certificate of another or a modified model is never accepted).
    """
    path, model_path = Path(path), Path(model_path)
    if not path.is_file():
        raise ArtifactError(f"certificate {str(path)!r} does not exist")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: invalid certificate JSON ({exc})") from None
    if isinstance(data, dict) and data.get("format") == FORMAT:
        stored, actual_content = data.get("content_sha256"), content_hash(data)
        if stored is None:
            raise ArtifactError(
                f"{path}: certificate has no content_sha256 (written before content hashes; re-write it with "
                "`cert-mppi certify MODEL --subject SUBJECT --write`)"
            )
        if stored != actual_content:
            raise ArtifactError(
                f"{path}: certificate content was modified after it was written: content_sha256 recorded "
                f"{stored}, the content has {actual_content}"
            )
    try:
        cert = Certificate.from_dict(data)
    except ConfigError as exc:
        raise ArtifactError(f"{path}: {exc}") from None
    except ArtifactError as exc:
        raise ArtifactError(f"{path}: {exc}") from None
    if not model_path.is_file():
        raise ArtifactError(f"model file {str(model_path)!r} does not exist")
    actual = sha256_file(model_path)
    if cert.model_sha256 != actual:
        raise ArtifactError(
            f"{path}: certificate is for a model with sha256 {cert.model_sha256}, but {model_path} has "
            f"sha256 {actual} (different or modified model)"
        )
    return cert


def verify_certificate(cert: Certificate, model: KoopmanModel, rtol: float | None = None) -> LmiCheck:
    """Re-verify ``cert``'s P and gamma against ``model`` in numpy (infeasible certificates give ok=False)."""
    nan = float("nan")
    if not cert.feasible or cert.P is None or cert.gamma is None:
        return LmiCheck(False, nan, nan, nan, nan)
    gain, measurement = None, "lifted"
    if cert.estimator is not None:
        gain = np.asarray(cert.estimator["gain"], dtype=np.float64)
        measurement = cert.estimator.get("measurement", "state")
    system = subject_system(model, cert.subject, gain=gain, measurement=measurement)
    if cert.P.shape != system.A.shape:
        raise ArtifactError(f"certificate P has shape {cert.P.shape}, the model's system is {system.A.shape}")
    kwargs = {} if rtol is None else {"rtol": rtol}
    return verify_lmi(cert.P, system.A, system.E, cert.gamma, **kwargs)


def derive_residual_bound(cert: Certificate, model: KoopmanModel, rtol: float = DERIVE_RTOL) -> ResidualBound:
    """Re-derive the :class:`ResidualBound` of a feasible estimator certificate from ``model`` and check
    the certificate's stored numbers against it; returns the re-derived bound (what the monitor uses).

    Re-derived: R (the lifted R_L from the model's reference states, or R_s), the steady-state gain and
    posterior covariance (DARE on the model's A, Q), ``r_bar`` (the model's ``residual_norm_rms``),
    ``v_bar = sqrt(tr R)``, ``d_bar = hypot(r_bar, v_bar)``, ``||C A||``, ``||[C I]||`` and
    ``tr(P Sigma)``. gamma must not exceed the gain its P certifies (:func:`~cert_mppi_ros.certify.lmi.gain_of`
    of the error system) by more than :data:`GAMMA_RTOL` (a larger gamma passes the LMI but loosens the
    bound). Costs the filter design (0.3-0.8 s for a nonlinear dictionary: the reference states).

    Raises ArtifactError naming the field, the stored and the derived value when they differ by more than
    ``rtol`` (relative), and ConfigError for a certificate that has no residual bound.
    """
    bound = cert.residual()  # ConfigError unless a feasible estimator certificate with a bound
    assert cert.P is not None and cert.gamma is not None  # feasible: from_dict refuses one without them
    estimator = cert.estimator or {}
    measurement = estimator.get("measurement", "state")
    meas = measurement_model(model, measurement)
    steady = steady_state_filter(model.A, meas.C, model.Q, meas.R)
    _agree("estimator.gain", np.asarray(estimator.get("gain"), dtype=np.float64), steady.gain, rtol)
    a_e, e_e = error_system(model.A, meas.C, steady.gain)
    certified = gain_of(cert.P, a_e, e_e)
    if not cert.gamma <= certified * (1.0 + GAMMA_RTOL):
        raise ArtifactError(
            f"certificate gamma={cert.gamma!r} exceeds the gain {certified!r} its P certifies for the model's "
            f"error system by more than {GAMMA_RTOL:g} (relative): gamma was edited"
        )
    r_bar = float(model.metadata.get("residual_norm_rms", np.sqrt(max(np.trace(model.Q), 0.0))))
    v_bar = float(np.sqrt(np.trace(meas.R)))
    _agree("estimator.residual_rms", estimator.get("residual_rms"), r_bar, rtol)
    _agree("estimator.noise_rms", estimator.get("noise_rms"), v_bar, rtol)
    derived = innovation_bound(
        cert.gamma, model.A, meas.C, np.hypot(r_bar, v_bar), cert.P, steady.posterior_cov
    )
    for name, value in asdict(derived).items():
        _agree(f"residual_bound.{name}", getattr(bound, name), value, rtol)
    return derived


def _agree(name: str, stored: Any, derived: Any, rtol: float) -> None:
    """ArtifactError unless ``stored`` equals ``derived`` to ``rtol`` relative to the largest |derived|."""
    try:
        a = np.asarray(stored, dtype=np.float64)
    except (TypeError, ValueError):
        raise ArtifactError(f"certificate field {name}={stored!r} is not numeric") from None
    b = np.asarray(derived, dtype=np.float64)
    scale = max(float(np.max(np.abs(b))) if b.size else 0.0, 1e-300)
    if (
        a.shape != b.shape
        or not np.isfinite(a).all()
        or float(np.max(np.abs(a - b), initial=0.0)) > rtol * scale
    ):
        shown = (lambda x: f"{float(x):.10g}") if b.ndim == 0 else (lambda x: f"array{np.shape(x)}")
        raise ArtifactError(
            f"certificate field {name}={shown(a) if a.shape == b.shape else a.shape} differs from the value "
            f"{shown(b)} re-derived from the model (relative tolerance {rtol:g})"
        )
