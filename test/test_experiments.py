"""Two-episode smoke runs of each experiment: tables, figures, resumable CSV, determinism."""

import csv

import numpy as np
import pytest

from cert_mppi_ros.cli.main import main
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.experiments import episodes
from cert_mppi_ros.experiments.episodes import episode_scenario, run_episode
from cert_mppi_ros.experiments.runner import EpisodeTask

SMOKE = [
    "--episodes",
    "2",
    "--samples",
    "32",
    "--bicycle-duration",
    "2",
    "--duffing-duration",
    "2",
    "--workers",
    "1",
]


def rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "figures", "families"),
    [
        ("tracking", ["fig2_tracking.png"], {"b1"}),
        ("duffing", ["fig3_duffing.png"], {"b2_estimation"}),
        ("table", [], {"b1", "b2"}),
        ("ablation", ["fig4_ablation.png"], {"b1"}),
    ],
)
def test_experiment_smoke_run_writes_table_and_figures(tmp_path, name, figures, families):
    args = ["experiment", name, *SMOKE, "--amplitudes", "0", "1", "--out", str(tmp_path)]
    assert main(args) == 0
    report = (tmp_path / "results.md").read_text()
    assert "| Vanilla NODE (unconstrained) |" in report and "paper B1" in report
    assert "Nominal bicycle + ICODE residual (paper: CSODE-ICODE-MPPI)" in report
    for figure in figures:
        assert (tmp_path / figure).read_bytes()[:4] == b"\x89PNG"
        assert f"]({figure})" in report
    episodes = rows(tmp_path / "episodes.csv")
    assert {r["experiment"] for r in episodes} == families
    assert all(r["seed"] in {"0", "1"} for r in episodes)
    if name == "duffing":  # 4 methods x 2 amplitudes x 2 integrators, each over 2 held-out trajectories
        assert len(episodes) == 16 and {r["trajectories"] for r in episodes} == {"2"}
        assert "Fig. 3b" not in report  # the closed-loop sweep runs only with --sweep-episodes
    if name == "ablation":
        assert "Proposition 2" in report and "median" in report
    # resumable: a second run finds every episode done and adds nothing
    assert main(args) == 0
    assert len(rows(tmp_path / "episodes.csv")) == len(episodes)


def test_episode_is_a_pure_function_of_task():
    task = EpisodeTask("b1", "koopman", 3, {"benchmark": "bicycle", "samples": 16, "duration": 1.0})
    first, second = run_episode(task), run_episode(task)
    assert first["lateral_rmse_m"] == second["lateral_rmse_m"]
    other = run_episode(EpisodeTask("b1", "koopman", 4, task.params))
    assert other["lateral_rmse_m"] != first["lateral_rmse_m"]
    # the process reuses its controller (reseeded): after another seed, and built afresh, the same metrics
    assert run_episode(task)["lateral_rmse_m"] == first["lateral_rmse_m"]
    episodes._CONTROLLERS.clear()
    fresh = run_episode(task)
    for key in ("lateral_rmse_m", "lateral_max_m", "cost_variance_mean"):
        assert fresh[key] == first[key]


def test_episode_scenarios_are_seeded_and_in_range():
    a, b = episode_scenario("bicycle", 5, {}), episode_scenario("bicycle", 5, {})
    assert (a.extrinsic.values == b.extrinsic.values).all()
    mu_before, mu_after = a.extrinsic.values[:, 0]
    assert 0.8 <= mu_before <= 0.9 and 0.3 <= mu_after <= 0.4
    assert a.extrinsic.times[1] == 5.0
    duffing = episode_scenario("duffing", 2, {"amplitude": 0.7})
    assert duffing.extrinsic.values[0, 0] == 0.7


def test_bad_experiment_arguments_exit_2(tmp_path, capsys):
    assert main(["experiment", "table", "--episodes", "0", "--out", str(tmp_path)]) == 2
    assert "episodes=0" in capsys.readouterr().err
    assert (
        main(["experiment", "duffing", "--amplitudes", "1.5", "--episodes", "1", "--out", str(tmp_path)]) == 2
    )


