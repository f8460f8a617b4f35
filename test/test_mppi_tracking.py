"""Closed-loop tracking with the lockstep simulator, and the ``track`` / ``bench mppi`` commands."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from cert_mppi_ros.cli.main import main
from cert_mppi_ros.core.paths import ReferencePath
from cert_mppi_ros.mppi import MppiController, default_config, default_cost, scenario_reference
from cert_mppi_ros.mppi.metrics import lateral_deviation, tracking_metrics
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.scenario import Schedule, TrackingScenario, duffing_scenario
from cert_mppi_ros.plants.simulate import run_closed_loop


def test_straight_line_is_tracked_with_small_error() -> None:
    path = ReferencePath.from_waypoints(np.array([[0.0, 0.0], [80.0, 0.0]]))
    scenario = TrackingScenario(
        benchmark="bicycle",
        duration=5.0,
        extrinsic=Schedule.constant([0.6, 2.0]),
        initial_state=np.array([0.0, 0.6, 0.0, 8.0]),  # 0.6 m to the left of the line
        path=path,
        speed=8.0,
    )
    plant = make_plant("bicycle")
    config = default_config("bicycle", samples=200, horizon=1.0, seed=0)
    controller = MppiController(
        plant, default_cost("bicycle"), config, reference=scenario_reference(scenario)
    )
    result = run_closed_loop(plant, scenario, controller)
    lateral = lateral_deviation(scenario, result)
    late = result.times >= 2.5
    assert abs(lateral[0]) == pytest.approx(0.6)
    # MPPI with M=200 hovers a few cm around the line (sampling noise); the 0.6 m offset is gone.
    assert np.sqrt(np.mean(lateral[late] ** 2)) < 0.1, lateral[late]
    assert abs(lateral[-1]) < 0.15
    assert np.abs(result.states[late, 3] - 8.0).max() < 0.3
    metrics = tracking_metrics(scenario, result)
    assert metrics["controller_calls"] == 100
    assert np.isfinite(result.controls).all()


def test_duffing_reference_is_tracked() -> None:
    scenario = duffing_scenario(duration=6.0)
    plant = make_plant("duffing")
    config = default_config("duffing", samples=200, horizon=1.0, seed=1)
    controller = MppiController(
        plant, default_cost("duffing"), config, reference=scenario_reference(scenario)
    )
    result = run_closed_loop(plant, scenario, controller)
    error = result.states[:, 0] - result.reference[:, 0]
    assert np.sqrt(np.mean(error[result.times >= 2.0] ** 2)) < 0.05
    assert np.abs(result.controls).max() <= 3.0


def _run_cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_track_command_on_a_waypoint_file_with_schedules(tmp_path, capsys) -> None:
    csv = tmp_path / "line.csv"
    csv.write_text("x,y\n0,0\n20,0\n40,2\n")
    plot = tmp_path / "track.png"
    code, out, err = _run_cli(
        capsys,
        [
            "track",
            "--path", str(csv),
            "--speed", "8",
            "--friction", "0:0.9;1:0.3",
            "--wind", "0:2;0.5:-2",
            "--duration", "2",
            "--model", "plant",
            "--samples", "64",
            "--horizon", "0.6",
            "--no-compile",
            "--quiet",
            "--json",
            "--plot", str(plot),
        ],
    )  # fmt: skip
    assert code == 0, err
    metrics = json.loads(out)
    assert metrics["controller_calls"] == 40
    assert 0 <= metrics["lateral_rmse_m"] < 0.5
    assert metrics["statuses"] == {"ok": 40}
    assert plot.stat().st_size > 10_000


def test_track_command_duffing_text_output(capsys) -> None:
    code, out, err = _run_cli(
        capsys,
        ["track", "--benchmark", "duffing", "--model", "nominal,plant", "--samples", "32", "--horizon", "0.4",
         "--duration", "1", "--amplitude", "0:0.5", "--no-compile", "--quiet"],
    )  # fmt: skip
    assert code == 0, err
    assert out.count("position RMSE") == 2 and "model nominal" in out and "model plant" in out


def test_track_command_rejects_bad_schedules(capsys) -> None:
    code, _, err = _run_cli(capsys, ["track", "--friction", "0:2.0", "--model", "plant", "--quiet"])
    assert code == 2 and "mu=2.0" in err
    code, _, err = _run_cli(capsys, ["track", "--benchmark", "duffing", "--friction", "0:0.5", "--quiet"])
    assert code == 2 and "bicycle" in err


@pytest.mark.slow  # torch.compile of the peer's dynamics: ~30 s
def test_bench_mppi_reports_ours_and_pytorch_mppi(capsys) -> None:
    code, out, err = _run_cli(
        capsys,
        ["bench", "mppi", "--model", "plant", "--samples", "64", "--horizon", "0.2", "--steps", "3",
         "--warmup", "1", "--peer-steps", "2", "--no-compile", "--json"],
    )  # fmt: skip
    assert code == 0, err
    report = json.loads(out)
    assert report["ours"]["steps"] == 3 and report["ours"]["median_ms"] > 0
    assert report["pytorch_mppi"]["steps"] == 2
    assert report["speedup"] == pytest.approx(
        report["pytorch_mppi"]["median_ms"] / report["ours"]["median_ms"]
    )
    assert report["threads"] >= 1 and report["problem"]["rollout_steps"] == 10
    compiled = report["pytorch_mppi_compiled"]  # the peer with torch.compile on its dynamics
    assert compiled["steps"] == 2 and compiled["mode"] == "torch.compile(dynamics)"
    assert report["speedup_compiled"] == pytest.approx(compiled["median_ms"] / report["ours"]["median_ms"])
    assert {"median_le_4ms", "max_le_10ms"} <= set(report["goals"])
    assert report["prefetch_noise"] is True and report["period_ms"] == 0


def test_bench_mppi_paces_its_steps_and_can_draw_inside_the_step(capsys) -> None:
    argv = ["bench", "mppi", "--model", "plant", "--samples", "64", "--horizon", "0.2", "--steps", "3",
            "--warmup", "1", "--no-compile", "--no-peer", "--json"]  # fmt: skip
    start = time.perf_counter()
    code, out, err = _run_cli(capsys, [*argv, "--period-ms", "150", "--no-prefetch"])
    elapsed = time.perf_counter() - start
    assert code == 0, err
    report = json.loads(out)
    assert report["prefetch_noise"] is False and report["period_ms"] == 150
    assert elapsed >= 4 * 0.15  # 1 warm-up + 3 timed steps, one every 150 ms
    code, out, err = _run_cli(capsys, [*argv, "--period-ms", "-1"])
    assert code != 0 and "--period-ms -1" in err


def test_bench_mppi_at_a_real_time_priority_says_so_or_refuses() -> None:
    """``--realtime-priority`` (in a child process: the policy would outlive the call in this one)."""
    import subprocess
    import sys

    argv = [sys.executable, "-m", "cert_mppi_ros.cli.main", "bench", "mppi", "--model", "plant",
            "--samples", "32", "--horizon", "0.1", "--steps", "2", "--warmup", "1", "--no-compile",
            "--no-peer", "--realtime-priority", "1", "--json"]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    if done.returncode == 0:
        report = json.loads(done.stdout)
        assert report["scheduling"].startswith("SCHED_FIFO 1 (") and report["ours"]["steps"] == 2
    else:  # no CAP_SYS_NICE here: a one-line refusal naming the option
        assert done.returncode == 2, done.stderr
        assert "--realtime-priority 1: SCHED_FIFO 1 not applied" in done.stderr
