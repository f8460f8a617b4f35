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
    assert meta["training"]["resumed_from_checkpoint"] is False
    assert not list((tmp_path / "m").glob(".*checkpoint*"))  # removed once the artifact is written
    # an existing artifact is not overwritten without --force (exit 2 with the message)
    assert main([*argv, "--config", str(config), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err


def test_train_command_rejects_a_dataset_of_another_benchmark(tiny_duffing, tmp_path, capsys):
    argv = ["train", "node", "--benchmark", "bicycle", "--data", str(tiny_duffing), "--out", str(tmp_path)]
    assert main([*argv, "--quiet", "--epochs", "1"]) == 2
    assert "duffing" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["icode", "residual"])
def test_an_interrupted_fit_resumes_from_its_checkpoint_to_the_same_weights(kind, tiny_duffing, tmp_path):
    import torch

    from cert_mppi_ros.core.errors import ArtifactError
    from cert_mppi_ros.neural import training
    from cert_mppi_ros.neural.models import build_model
    from cert_mppi_ros.neural.rollout import cut_windows, load_shard, split_trajectories

    overrides = {
        "epochs": 4,
        "batch_size": 16,
        "horizon": 5,
        "stride": 5,
        "val_fraction": 0.34,
        "patience": 9,
    }
    config = training.load_config(
        None, kind, overrides | {"hidden": (8,), "latent_dim": 3, "lift_hidden": (4,)}
    )
    dataset = Dataset(tiny_duffing)
    train_shard, val_shard = split_trajectories(load_shard(dataset, "duffing"), config.val_fraction, 0)
    train = cut_windows(train_shard, config.horizon, config.stride, dataset.dt)
    val = cut_windows(val_shard, config.horizon, config.stride, dataset.dt)
    batches_per_epoch = -(-len(train) // config.batch_size)

    def fitted(checkpoint=None, fingerprint=None):
        torch.manual_seed(0)
        model = build_model(kind, "duffing", config)
        module = model.net if kind == "residual" else model
        result = training.fit(
            model, train, val, config, dataset.dt, module, False, kind, checkpoint, fingerprint
        )
        return module.state_dict(), result

    reference, reference_result = fitted()
    checkpoint = tmp_path / "fit.pt"
    original, calls = training._losses, []

    def interrupted(*args):
        calls.append(1)
        if len(calls) > 2 * batches_per_epoch:  # killed during epoch 3: the epoch-2 checkpoint is on disk
            raise KeyboardInterrupt
        return original(*args)

    training._losses = interrupted
    try:
        with pytest.raises(KeyboardInterrupt):
            fitted(checkpoint, {"run": 1})
    finally:
        training._losses = original
    assert torch.load(checkpoint, weights_only=True)["epoch"] == 2
    with pytest.raises(ArtifactError, match="another configuration"):
        fitted(checkpoint, {"run": 2})
    state, result = fitted(checkpoint, {"run": 1})
    assert result.epochs_run == reference_result.epochs_run == 4
    assert result.history == reference_result.history
    for name, tensor in reference.items():
        assert torch.equal(state[name], tensor), name
    checkpoint.write_bytes(b"not a checkpoint")
    with pytest.raises(ArtifactError, match="unreadable"):
        fitted(checkpoint, {"run": 1})


def test_the_training_pipeline_is_a_library_call(tiny_duffing, tmp_path):
    """neural.pipeline.train_neural without the CLI: the same artifact, its dataset's regeneration command,
    the recorded command as given, and no overwrite without force."""
    from cert_mppi_ros.core.errors import ArtifactError
    from cert_mppi_ros.data.dataset import dataset_command
    from cert_mppi_ros.neural.pipeline import train_neural
    from cert_mppi_ros.neural.training import load_config

    config = load_config(None, "residual", {"epochs": 1, "batch_size": 16, "horizon": 5, "stride": 5,
                                            "eval_horizon": 20, "val_fraction": 0.34, "hidden": [8]})  # fmt: skip
    trained = train_neural("residual", "duffing", tiny_duffing, tmp_path, config, name="r", command=["x"],
                           progress=False)  # fmt: skip
    meta = json.loads(trained.path.read_text())
    assert trained.path == tmp_path / "r.json" and meta["training"]["command"] == ["x"]
    assert meta["training"]["data"]["command"] == dataset_command(
        Dataset(tiny_duffing).manifest, str(tiny_duffing)
    )
    assert trained.metrics["source"] == {"split": "validation trajectories of --data"}
    assert trained.eval_horizon == 20 and trained.fit.epochs_run == 1
    with pytest.raises(ArtifactError, match="already exists"):
        train_neural("residual", "duffing", tiny_duffing, tmp_path, config, name="r", progress=False)


def test_bench_train_prints_each_phase_per_batch_size(tiny_duffing, tmp_path, capsys):
    """`cert-mppi bench train --json`: per batch size the epoch's seconds by phase (they add up to the
    epoch), the windows per second, the paper-scale extrapolation (8000 x 30 s over this dataset's
    6 x 2 s: x 20000), the learning rate of the scaling rule and the held-out prediction error."""
    from cert_mppi_ros.neural.training import PHASES

    config = tmp_path / "train.yaml"
    config.write_text(
        "common: {horizon: 5, stride: 5, eval_horizon: 20, val_fraction: 0.34, threads: 1, batch_size: 32,"
        " learning_rate: 0.004}\n"
    )
    argv = ["bench", "train", "--kind", "residual", "--benchmark", "duffing", "--data", str(tiny_duffing)]
    argv += ["--batch-sizes", "8", "64", "--lr-scaling", "linear", "--train-config", str(config)]
    argv += ["--json", "--quiet"]
    capsys.readouterr()
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["paper_scale_factor"] == 20000.0 and [r["batch_size"] for r in report["rows"]] == [8, 64]
    # linear scaling from the config's 0.004 at batch 32
    assert [r["learning_rate"] for r in report["rows"]] == pytest.approx([0.001, 0.008])
    for row in report["rows"]:
        assert set(row["phases_s"]) == set(PHASES) and row["phases_s"]["forward"] > 0, row
        assert abs(sum(row["phases_s"].values()) - row["epoch_s"]) < 0.01, row
        assert row["batches_per_epoch"] == -(-row["train_windows"] // row["batch_size"]), row
        assert len(row["prediction_rmse_mean"]) == 2  # Duffing's two states, held out
        assert row["paper_epoch_s_extrapolated"] == pytest.approx(
            row["epoch_s"] * 20000, abs=15
        )  # epoch_s is rounded to ms
    assert main([*argv[:-2], "--epochs", "0"]) == 2  # refused by name


def test_evaluate_puts_a_model_on_a_dataset_it_was_not_trained_on(tiny_duffing, tmp_path, capsys):
    """cert-mppi evaluate (issue 19): the held-out error of an artifact on a given dataset, the same record
    as the library call, and a clear error for a window longer than the trajectories."""
    from cert_mppi_ros.neural.pipeline import evaluate_artifact, train_neural
    from cert_mppi_ros.neural.training import load_config

    config = load_config(None, "residual", {"epochs": 1, "batch_size": 16, "horizon": 5, "stride": 5,
                                            "eval_horizon": 20, "val_fraction": 0.34, "hidden": [8]})  # fmt: skip
    trained = train_neural("residual", "duffing", tiny_duffing, tmp_path, config, name="r", progress=False)
    other = tmp_path / "other"
    args = ["dataset", "--benchmark", "duffing", "--trajectories", "3", "--duration", "2", "--seed", "5"]
    assert main([*args, "--out", str(other), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(trained.path), "--data", str(other), "--horizon", "40", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record == evaluate_artifact(trained.path, other, 40)
    assert record["windows"] == 3 * 4 and record["horizon_steps"] == 40  # 100 steps: starts 0, 20, 40, 60
    assert record["artifact"]["model"] == "residual" and len(record["prediction"]["final"]) == 2
    assert main(["evaluate", str(tmp_path / "r"), "--data", str(other), "--horizon", "40"]) == 0
    assert "nominal  RMSE one-step" in capsys.readouterr().out
    assert main(["evaluate", str(trained.path), "--data", str(other), "--horizon", "500"]) == 2
    assert "horizon=500 steps is longer than the trajectories" in capsys.readouterr().err
