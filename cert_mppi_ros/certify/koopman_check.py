"""The Koopman ISS certificates as monitor checks (:mod:`cert_mppi_ros.certify`), no ROS.

A Koopman model ``MODEL.npz`` carries its certificates beside it, ``MODEL.<subject>.cert.json`` with
subject ``estimator`` (the lifted Kalman filter's error dynamics: what the estimator node runs) and/or
``model`` (the predictor itself). Each is loaded with :func:`~cert_mppi_ros.certify.certificate.load_certificate`
(refused if its recorded model sha256 differs from the file's, or its content sha256 from its content) and
re-verified with
:func:`~cert_mppi_ros.certify.certificate.verify_certificate` (Psi_K < 0 and P > 0 in numpy, rebuilt from
the loaded model). Roles: the certificate of the model's primary subject (its metadata
``primary_subject``: bicycle 'estimator', Duffing 'model') and any estimator certificate (the estimator node
runs that filter) gate the monitor; the others are only reported (the bicycle predictor's own certificate is
infeasible by construction, its positions integrate, and nothing online relies on it). The estimator
certificate also gives the residual bound the monitor compares the
estimator's one-step prediction residual with: the RMS of ``||nu||`` over a window of T updates must stay
below :meth:`~cert_mppi_ros.koopman.estimator.ResidualBound.bound` ``(T)``. That bound is re-derived from
the loaded model at load time (:func:`~cert_mppi_ros.certify.certificate.derive_residual_bound`: gain, R,
d_bar, norms, tr(P Sigma), and gamma against the gain its P certifies); a certificate whose stored numbers
disagree with it is refused (a failed check naming the field).

A pose-frame (bilinear) model has no (A, E) certificates; beside it are ``MODEL.invariant-block.cert.json``
(:mod:`~cert_mppi_ros.certify.invariant_block`: ISS of its speed block over the input box, re-derived in
numpy from the loaded model at every check) and ``MODEL.state-filter.cert.json``
(:mod:`~cert_mppi_ros.certify.state_filter`: the acceptance of its state EKF on held-out data, bound to the
model's sha256 and the data's content hash; its verdict is what is checked, since re-running it needs the
data). Both gate. The state-filter certificate gives the residual bound the monitor then watches: 1.5 times
the largest windowed RMS of the filter's residual on the held-out data (measured, not proved).
"""

from __future__ import annotations

from pathlib import Path

from cert_mppi_ros.certify.checks import CertificateCheck, FailedLoad
from cert_mppi_ros.core.errors import ArtifactError

SUBJECTS = ("estimator", "model")


class KoopmanCheck(CertificateCheck):
    """One Koopman certificate of one model file."""

    kind = "koopman"

    def __init__(self, path: Path, subject: str) -> None:
        super().__init__(path)
        from cert_mppi_ros.certify.certificate import (
            certificate_path,
            derive_residual_bound,
            load_certificate,
        )
        from cert_mppi_ros.core.files import sha256_file
        from cert_mppi_ros.koopman.model import KoopmanModel

        self.subject = subject
        self.name = f"{self.path.stem}.{subject}"
        self.model = KoopmanModel.load(self.path)
        self.model_hash = sha256_file(self.path)
        self.certificate = load_certificate(certificate_path(self.path, subject), self.path)
        self.gamma = self.certificate.gamma
        if subject == "estimator" and self.certificate.feasible and self.certificate.residual_bound:
            self.residual_bound = derive_residual_bound(self.certificate, self.model)

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        from cert_mppi_ros.certify.certificate import verify_certificate

        cert = self.certificate
        if not cert.feasible:
            return False, f"certificate infeasible: {cert.message}", {}
        try:
            check = verify_certificate(cert, self.model)
        except ArtifactError as exc:
            return False, f"certificate does not match its model: {exc}", {}
        margins = {"max_eig_psi": check.max_eig_psi, "neg_min_eig_p": -check.min_eig_p}
        if check.ok:
            return True, f"Psi_K < 0 and P > 0 (re-verified, gamma {cert.gamma:.4g})", margins
        return False, "Psi_K or P fails the numpy re-check", margins


