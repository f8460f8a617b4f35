"""The certificate monitor's checks: re-verification against the loaded model, refusal of tampered files
(content hash, re-derived residual bound), roles; on a tiny fitted Koopman model and on the shipped neural
models. One test runs the monitor as a live process on a tampered certificate."""

from __future__ import annotations

import itertools
import json
import shutil

import numpy as np
import pytest

from cert_mppi_ros.certify.certificate import content_hash
from cert_mppi_ros.certify.checks import FailedLoad, load_checks

_offsets = itertools.count(151)


@pytest.fixture(scope="module")
def koopman(tmp_path_factory):
    from cert_mppi_ros.certify.certificate import certify_model, write_certificate
    from cert_mppi_ros.data.dataset import DatasetSpec, generate_dataset
    from cert_mppi_ros.koopman.training import KoopmanConfig, KoopmanFitter

    directory = tmp_path_factory.mktemp("koopman_checks")
    generate_dataset(DatasetSpec("bicycle", 16, 5.0, seed=1), directory / "data", progress=False)
    fitter = KoopmanFitter(directory / "data", KoopmanConfig(degree=2, eval_trajectories=2), progress=False)
    model = fitter.fit()
    path = model.save(directory / "k.npz")
    for subject in ("estimator", "model"):
        write_certificate(certify_model(model, subject), path)
    return path


def _copy(koopman, tmp_path):
    for file in koopman.parent.glob("k.*"):
        shutil.copy(file, tmp_path)
    return tmp_path / "k.npz"


def test_koopman_certificates_reverify_and_the_residual_bound_is_exposed(koopman):
    checks = {c.name: c for c in load_checks(koopman)}
    assert set(checks) == {"k.estimator", "k.model"}
    estimator = checks["k.estimator"]
    result = estimator.verify()
    assert result.ok, result.message
    assert result.margins["max_eig_psi"] < 0 and result.margins["neg_min_eig_p"] < 0
    assert result.gamma is not None and result.gamma > 0 and len(result.model_hash) == 64
    assert result.seconds < 0.05  # the monitor runs it every second
    bound = estimator.residual_bound
    assert bound is not None and bound.bound(50) > bound.bound(5000) > 0  # the transient term decays with T
    # the bicycle predictor's own certificate cannot hold (integrating positions): reported, not gating
    assert checks["k.model"].role == "report" and estimator.role is None


def test_a_certificate_of_a_modified_model_is_refused(koopman, tmp_path):
    path = _copy(koopman, tmp_path)
    from cert_mppi_ros.koopman.model import KoopmanModel

    model = KoopmanModel.load(path)
    model.A = model.A * 1.001  # a re-identified model saved under the same name, certificate left as it was
    model.save(path)
    checks = load_checks(path)
    assert all(isinstance(c, FailedLoad) for c in checks)
    result = checks[0].verify()
    assert not result.ok and "sha256" in result.message


def _tamper(cert_file, edit, rehash):
    data = json.loads(cert_file.read_text())
    edit(data)
    if rehash:  # a forger who also recomputes the content hash
        data["content_sha256"] = content_hash(data)
    cert_file.write_text(json.dumps(data))


def _estimator_check(path):
    return next(c for c in load_checks(path) if c.name == "k.estimator")


def test_a_tampered_lyapunov_matrix_is_refused(koopman, tmp_path):
    path = _copy(koopman, tmp_path)

    def negate_p(data):
        data["P"] = (-np.asarray(data["P"])).tolist()  # still the right model hash, but P < 0

    _tamper(tmp_path / "k.estimator.cert.json", negate_p, rehash=False)
    result = _estimator_check(path).verify()
    assert not result.ok and "content_sha256" in result.message and "modified" in result.message
    _tamper(tmp_path / "k.estimator.cert.json", negate_p, rehash=True)  # back to P, hash recomputed: loads
    assert _estimator_check(path).verify().ok
    _tamper(tmp_path / "k.estimator.cert.json", negate_p, rehash=True)  # P < 0 with a matching hash
    result = _estimator_check(path).verify()  # tr(P Sigma) of the bound no longer matches P
    assert not result.ok and "residual_bound.trace_p_sigma" in result.message, result.message
    # (a certificate without a residual bound is caught by the numpy check: test_certify_certificate.py)


