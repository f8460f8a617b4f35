"""Two-episode smoke runs of each experiment: tables, figures, resumable CSV, determinism."""

import csv

import pytest

from cert_mppi_ros.cli.main import main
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


@pytest.mark.parametrize(
    ("name", "figures", "families"),
    [
        ("tracking", ["fig2_tracking.png"], {"b1"}),
        ("duffing", ["fig3_duffing.png"], {"b2_sweep"}),
        ("table", [], {"b1", "b2"}),
        ("ablation", ["fig4_ablation.png"], {"b1"}),
    ],
)
def test_experiment_smoke_run_writes_table_and_figures(tmp_path, name, figures, families):
    args = ["experiment", name, *SMOKE, "--amplitudes", "0", "1", "--out", str(tmp_path)]
    assert main(args) == 0
    report = (tmp_path / "results.md").read_text()
    assert "| Vanilla NODE |" in report and "paper B1" in report
    for figure in figures:
        assert (tmp_path / figure).read_bytes()[:4] == b"\x89PNG"
        assert f"]({figure})" in report
    episodes = rows(tmp_path / "episodes.csv")
    assert {r["experiment"] for r in episodes} == families
    assert all(r["seed"] in {"0", "1"} for r in episodes)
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
    assert {r["seed"] for r in rows(tmp_path / "episodes.csv")} == {"0"}
    # a second run with another budget into the same CSV: the report counts only its own 4 episodes
    other = [a if a != "32" else "16" for a in sweep]
    assert main(other) == 0
    assert len(rows(tmp_path / "episodes.csv")) == 8
    assert "(4 episodes)" in (tmp_path / "results.md").read_text()
