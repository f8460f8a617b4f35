"""`cert-mppi paper`: the paper-scale pipeline, run end to end at a tiny scale."""

import json
import shlex

import numpy as np
import pytest

from cert_mppi_ros.cli.main import build_parser, main
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.experiments.methods import ABLATIONS, get_method, is_available, methods_of
from cert_mppi_ros.experiments.pipeline import PaperScale, build_stages, find_train_config

# 16 trajectories: the paper configuration holds out 1/16 of them for validation
TINY = ["--trajectories", "16", "--test-trajectories", "3", "--duration", "4", "--epochs", "1"]
# a few eager optimizer steps: the paper's budget (250 compiled steps of 1024 windows per epoch) cost 50-150 s
# per training stage at this size; compiled training is tested in test_neural_models
TINY_TRAINING = ["--train-set", "steps_per_epoch=4", "--train-set", "compile=false"]
TINY_EXPERIMENT = ["--episodes", "1", "--samples", "32", "--horizon", "0.2", "--bicycle-duration", "2"]
TINY_EXPERIMENT += ["--duffing-duration", "2", "--amplitudes", "0", "1", "--workers", "1"]


def test_every_stage_is_a_valid_cert_mppi_command(tmp_path):
    stages = build_stages(tmp_path, PaperScale(), find_train_config(None))
    parser = build_parser()
    for stage in stages:
        parser.parse_args(list(stage.argv))  # exits (SystemExit) on an invalid command
    commands = [shlex.join(s.argv) for s in stages]
    assert sum("--trajectories 8000 --duration 30" in c for c in commands) == 2
    assert sum("--trajectories 500 --duration 30" in c for c in commands) == 2
    assert commands[-1].startswith(f"experiment all --episodes 500 --models {tmp_path / 'models'}")
    assert all("train_paper.yaml" in c for c in commands if c.startswith(("train node", "train residual")))


@pytest.mark.slow
def test_paper_run_trains_every_method_and_resumes(tmp_path, capsys):
    out = tmp_path / "paper"
    args = ["paper", "--out", str(out), *TINY, *TINY_TRAINING, *TINY_EXPERIMENT, "--jobs", "2"]
    assert main(args) == 0
    models = out / "models"
    # every method of the experiments, and every ablation variant, finds its artifact in OUT/models
    for benchmark in ("bicycle", "duffing"):
        for name in methods_of(benchmark):
            assert is_available(get_method(benchmark, name), models)
    assert all(is_available(method, models) for method in ABLATIONS.values())
    no_bundle = json.loads((models / "ablation" / "icode_bicycle.json").read_text())
    assert no_bundle["config"]["bundle_weight"] == 0.0
    assert "--set" in no_bundle["training"]["command"]
    assert "steps_per_epoch=4" in no_bundle["training"]["command"]
    assert no_bundle["config"]["steps_per_epoch"] == 4 and no_bundle["config"]["compile"] is False
    assert no_bundle["training"]["data"]["spec"]["trajectories"] == 16
    bundle = json.loads((models / "icode_bicycle.json").read_text())
    assert bundle["config"]["bundle_weight"] > 0.0
    log = json.loads((out / "pipeline.json").read_text())
    assert len(log) == 16 and all(r["status"] == "done" for r in log)
    # the full pipeline's row carries the rollout-model certificate of the residual trained here
    cert = json.loads((models / "residual_bicycle.rollout.cert.json").read_text())
    residual = json.loads((models / "residual_bicycle.json").read_text())
    assert cert["model_sha256"] == residual["weights"]["sha256"]
    report = (out / "experiments" / "results.md").read_text()
    assert f"--models {models}" in report and "| Koopman EDMD + ISS (ridge until feasible) |" in report
    with np.load(models / "koopman_bicycle.npz") as data:
        assert json.loads(str(data["metadata"]))["train_pairs"] == 16 * 200
    # a second run skips every stage that has its artifact; the experiment resumes from its CSV
    capsys.readouterr()
    assert main(args) == 0
    log = json.loads((out / "pipeline.json").read_text())
    assert [r["status"] for r in log[16:-1]] == ["skipped"] * 15 and log[-1]["status"] == "done"
    # other sizes into the same directory are refused, naming the stage and both commands
    assert main(["paper", "--out", str(out), *TINY[:-2], "--trajectories", "32", "--phases", "data"]) == 2
    err = capsys.readouterr().err
    assert "stage 'dataset bicycle train'" in err and "--trajectories 32" in err


@pytest.mark.slow
def test_a_failing_stage_stops_the_pipeline_and_names_its_log(tmp_path, capsys):
    # 8 trajectories cannot be split 1/16 for validation: the training stages fail, the data stays
    out = tmp_path / "paper"
    argv = ["paper", "--out", str(out), "--trajectories", "8", "--test-trajectories", "2", "--duration", "2"]
    assert main([*argv, "--epochs", "1", "--phases", "data", "fit"]) == 2
    err = capsys.readouterr().err
    assert "residual bicycle (exit 2, log " in err
    assert "val_fraction" in (out / "logs" / "residual_bicycle.log").read_text()
    log = json.loads((out / "pipeline.json").read_text())
    assert {r["stage"] for r in log if r["status"] == "done"} >= {
        "dataset bicycle train",
        "koopman koopman_duffing",
    }
    assert not (out / "experiments").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--trajectories", "0"], "trajectories=0"),
        (["--jobs", "0"], "jobs=0"),
        (["--train-config", "nope.yaml"], "train-config='nope.yaml'"),
        (["--phases", "nope"], "phases ['nope']"),
        (["--train-set", "steps_per_epoch"], "--train-set 'steps_per_epoch': expected KEY=VALUE"),
        (["--train-set", "no_such_option=1"], "no_such_option"),
    ],
)
def test_bad_paper_arguments_exit_2(tmp_path, capsys, argv, message):
    assert main(["paper", "--out", str(tmp_path / "p"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_experiment_models_must_be_a_directory(tmp_path, capsys):
    assert main(["experiment", "table", "--models", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "models=" in capsys.readouterr().err


def test_train_set_overrides_are_checked(tmp_path, capsys):
    base = ["train", "residual", "--benchmark", "duffing", "--data", str(tmp_path), "--out", str(tmp_path)]
    assert main([*base, "--set", "bundle_weight"]) == 2
    assert "--set 'bundle_weight': expected KEY=VALUE" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="unknown training option"):
        from cert_mppi_ros.cli.train_neural import parse_overrides
        from cert_mppi_ros.neural.training import load_config

        load_config(None, "residual", parse_overrides(["no_such_option=1"]))
