"""What the certificate monitor checks, without ROS: one :class:`CertificateCheck` per model file.

Each check loads a model and its certificate once (a corrupt or tampered weight file, or a certificate
whose model hash does not match, is refused by the loaders with
:class:`~cert_mppi_ros.core.errors.ArtifactError` and becomes a check that always fails with that message)
and :meth:`CertificateCheck.verify` re-verifies the certificate in numpy against the matrices of the
LOADED model (so a certificate copied from another model fails even if its own numbers are consistent):

``koopman``
    the ISS certificate of eq. (7): largest eigenvalue of Psi_K(P, gamma) < 0 and smallest of P > 0
    (:mod:`cert_mppi_ros.certify`).
``csode``
    Omega of eq. (4) at the recorded (P, lambda) with the model's A_theta and kappa.
``icode``
    the contraction LMIs of eq. (5) at every vertex of the xi box, with the model's A0, N and a Lipschitz
    bound of g recomputed from its weights.

``rollout-model``
    the MPPI residual (nominal bicycle + ICODE residual, what MPPI rolls out) when its
    ``MODEL.rollout.cert.json`` is beside it: the Lipschitz bounds and the prediction tube recomputed from
    the loaded weights (:mod:`cert_mppi_ros.certify.rollout_model`).

A model without a certificate is reported for its hash only.
"""

from __future__ import annotations

import time as wallclock
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cert_mppi_ros.core.errors import ArtifactError, CertMppiError, ConfigError


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one re-verification. ``margins`` are the numbers that must be < 0 (LMI eigenvalues,
    negated P eigenvalues), so a negative margin means the inequality holds with that much slack."""

    name: str
    kind: str
    ok: bool
    message: str
    gamma: float | None = None
    margins: dict[str, float] = field(default_factory=dict)
    model_hash: str = ""
    seconds: float = 0.0

    def values(self) -> dict[str, object]:
        """Key-values for a DiagnosticStatus."""
        out: dict[str, object] = {"kind": self.kind, "ok": self.ok, "model_hash": self.model_hash[:16]}
        if self.gamma is not None:
            out["gamma"] = self.gamma
        out.update({f"margin_{k}": v for k, v in self.margins.items()})
        out["verify_ms"] = self.seconds * 1e3
        return out


class CertificateCheck:
    """Base class: ``name`` (file stem), ``kind``, ``model_hash`` (sha256 hex), ``gamma``."""

    kind = "none"

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.name = self.path.stem
        self.model_hash = ""
        self.gamma: float | None = None
        self.residual_bound: Any = None  # ResidualBound of a Koopman estimator certificate
        self.role: str | None = None  # None: as the monitor lists the file; "report": never rolls up

    def verify(self) -> CheckResult:
        start = wallclock.perf_counter()
        ok, message, margins = self._verify()
        return CheckResult(
            self.name,
            self.kind,
            ok,
            message,
            self.gamma,
            margins,
            self.model_hash,
            wallclock.perf_counter() - start,
        )

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        return True, "no certificate (hash reported only)", {}


class FailedLoad(CertificateCheck):
    """A model or certificate that could not be loaded: always fails with the loader's message."""

    def __init__(self, path: Path, kind: str, error: str) -> None:
        super().__init__(path)
        self.kind = kind
        self.error = error

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        return False, f"cannot load: {self.error}", {}


class CsodeCheck(CertificateCheck):
    """Omega of eq. (4) for a CSODE artifact (``.json`` + ``.safetensors``)."""

    kind = "csode"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        from cert_mppi_ros.neural.models import load_model

        model = load_model(path, "csode")
        self.model_hash = model.metadata["weights"]["sha256"]
        cert = _neural_certificate(model.metadata, path, "csode_omega_eq4")["omega"]
        self.feasible = bool(cert.get("feasible"))
        self.message = str(cert.get("message", ""))
        self.A = model.A.detach().double().numpy()
        self.kappa = float(model.kappa)
        if self.feasible:
            self.P = _matrix(cert.get("P"), self.A.shape, path, "omega.P")
            self.lam = float(cert["lam"])
            if "l2_gain" in cert:  # gamma_nn is the L2 gain w -> z (the S-procedure LMI)
                self.gamma = float(cert["gamma_nn"])
            else:  # trained when gamma_nn was sqrt(cond P), an overshoot constant: re-derive the L2 gain
                from cert_mppi_ros.certify.neural_lmi import l2_gain_lmi

                gain = l2_gain_lmi(self.A, np.eye(self.A.shape[0]), self.kappa)
                self.gamma = float(gain.gamma) if gain.feasible and gain.gamma is not None else None

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        from cert_mppi_ros.certify.neural_lmi import omega_matrix

        if not self.feasible:
            return False, f"certificate infeasible as trained: {self.message}", {}
        omega = float(np.linalg.eigvalsh(omega_matrix(self.A, self.P, self.lam, self.kappa)).max())
        p_min = float(np.linalg.eigvalsh(0.5 * (self.P + self.P.T)).min())
        ok = omega < 0 and p_min > 0 and self.lam > 0
        return (
            ok,
            "Omega < 0, P > 0 (re-verified)" if ok else "Omega or P fails the re-check",
            {
                "omega_max_eig": omega,
                "neg_P_min_eig": -p_min,
            },
        )


