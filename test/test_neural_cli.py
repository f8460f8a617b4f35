"""`cert-mppi train MODEL`: trains, writes a loadable artifact with the data hash and the certificate."""

import json

import pytest

from cert_mppi_ros.cli.main import main
from cert_mppi_ros.data.dataset import Dataset
from cert_mppi_ros.neural.models import load_model


@pytest.fixture(scope="module")
def tiny_duffing(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "ds"
    args = ["dataset", "--benchmark", "duffing", "--trajectories", "6", "--duration", "2", "--seed", "1"]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.parametrize("kind", ["csode", "residual"])
def test_train_command_writes_artifact_with_provenance(kind, tiny_duffing, tmp_path, capsys):
    config = tmp_path / "c.yaml"
    config.write_text(
        "common: {epochs: 2, batch_size: 16, horizon: 5, stride: 5, eval_horizon: 20, val_fraction: 0.34}\n"
        "csode: {hidden: [8], latent_dim: 3, lift_hidden: [4]}\nresidual: {hidden: [8]}\n"
    )
    argv = [
        "train",
        kind,
        "--benchmark",
        "duffing",
        "--data",
        str(tiny_duffing),
        "--out",
        str(tmp_path / "m"),
    ]
    assert main([*argv, "--config", str(config), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "val rollout loss" in out
    meta_path = tmp_path / "m" / f"{kind}_duffing.json"
    meta = json.loads(meta_path.read_text())
    assert meta["training"]["data"]["manifest_hash"] == Dataset(tiny_duffing).manifest_hash
    assert meta["training"]["command"][:3] == ["cert-mppi", "train", kind]
    assert meta["config"]["epochs"] == 2
    assert meta["validation"]["best_loss"] <= meta["validation"]["initial_loss"]
    if kind == "csode":
        cert = meta["metrics"]["certificate"]
        assert cert["type"] == "csode_omega_eq4" and isinstance(cert["omega"]["feasible"], bool)
        assert "box_worst_margin" in cert["sector"]
        assert meta["metrics"]["bundle_loss"] >= 0
    else:
        assert "nominal_prediction" in meta["metrics"]
    model = load_model(meta_path)
    assert model.metadata["model"] == kind
    # an existing artifact is not overwritten without --force (exit 2 with the message)
    assert main([*argv, "--config", str(config), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err


def test_train_command_rejects_a_dataset_of_another_benchmark(tiny_duffing, tmp_path, capsys):
    argv = ["train", "node", "--benchmark", "bicycle", "--data", str(tiny_duffing), "--out", str(tmp_path)]
    assert main([*argv, "--quiet", "--epochs", "1"]) == 2
    assert "duffing" in capsys.readouterr().err