class InvariantBlockCheck(CertificateCheck):
    """The ISS certificate of a pose-frame model's invariant block, re-derived at every check."""

    kind = "koopman-invariant-block"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        from cert_mppi_ros.certify.invariant_block import certificate_path, load_invariant_certificate
        from cert_mppi_ros.core.files import sha256_file
        from cert_mppi_ros.koopman.model import KoopmanModel

        self.name = f"{self.path.stem}.invariant-block"
        self.model = KoopmanModel.load(self.path)
        self.model_hash = sha256_file(self.path)
        self.certificate = load_invariant_certificate(certificate_path(self.path), self.path)
        self.gamma = self.certificate.gain_inf  # its ISS gain (max norm, from sup ||q|| to ||z_I||)

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        from cert_mppi_ros.certify.invariant_block import verify_invariant_block

        ok, reason = verify_invariant_block(self.certificate, self.model)
        rho = self.certificate.rho
        return ok, reason, ({} if rho is None else {"rho_minus_1": rho - 1.0})


class StateFilterCheck(CertificateCheck):
    """The held-out acceptance of a pose-frame model's state filter: its verdict, bound to the model."""

    kind = "koopman-state-filter"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        from cert_mppi_ros.certify.state_filter import certificate_path, load_state_filter_certificate
        from cert_mppi_ros.core.files import sha256_file

        self.name = f"{self.path.stem}.state-filter"
        self.model_hash = sha256_file(self.path)
        self.certificate = load_state_filter_certificate(certificate_path(self.path), self.path)
        self.residual_bound = self.certificate.residual()  # measured on its held-out data (see the module)

    def _verify(self) -> tuple[bool, str, dict[str, float]]:
        cert = self.certificate
        return cert.feasible, cert.message, {"nis_minus_limit": cert.mean_nis - cert.nis_limit}


def _pose_checks(path: Path) -> list[CertificateCheck] | None:
    """The checks of a pose-frame model's certificates, or None when ``path`` has none of them."""
    from cert_mppi_ros.certify import invariant_block, state_filter
    from cert_mppi_ros.core.errors import CertMppiError

    kinds = (
        (invariant_block.certificate_path(path), InvariantBlockCheck, "invariant-block"),
        (state_filter.certificate_path(path), StateFilterCheck, "state-filter"),
    )
    if not any(file.is_file() for file, _, _ in kinds):
        return None
    checks: list[CertificateCheck] = []
    for file, cls, subject in kinds:
        try:
            if not file.is_file():
                raise ArtifactError(f"no {file.name} beside {path.name}")
            check: CertificateCheck = cls(path)
        except (CertMppiError, OSError, KeyError, TypeError, ValueError) as exc:
            check = FailedLoad(path, cls.kind, f"{type(exc).__name__}: {exc}")
            check.name = f"{path.stem}.{subject}"
        checks.append(check)
    return checks


def koopman_checks(path: Path) -> list[CertificateCheck]:
    """Every certificate beside ``path`` as a check; a model without any is a failed check."""
    from cert_mppi_ros.certify.certificate import certificate_path
    from cert_mppi_ros.core.errors import CertMppiError

    path = Path(path)
    found = [s for s in SUBJECTS if certificate_path(path, s).is_file()]
    if not path.is_file():
        return [FailedLoad(path, "koopman", f"model file {str(path)!r} does not exist")]
    pose = _pose_checks(path) if not found else None
    if pose is not None:
        return pose
    if not found:
        return [
            FailedLoad(
                path,
                "koopman",
                f"no certificate beside {path.name} (expected {path.stem}.<subject>.cert.json)",
            )
        ]
    checks: list[CertificateCheck] = []
    primary = _primary_subject(path)
    for subject in found:
        try:
            check: CertificateCheck = KoopmanCheck(path, subject)
        except (CertMppiError, OSError, KeyError, TypeError, ValueError) as exc:
            check = FailedLoad(path, "koopman", f"{type(exc).__name__}: {exc}")
            check.name = f"{path.stem}.{subject}"
        if primary is not None and subject not in (primary, "estimator"):
            check.role = "report"
        checks.append(check)
    return checks


def _primary_subject(path: Path) -> str | None:
    """The model's ``primary_subject`` metadata (None if unreadable: then every certificate gates)."""
    try:
        from cert_mppi_ros.koopman.model import KoopmanModel

        return KoopmanModel.load(path).metadata.get("primary_subject")
    except Exception:  # an unreadable model is reported by its checks themselves
        return None