class IcodeCheck(CertificateCheck):
    """The contraction LMIs of eq. (5) for an ICODE artifact."""

    kind = "icode"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        import torch

        from cert_mppi_ros.neural.models import load_model

        model = load_model(path, "icode")
        self.model_hash = model.metadata["weights"]["sha256"]
        cert = _neural_certificate(model.metadata, path, "icode_contraction")
        self.feasible = bool(cert.get("contracting"))
        self.message = str(cert.get("message", ""))
        with torch.no_grad():
            self.A0 = model.A0.double().numpy()
            self.N = model.N.double().numpy()
            self.lipschitz = float(model.lipschitz_bound())
        if self.feasible:
            self.P = _matrix(cert.get("P"), self.A0.shape, path, "P")
            self.rate = float(cert["rate"])
            cond = cert.get("condition_number")
            self.gamma = None if cond is None else float(np.sqrt(cond))

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        from cert_mppi_ros.certify.neural_lmi import contraction_residuals

        if not self.feasible:
            return False, f"not certified contracting as trained: {self.message}", {}
        worst = max(contraction_residuals(self.A0, self.N, self.lipschitz, self.rate, self.P))
        p_min = float(np.linalg.eigvalsh(0.5 * (self.P + self.P.T)).min())
        ok = worst < 0 and p_min > 0
        return (
            ok,
            f"contracting at rate {self.rate:.3g} 1/s (re-verified)" if ok else "contraction LMI fails",
            {
                "vertex_max_eig": worst,
                "neg_P_min_eig": -p_min,
            },
        )


class RolloutCheck(CertificateCheck):
    """The rollout-model certificate of the MPPI residual (``MODEL.rollout.cert.json``,
    :mod:`cert_mppi_ros.certify.rollout_model`): every number is recomputed from the loaded weights once,
    at load (about 3 s of numpy); each check reports that verdict. ``gamma`` is ``L_total`` [1/s]."""

    kind = "rollout-model"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        from cert_mppi_ros.certify.rollout_model import (
            certificate_path,
            load_rollout_certificate,
            verify_rollout_certificate,
        )
        from cert_mppi_ros.neural.residual import load_residual

        model = load_residual(path, None)
        self.model_hash = model.metadata["weights"]["sha256"]
        self.name = f"{self.path.stem}.rollout"
        self.certificate = load_rollout_certificate(certificate_path(path))
        self.verdict = verify_rollout_certificate(self.certificate, model)
        self.gamma = self.certificate.L_total

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        cert = self.certificate
        tube = cert.tube_euler.get(f"{cert.horizon:g}", float("nan"))
        if not self.verdict.ok:
            return False, f"rollout certificate refused: {self.verdict.message}", {}
        return (
            True,
            f"Lipschitz L_total {cert.L_total:.4g} 1/s (residual {cert.L_residual:.4g}) re-derived; Euler "
            f"tube at {cert.horizon:g} s for delta {cert.delta:g}: {tube:.3g} (a sensitivity bound, vacuous "
            "over the horizon)",
            {},
        )


class HashOnly(CertificateCheck):
    """A model without a certificate (the MPPI residual network): its file hash is reported."""

    kind = "uncertified"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        from cert_mppi_ros.neural.io import read_artifact

        _, meta = read_artifact(path)
        self.model_hash = meta["weights"]["sha256"]


def _neural_certificate(meta: dict, path: Path, kind: str) -> dict:
    cert = (meta.get("metrics") or {}).get("certificate")
    if not isinstance(cert, dict) or cert.get("type") != kind:
        raise ArtifactError(f"{path}: no {kind!r} certificate in the model metadata")
    return cert


def _matrix(value: Any, shape: tuple[int, ...], path: Path, field_name: str) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: certificate field {field_name} is not a matrix") from None
    if matrix.shape != shape or not np.isfinite(matrix).all():
        raise ArtifactError(
            f"{path}: certificate field {field_name} has shape {matrix.shape}, the model needs {shape} "
            "(the certificate does not match its model)"
        )
    return matrix


def load_checks(path: str | Path) -> list[CertificateCheck]:
    """The checks for a model file: ``.npz`` -> every Koopman certificate beside it; a neural ``.json`` ->
    by its model kind. Never raises for a bad file: a :class:`FailedLoad` carries the reason instead."""
    path = Path(path)
    kind = "unknown"
    try:
        if path.suffix == ".npz":
            from cert_mppi_ros.certify.koopman_check import koopman_checks

            return koopman_checks(path)
        if path.suffix in (".json", ".safetensors"):
            from cert_mppi_ros.neural.io import read_metadata

            kind = str(read_metadata(path).get("model"))
            if kind == "csode":
                return [CsodeCheck(path)]
            if kind == "icode":
                return [IcodeCheck(path)]
            from cert_mppi_ros.certify.rollout_model import certificate_path as rollout_path

            if kind == "residual" and rollout_path(path).is_file():
                return [RolloutCheck(path)]
            return [HashOnly(path)]
        raise ConfigError(f"{path}: expected a Koopman .npz or a neural model .json")
    except (CertMppiError, OSError, KeyError, TypeError, ValueError, ImportError) as exc:
        return [FailedLoad(path, kind, f"{type(exc).__name__}: {exc}")]