def test_sweep_episodes_and_the_report_shows_only_what_was_asked(tmp_path):
    sweep = [
        "experiment",
        "duffing",
        *SMOKE,
        "--sweep-episodes",
        "1",
        "--amplitudes",
        "0.5",
        "--out",
        str(tmp_path),
    ]
    assert main(sweep) == 0
    first = rows(tmp_path / "episodes.csv")
    closed_loop = [r for r in first if r["experiment"] == "b2_sweep"]
    assert len(closed_loop) == 4 and {r["seed"] for r in closed_loop} == {"0"}
    assert len(first) == 4 + 8  # and the 8 estimation tasks (4 methods x 2 integrators)
    report = (tmp_path / "results.md").read_text()
    assert "Fig. 3b" in report and "fig3b_duffing_tracking.png" in report
    # a second run with another MPPI budget into the same CSV: the closed-loop episodes run anew, the
    # estimation tasks (no MPPI) are shared, and the report counts only this run's 12 rows
    other = [a if a != "32" else "16" for a in sweep]
    assert main(other) == 0
    assert len(rows(tmp_path / "episodes.csv")) == 16
    assert "(12 episodes)" in (tmp_path / "results.md").read_text()


def test_estimation_error_is_seeded_and_measures_the_model():
    from cert_mppi_ros.experiments import estimation

    first = estimation.prediction_rmse("duffing", "koopman", 0.5, 3, duration=4.0)
    again = estimation.prediction_rmse("duffing", "koopman", 0.5, 3, duration=4.0)
    assert first.shape == (3,) and (first == again).all() and (first > 0).all()
    # the nominal plant (the "w/o ICODE" model) is the simulator at a_w = 0, integrated with the same RK4:
    # its error is rounding only when there is no forcing, and the forcing's whole effect at a_w = 1
    exact = estimation.prediction_rmse("duffing", "no_icode", 0.0, 3, duration=4.0)
    blind = estimation.prediction_rmse("duffing", "no_icode", 1.0, 3, duration=4.0)
    assert exact.max() < 1e-4 and blind.min() > 100 * exact.max()
    euler = estimation.prediction_rmse("duffing", "no_icode", 0.0, 3, duration=4.0, integrator="euler")
    assert euler.min() > 10 * exact.max()  # Euler's discretization error is counted with integrator="euler"


def test_a_second_sweep_into_the_same_csv_is_refused_while_the_first_runs(tmp_path):
    import os

    from cert_mppi_ros.core.errors import ConfigError
    from cert_mppi_ros.experiments.runner import run_sweep

    csv_file = tmp_path / "episodes.csv"
    lock = tmp_path / ".episodes.csv.lock"
    task = EpisodeTask("x", "m", 0, {})
    lock.write_text(str(os.getpid()))  # a live holder
    with pytest.raises(ConfigError, match=f"being written by process {os.getpid()}"):
        run_sweep([task], _constant_episode, csv_file, workers=1)
    lock.write_text("999999999")  # a holder that is gone: its lock is taken over, and released after
    assert [r["value"] for r in run_sweep([task], _constant_episode, csv_file, workers=1)] == ["1"]
    assert not lock.exists()


def _constant_episode(task):
    return {"value": 1}


def test_the_ray_backend_refuses_clearly_without_ray_and_an_unknown_backend(tmp_path, monkeypatch):
    import sys

    from cert_mppi_ros.core.errors import ConfigError
    from cert_mppi_ros.experiments.runner import run_sweep

    task = EpisodeTask("x", "m", 0, {})
    monkeypatch.setitem(sys.modules, "ray", None)  # ray not installed
    with pytest.raises(ConfigError, match="optional dependency ray"):
        run_sweep([task], _constant_episode, tmp_path / "a.csv", workers=1, backend="ray")
    with pytest.raises(ConfigError, match="backend='dask' is unknown"):
        run_sweep([task], _constant_episode, tmp_path / "b.csv", backend="dask")


@pytest.mark.slow
def test_the_ray_backend_gives_the_process_pools_rows(tmp_path):
    """Real monitor episodes (tiny MPPI) on a local Ray cluster of 2 CPUs and on the process pool: the same
    rows, bit for bit, but for the wall time (skipped where ray does not import: an optional dependency)."""
    pytest.importorskip("ray")
    from cert_mppi_ros.experiments import monitor

    rows = {}
    for backend in ("process", "ray"):
        out = tmp_path / backend
        params = monitor.episode_params(out, 32, 0.5, 1.0, False, None)
        params["trace_dir"] = str(tmp_path / "traces")  # the same task keys for both backends
        found = monitor.run_episodes({"nominal": [3, 4], "steering_gain": [3]}, out, params, 2, backend)
        rows[backend] = sorted(({k: v for k, v in r.items() if k != "wall_s"} for r in found), key=str)
    assert len(rows["ray"]) == 3 and rows["ray"] == rows["process"]


