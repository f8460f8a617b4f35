"""The certificate monitor's checks (no ROS processes): re-verification against the loaded model, refusal
of tampered files, roles; on a tiny fitted Koopman model and on the shipped neural models."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cert_mppi_ros.nodes.certificates import FailedLoad, load_checks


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


def test_a_tampered_lyapunov_matrix_fails_the_numpy_check(koopman, tmp_path):
    path = _copy(koopman, tmp_path)
    cert_file = tmp_path / "k.estimator.cert.json"
    data = json.loads(cert_file.read_text())
    data["P"] = (-np.asarray(data["P"])).tolist()  # still the right model hash, but P < 0
    cert_file.write_text(json.dumps(data))
    result = next(c for c in load_checks(path) if c.name == "k.estimator").verify()
    assert not result.ok and result.margins["neg_min_eig_p"] > 0


def test_missing_and_corrupt_files_are_failed_checks_not_exceptions(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    for path in (tmp_path / "missing.npz", tmp_path / "bad.npz", tmp_path / "weights.txt"):
        (check,) = load_checks(path)
        assert isinstance(check, FailedLoad)
        assert not check.verify().ok


@pytest.mark.parametrize("kind", ["csode", "icode"])
def test_shipped_neural_certificates_reverify_and_tampered_weights_are_refused(kind, tmp_path):
    from cert_mppi_ros.neural.io import MODELS_DIR

    meta = MODELS_DIR / f"{kind}_bicycle.json"
    (check,) = load_checks(meta)
    assert check.kind == kind
    result = check.verify()
    cert = json.loads(meta.read_text())["metrics"]["certificate"]
    expected = cert["omega"]["feasible"] if kind == "csode" else cert["contracting"]
    assert result.ok == bool(expected), result.message
    shutil.copy(meta, tmp_path)
    weights = tmp_path / f"{kind}_bicycle.safetensors"
    data = bytearray((MODELS_DIR / weights.name).read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    (bad,) = load_checks(tmp_path / meta.name)
    assert isinstance(bad, FailedLoad) and "sha256" in bad.verify().message
