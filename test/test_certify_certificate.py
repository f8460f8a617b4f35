"""Certificates end to end on tiny datasets: training CLI, certify CLI exit codes, hash binding, procedure."""

import json

import numpy as np
import pytest

from cert_mppi_ros.certify.certificate import (
    Certificate,
    certificate_path,
    certify_model,
    content_hash,
    load_certificate,
    verify_certificate,
    write_certificate,
)
from cert_mppi_ros.certify.procedure import koopman_iss
from cert_mppi_ros.cli.main import main
from cert_mppi_ros.core.errors import ArtifactError
from cert_mppi_ros.data.dataset import DatasetSpec, generate_dataset
from cert_mppi_ros.koopman.model import KoopmanModel
from cert_mppi_ros.koopman.training import KoopmanConfig, KoopmanFitter


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("koopman_data")
    out = {}
    for bench in ("duffing", "bicycle"):
        spec = DatasetSpec(bench, trajectories=12, duration=4.0, seed=3, shard_size=6)
        out[bench] = generate_dataset(spec, root / bench, progress=False)
    return out


@pytest.fixture(scope="module")
def duffing_model(datasets, tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "koopman_duffing.npz"
    rc = main(
        [
            "train",
            "koopman",
            "--data",
            str(datasets["duffing"]),
            "--out",
            str(path),
            "--quiet",
            "--eval-trajectories",
            "2",
            "--test-fraction",
            "0.25",
        ]
    )
    return rc, path


def test_training_writes_a_verified_certificate(duffing_model, capsys):
    rc, path = duffing_model
    cert_file = certificate_path(path, "model")
    assert rc == 0 and path.is_file() and cert_file.is_file()
    cert = load_certificate(cert_file, path)
    model = KoopmanModel.load(path)
    assert cert.feasible and cert.subject == "model" and cert.gamma >= cert.gamma_exact * (1 - 1e-7)
    assert abs(cert.relative_difference) < 1e-2
    assert verify_certificate(cert, model).ok
    assert cert.model_sha256 and cert.dictionary_sha256 == model.dictionary.sha256
    assert cert.data_manifest_sha256 == model.metadata["data"]["manifest_sha256"]
    assert cert.procedure and cert.procedure[-1]["feasible"]
    raw = json.loads(cert_file.read_text())  # strict JSON with the documented fields
    for key in (
        "feasible",
        "gamma",
        "margins",
        "solver",
        "method",
        "dictionary_sha256",
        "model_sha256",
        "data_manifest_sha256",
        "created",
    ):
        assert key in raw
    assert main(["certify", str(path), "--check"]) == 0
    capsys.readouterr()
    assert main(["certify", str(path), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["subject"] == "model" and printed["feasible"]


def test_certificate_of_another_model_is_refused(duffing_model, tmp_path):
    _, path = duffing_model
    model = KoopmanModel.load(path)
    model.metadata["note"] = "retrained"
    other = model.save(tmp_path / "koopman_duffing.npz")
    cert_file = certificate_path(path, "model")
    (tmp_path / cert_file.name).write_text(cert_file.read_text())
    with pytest.raises(ArtifactError, match="sha256"):
        load_certificate(tmp_path / cert_file.name, other)
    assert main(["certify", str(other), "--check"]) == 2


def test_tampered_certificate_fails_the_numpy_check(duffing_model, tmp_path):
    _, path = duffing_model
    data = json.loads(certificate_path(path, "model").read_text())
    data["P"] = (-np.asarray(data["P"])).tolist()
    bad = tmp_path / "bad.cert.json"
    bad.write_text(json.dumps(data))
    assert main(["certify", str(path), "--check", str(bad)]) == 2  # refused: content_sha256 does not match
    with pytest.raises(ArtifactError, match="content_sha256 recorded"):
        load_certificate(bad, path)
    data["content_sha256"] = content_hash(data)  # a forger who recomputes the hash: the numpy check fails
    bad.write_text(json.dumps(data))
    assert main(["certify", str(path), "--check", str(bad)]) == 1
    del data["content_sha256"]
    bad.write_text(json.dumps(data))
    with pytest.raises(ArtifactError, match="no content_sha256"):
        load_certificate(bad, path)
    data["format"] = "something else"
    bad.write_text(json.dumps(data))
    assert main(["certify", str(path), "--check", str(bad)]) == 2
    bad.write_text("{not json")
    with pytest.raises(ArtifactError, match="invalid certificate JSON"):
        load_certificate(bad, path)


def test_bicycle_model_subject_is_infeasible_but_the_estimator_is_certified(datasets, tmp_path):
    fitter = KoopmanFitter(
        datasets["bicycle"], KoopmanConfig(eval_trajectories=2, test_fraction=0.25), progress=False
    )
    model = fitter.fit()
    path = model.save(tmp_path / "koopman_bicycle.npz")
    assert main(["certify", str(path), "--subject", "model"]) == 1  # integrating positions: rho(A) >= 1
    cert = certify_model(model, "estimator")
    assert cert.feasible and verify_certificate(cert, model).ok
    assert cert.residual().bound(50) > 0
    written = write_certificate(cert, path)
    again = load_certificate(written, path)
    assert again.gamma == cert.gamma and np.array_equal(again.P, cert.P)
    assert Certificate.from_dict(json.loads(written.read_text())).subject == "estimator"


def test_koopman_iss_procedure_regularizes_until_feasible(datasets):
    fitter = KoopmanFitter(
        datasets["bicycle"], KoopmanConfig(eval_trajectories=2, eval_horizon=25), progress=False
    )
    result = koopman_iss(fitter.fit, fitter.evaluate, "model", start=1e-8, factor=10.0, max_attempts=10)
    lams = [a["regularization"] for a in result.attempts]
    assert result.feasible and len(lams) > 1 and lams == sorted(lams)
    assert not result.attempts[0]["feasible"] and result.attempts[-1]["feasible"]
    assert result.attempts[-1]["spectral_radius_A"] < 1 <= result.attempts[0]["spectral_radius_A"]
    loss = result.certificate.prediction["loss_vs_first"]["one_step"]
    assert set(loss) == {"p_x", "p_y", "psi", "v"}
    assert result.model.metadata["procedure"] == result.attempts


def test_bad_training_input(datasets, tmp_path):
    assert (
        main(["train", "koopman", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "m.npz")]) == 2
    )
    assert (
        main(["train", "koopman", "--data", str(datasets["duffing"]), "--out", str(tmp_path / "m.txt")]) == 2
    )
    assert main(["certify", str(tmp_path / "nothing.npz")]) == 2