def test_several_experiments_in_one_invocation_share_one_report(tmp_path):
    tiny = ["--episodes", "1", "--samples", "16", "--bicycle-duration", "1", "--duffing-duration", "2"]
    assert (
        main(
            [
                "experiment",
                "table",
                "duffing",
                *tiny,
                "--amplitudes",
                "0",
                "--workers",
                "1",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    report = (tmp_path / "results.md").read_text()
    assert "## Table I" in report and "## Fig. 3: Duffing position (q) estimation" in report
    assert "table" in report.split("Wall time of this invocation:")[1].split("\n")[0]
    assert {r["experiment"] for r in rows(tmp_path / "episodes.csv")} == {"b1", "b2", "b2_estimation"}


def test_report_only_runs_nothing_and_says_how_much_is_done(tmp_path, capsys):
    tiny = ["--samples", "16", "--bicycle-duration", "1", "--workers", "1", "--out", str(tmp_path)]
    assert main(["experiment", "tracking", "--episodes", "1", *tiny]) == 0
    assert main(["experiment", "tracking", "--episodes", "3", *tiny, "--report-only"]) == 0
    assert "5 of the 15 tasks of this command are done" in capsys.readouterr().out  # 5 bicycle methods
    assert len(rows(tmp_path / "episodes.csv")) == 5  # nothing ran
    assert "(n=1)" in (tmp_path / "results.md").read_text()


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_table_one_reads_the_certificate_through_the_monitors_check(benchmark):
    """Koopman+ISS's LMI column is the monitor's own check of the shipped certificate (issue 15, item 7);
    methods without a certificate say so."""
    from cert_mppi_ros.certify.certificate import load_certificate
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR
    from cert_mppi_ros.experiments.methods import certificate_status, get_method, method_file

    method = get_method(benchmark, "koopman_iss")
    status = certificate_status(benchmark, method)
    cert = load_certificate(SHIPPED_MODELS_DIR / method.certificate, method_file(method))
    assert status == {"lmi": "feasible", "kind": "ISS LMI", "gamma": pytest.approx(cert.gamma)}
    assert certificate_status(benchmark, get_method(benchmark, "koopman")) == {"lmi": "none"}
    full = certificate_status(benchmark, get_method(benchmark, "csode_icode_mppi"))
    if benchmark == "bicycle":  # the residual's rollout-model certificate, re-derived from its weights
        assert full["lmi"] == "feasible" and full["kind"] == "rollout" and full["gamma"] > 0
    else:
        assert full == {"lmi": "none"}  # no rollout certificate is shipped for the Duffing residual
    if benchmark == "bicycle":  # the pose-frame model: the ISS certificate of its speed block, re-derived
        pose = certificate_status(benchmark, get_method(benchmark, "koopman_pose"))
        assert pose["lmi"] == "feasible" and pose["kind"] == "ISS speed block" and pose["gamma"] > 0
    else:
        with pytest.raises(ConfigError, match="not defined for benchmark='duffing'"):
            get_method(benchmark, "koopman_pose")


def test_a_wrong_pose_model_fails_its_table_one_certificate(tmp_path):
    """The certificate column is about the model that runs: a pose model with a faster-growing speed block
    (its self-coupling scaled by 1.05) beside the shipped certificate is reported infeasible (the certificate
    is bound to the shipped model's sha256; test_koopman_pose shows the re-derivation fails as well)."""
    import shutil

    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR
    from cert_mppi_ros.experiments.methods import certificate_status, get_method
    from cert_mppi_ros.koopman import KoopmanModel

    method = get_method("bicycle", "koopman_pose")
    model = KoopmanModel.load(SHIPPED_MODELS_DIR / method.file)
    arrays = {"A": model.A.copy()}
    speed = model.metadata["invariant_features"]
    arrays["A"][np.ix_(speed, speed)] *= 1.05
    wrong = KoopmanModel(
        arrays["A"], model.B, model.E, model.dictionary, model.disturbance_map, model.dt,
        process_cov=model.Q, measurement_cov=model.R, control_low=model.control_low,
        control_high=model.control_high, metadata=model.metadata, cross=model.F, coupling=model.K,
        frame=model.frame,
    )  # fmt: skip
    wrong.save(tmp_path / method.file)
    shutil.copy(SHIPPED_MODELS_DIR / method.certificate, tmp_path / method.certificate)
    assert certificate_status("bicycle", method, tmp_path)["lmi"] == "infeasible"