@pytest.mark.parametrize(
    ("field", "factor", "expected"),
    [
        ("disturbance_rms", 1e4, "residual_bound.disturbance_rms"),
        ("trace_p_sigma", 1e3, "residual_bound.trace_p_sigma"),
        ("ca_norm", 10.0, "residual_bound.ca_norm"),
        ("gamma", 1e4, "gamma="),  # gamma and the bound's gamma together: the LMI still holds, but P says no
    ],
)
def test_edited_residual_bound_numbers_are_refused(koopman, tmp_path, field, factor, expected):
    path = _copy(koopman, tmp_path)
    original = _estimator_check(path).residual_bound
    assert original is not None

    def inflate(data):
        data["residual_bound"][field] *= factor
        if field == "gamma":
            data["gamma"] *= factor

    cert_file = tmp_path / "k.estimator.cert.json"
    _tamper(cert_file, inflate, rehash=False)
    check = _estimator_check(path)
    assert isinstance(check, FailedLoad) and "content_sha256" in check.verify().message
    shutil.copy(koopman.with_name(cert_file.name), cert_file)
    _tamper(cert_file, inflate, rehash=True)
    check = _estimator_check(path)
    assert isinstance(check, FailedLoad) and check.residual_bound is None
    message = check.verify().message
    assert expected in message and "ArtifactError" in message, message


def test_the_residual_bound_the_monitor_uses_is_re_derived(koopman):
    from cert_mppi_ros.certify.certificate import certificate_path, load_certificate

    cert = load_certificate(certificate_path(koopman, "estimator"), koopman)
    derived = _estimator_check(koopman).residual_bound
    stored = cert.residual()
    for name in ("gamma", "ca_norm", "direct_norm", "disturbance_rms", "trace_p_sigma"):
        assert getattr(derived, name) == pytest.approx(getattr(stored, name), rel=1e-9), name
    assert derived.bound(50) == pytest.approx(stored.bound(50), rel=1e-9)


@pytest.mark.ros
def test_a_monitor_with_an_edited_residual_bound_reports_error_naming_the_field(koopman, tmp_path):
    """Live: ``disturbance_rms`` x 1e4 with a recomputed content hash and the model hash untouched was OK
    with a 1e4 x looser bound before the bound was re-derived; now the monitor is ERROR naming the field."""
    from cert_mppi_ros.ros import topics
    from cert_mppi_ros.ros.conversions import status_level
    from cert_mppi_ros.rostools.launch import Launch, domain_id_for
    from cert_mppi_ros.rostools.probe import Probe

    path = _copy(koopman, tmp_path)

    def inflate(data):
        data["residual_bound"]["disturbance_rms"] *= 1e4

    _tamper(tmp_path / "k.estimator.cert.json", inflate, rehash=True)
    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        status = probe.subscribe(topics.CERTIFICATE_STATUS)
        launch.start("certificate_monitor", {"models": [str(path)], "info_models": [], "use_sim_time": True})
        assert probe.spin_until(lambda: bool(status), 120, launch.check_alive), "no /certificate/status"
        last = status[-1][1]
        assert status_level(last) == "ERROR", last.message
        assert "k.estimator" in last.message and "residual_bound.disturbance_rms" in last.message, (
            last.message
        )


def test_missing_and_corrupt_files_are_failed_checks_not_exceptions(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    for path in (tmp_path / "missing.npz", tmp_path / "bad.npz", tmp_path / "weights.txt"):
        (check,) = load_checks(path)
        assert isinstance(check, FailedLoad)
        assert not check.verify().ok


@pytest.mark.parametrize("kind", ["csode", "icode"])
def test_shipped_neural_certificates_reverify_and_tampered_weights_are_refused(kind, tmp_path):
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR

    meta = SHIPPED_MODELS_DIR / f"{kind}_bicycle.json"
    (check,) = load_checks(meta)
    assert check.kind == kind
    result = check.verify()
    cert = json.loads(meta.read_text())["metrics"]["certificate"]
    expected = cert["omega"]["feasible"] if kind == "csode" else cert["contracting"]
    assert result.ok == bool(expected), result.message
    shutil.copy(meta, tmp_path)
    weights = tmp_path / f"{kind}_bicycle.safetensors"
    data = bytearray((SHIPPED_MODELS_DIR / weights.name).read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    (bad,) = load_checks(tmp_path / meta.name)
    assert isinstance(bad, FailedLoad) and "sha256" in bad.verify().message
