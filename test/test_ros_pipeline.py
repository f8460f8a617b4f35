"""The whole pipeline as separate processes over DDS: demo -> bag -> replay; bad models and inputs.

A tiny Koopman model with its estimator certificate is fitted once per session (seconds), so these tests
do not depend on the shipped models.
"""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import numpy as np
import pytest

from cert_mppi_ros.data.bag import bag_info
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import (
    odometry_from_state,
    status_level,
    status_values,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.episode import DemoConfig, run_demo
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe
from cert_mppi_ros.rostools.replay import replay_bag

pytestmark = pytest.mark.ros
_offsets = itertools.count(71)
# how long six node processes starting at once may take to report: each imports torch and loads its model;
# on a slow 2-core VM that took over 30 s. A wait for start-up, not a claim about the nodes' speed.
STARTUP_S = 180.0


def _fit_koopman(directory: Path, regularization: float, name: str = "koopman_test.npz") -> Path:
    from cert_mppi_ros.certify.certificate import certify_model, write_certificate
    from cert_mppi_ros.data.dataset import DatasetSpec, generate_dataset
    from cert_mppi_ros.koopman.training import KoopmanConfig, KoopmanFitter

    data = directory / "data"
    if not data.exists():
        generate_dataset(DatasetSpec("bicycle", 24, 6.0, seed=0), data, progress=False)
    fitter = KoopmanFitter(
        data, KoopmanConfig(dictionary="polynomial", degree=2, eval_trajectories=4), progress=False
    )
    path = fitter.fit(regularization=regularization).save(directory / name)
    cert = certify_model(fitter.fit(regularization=regularization), "estimator")
    assert cert.feasible, cert.message
    write_certificate(cert, path)
    return path


@pytest.fixture(scope="module")
def koopman(tmp_path_factory):
    return _fit_koopman(tmp_path_factory.mktemp("koopman"), 1e-8)


def _statuses(diags, name):
    return [s for _, a in diags for s in a.status if is_node_status(s.name, name)]


def test_demo_bag_replays_exactly_and_a_changed_model_fails_the_replay(koopman, tmp_path):
    model_dir = tmp_path / "models"
    model_dir.mkdir()
    model = model_dir / "koopman_test.npz"
    shutil.copy(koopman, model)
    shutil.copy(koopman.with_name("koopman_test.estimator.cert.json"), model_dir)
    bag = tmp_path / "bags" / "run"
    config = DemoConfig(
        duration=3.0,
        algorithm="mppi",
        bag=bag,
        timeout=120.0,
        domain_id=domain_id_for(offset=next(_offsets) * 7),
        plot=True,
        overrides={
            "estimator": {"model_path": str(model)},
            "certificate_monitor": {"models": [str(model)], "info_models": []},
            # eager (the demo's default compiles: ~20 s that this test does not need)
            "controller": {"model": "plant", "samples": 256, "compile": False},
        },
    )
    summary = run_demo(config)
    assert summary["ok"], summary["text"]
    assert summary["steps"] == 151 and bag_info(bag).complete
    assert summary["lateral_rmse_m"] < 0.5
    assert max(summary["estimate_rmse"][:2]) < 0.1  # filtered below the 0.1 m measurement noise
    assert summary["controller"]["mode"] == "nominal" and int(summary["controller"]["calls"]) == 61
    assert float(summary["controller"]["compute_ms_median"]) > 0
    assert summary["monitor"]["level"] == "OK", summary["monitor"]
    assert (tmp_path / "bags" / "run.png").is_file() and (tmp_path / "bags" / "run.summary.json").is_file()

    report = replay_bag(bag, log_dir=tmp_path / "replay1", domain_id=domain_id_for(offset=next(_offsets) * 7))
    assert report.ok, report.text()
    assert [c.compared for c in report.comparisons] == [151, 151, 151, 61]

    # a re-identified model (other regularization) at the same path: the replay must fail, readably
    _fit_koopman(model_dir, 1e-2)
    report = replay_bag(bag, log_dir=tmp_path / "replay2", domain_id=domain_id_for(offset=next(_offsets) * 7))
    text = report.text()
    assert not report.ok
    assert "CHANGED" in text and "first divergence at t=" in text, text
    assert "recorded" in text and "replayed" in text


def test_bad_models_and_inputs_leave_every_node_up_and_reported(koopman, tmp_path):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip file at all")
    # a certificate that does not match its model: the model file was re-identified after certification
    mismatched = tmp_path / "mismatch" / "koopman_test.npz"
    mismatched.parent.mkdir()
    shutil.copy(koopman.with_name("koopman_test.estimator.cert.json"), mismatched.parent)
    _fit_koopman(tmp_path / "mismatch_fit", 1e-3)
    shutil.copy(tmp_path / "mismatch_fit" / "koopman_test.npz", mismatched)
    weights = tmp_path / "residual_bad"
    (weights.with_suffix(".json")).write_text('{"format": "cert_mppi_ros.neural", "truncated')
    weights.with_suffix(".safetensors").write_bytes(b"\x00" * 7)

    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        estimates = probe.subscribe(topics.ESTIMATE)
        launch.start("estimator", {"model_path": str(corrupt), "use_sim_time": True}, name="estimator_bad")
        launch.start("estimator", {"model_path": str(koopman), "use_sim_time": True})
        launch.start(
            "certificate_monitor", {"models": [str(mismatched)], "info_models": [], "use_sim_time": True}
        )
        launch.start(
            "certificate_monitor",
            {
                "models": [str(koopman)],
                "info_models": [str(weights.with_suffix(".json"))],
                "use_sim_time": True,
            },
            name="monitor_info",
        )
        launch.start(
            "controller",
            {"model": "residual", "model_path": str(weights.with_suffix(".json")), "use_sim_time": True},
        )
        # a model trained for another vehicle: the shipped residual (wheelbase 2.5 m) on a 2.7 m car
        launch.start(
            "controller",
            {"model": "residual", "wheelbase": 2.7, "use_sim_time": True},
            name="controller_wheelbase",
        )

        def status_of(name):
            found = _statuses(diags, name)
            return found[-1] if found else None

        assert probe.spin_until(
            lambda: all(
                status_of(n) is not None for n in ("estimator_bad", "estimator", "certificate_monitor")
            ),
            STARTUP_S,
            launch.check_alive,
        )
        bad = status_of("estimator_bad")
        assert status_level(bad) == "ERROR" and "no model" in bad.message and "corrupt.npz" in bad.message
        monitor = status_of("certificate_monitor")
        assert status_level(monitor) == "ERROR" and "sha256" in monitor.message, monitor.message
        assert probe.spin_until(lambda: status_of("monitor_info") is not None, STARTUP_S)
        info = status_of("monitor_info")
        assert status_level(info) == "WARN" and "residual_bad" in info.message, info.message

        # the controller cannot load its model: it keeps running, in safe mode once it has a reference
        from cert_mppi_ros.core.paths import double_lane_change
        from cert_mppi_ros.ros.conversions import path_from_points

        path = double_lane_change(100.0)
        probe.publisher(topics.REFERENCE_PATH).publish(
            path_from_points(np.stack([path.x, path.y], -1), 0, "odom", headings=path.heading)
        )
        for name in ("controller", "controller_wheelbase"):  # a corrupt model; one for another vehicle
            assert probe.spin_until(
                lambda name=name: (
                    status_of(name) is not None
                    and "nominal controller unavailable" in status_of(name).message
                ),
                STARTUP_S,
                launch.check_alive,
            ), status_of(name)
            assert status_level(status_of(name)) == "ERROR", status_of(name).message
        refused = status_of("controller_wheelbase")
        assert "wheelbase=2.5 (this node: 2.7)" in refused.message, refused.message

        # the estimator: NaN, wrong frame, stale and out-of-order measurements are dropped and reported
        state = np.array([0.0, 0.0, 0.0, 10.0])
        for topic in (topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC):
            assert probe.wait_for_subscribers(topic, 2, 10)

        def step(k, measured, frame="odom"):
            probe.publisher(topics.EXTRINSIC).publish(
                vector_from_array([0.9, 3.0], k * 20_000_000, "extrinsic")
            )
            probe.publisher(topics.CONTROL_APPLIED).publish(
                vector_from_array([0.0, 0.0], k * 20_000_000, "base_link")
            )
            probe.publisher(topics.ODOM_MEASURED).publish(
                odometry_from_state(measured, k * 20_000_000, "bicycle", frame_id=frame)
            )

        step(0, state)
        step(1, state + [0.2, 0, 0, 0])
        assert probe.spin_until(lambda: len(estimates) >= 2, 10, launch.check_alive)
        nan_msg = odometry_from_state(state, 2 * 20_000_000, "bicycle")
        nan_msg.twist.twist.linear.x = float("inf")
        probe.publisher(topics.ODOM_MEASURED).publish(nan_msg)
        step(3, state, frame="map")
        step(1, state)  # out of order
        want = ("dropped_non_finite", "dropped_frame_id", "dropped_out_of_order")
        assert probe.spin_until(
            lambda: (
                status_of("estimator") is not None
                and all(k in status_values(status_of("estimator")) for k in want)
            ),
            10,
            launch.check_alive,
        ), status_of("estimator")
        assert len(estimates) == 2
        step(4, state)  # a gap (steps 2 and 3 were dropped): re-initialized at the measurement, and said so
        assert probe.spin_until(lambda: len(estimates) >= 3, 10, launch.check_alive)
        np.testing.assert_allclose(
            [estimates[-1][1].pose.pose.position.x, estimates[-1][1].twist.twist.linear.x],
            [0.0, 10.0],
            atol=1e-9,
        )
        for node in launch.nodes.values():
            assert node.alive(), node.name


def test_residual_beyond_the_iss_bound_is_an_error_and_the_controller_falls_back(koopman, tmp_path):
    from cert_mppi_ros.core.paths import double_lane_change
    from cert_mppi_ros.ros.conversions import path_from_points

    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        status = probe.subscribe(topics.CERTIFICATE_STATUS)
        commands = probe.subscribe(topics.COMMAND)
        launch.start(
            "certificate_monitor",
            {"models": [str(koopman)], "info_models": [], "window": 5, "violations": 3, "use_sim_time": True},
        )
        launch.start(
            "controller",
            {
                "algorithm": "pure_pursuit",
                "require_certificate": True,
                "use_sim_time": True,
                "mode": "lockstep",
            },
        )
        path = double_lane_change(100.0)
        probe.publisher(topics.REFERENCE_PATH).publish(
            path_from_points(np.stack([path.x, path.y], -1), 0, "odom", headings=path.heading)
        )
        assert probe.spin_until(
            lambda: status and status_level(status[-1][1]) in ("OK", "WARN"), STARTUP_S, launch.check_alive
        )
        assert probe.spin_until(
            lambda: any(status_values(s).get("reference") == "True" for s in _statuses(diags, "controller")),
            20,
            launch.check_alive,
        )
        for topic in (topics.RESIDUAL, topics.ESTIMATE, topics.EXTRINSIC):
            assert probe.wait_for_subscribers(topic, 1, 10), topic

        def control_step(k):
            probe.publisher(topics.EXTRINSIC).publish(
                vector_from_array([0.9, 0.0], k * 20_000_000, "extrinsic")
            )
            probe.publisher(topics.ESTIMATE).publish(
                odometry_from_state(np.array([k * 0.2, 0.0, 0.0, 8.0]), k * 20_000_000, "bicycle")
            )

        def mode():
            found = _statuses(diags, "controller")
            return status_values(found[-1]).get("mode") if found else None

        # `cert-mppi echo` shows the latched status readably (ros2cli is not available from wheels)
        import os
        import subprocess
        import sys

        env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
        echo = subprocess.run(
            [
                sys.executable,
                "-m",
                "cert_mppi_ros.cli.main",
                "echo",
                topics.CERTIFICATE_STATUS,
                "--once",
                "--timeout",
                "30",
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert echo.returncode == 0, echo.stderr
        assert "name: 'certificate_monitor: certificate'" in echo.stdout and "key: gamma" in echo.stdout, (
            echo.stdout
        )
        assert echo.stdout.rstrip().endswith("---")

        control_step(0)
        assert probe.spin_until(lambda: mode() == "nominal", 10, launch.check_alive), [
            (s.message, status_values(s).get("mode")) for s in _statuses(diags, "controller")
        ]
        bound = (
            float(status_values(status[-1][1]).get("bound", "nan"))
            if "bound" in status_values(status[-1][1])
            else None
        )
        for k in range(1, 8):  # residuals far above any bound the certificate allows
            probe.publisher(topics.RESIDUAL).publish(
                vector_from_array([1e9, 1e9, 0.0], k * 20_000_000, "estimator")
            )
        assert probe.spin_until(
            lambda: status_level(status[-1][1]) == "ERROR" and "above the ISS bound" in status[-1][1].message,
            10,
            launch.check_alive,
        ), (status[-1][1].message, bound)
        # the controller hears the status on its own DDS edge: wait until it reports it, then step
        assert probe.spin_until(
            lambda: status_values(_statuses(diags, "controller")[-1]).get("certificate_ok") == "False",
            10,
            launch.check_alive,
        )
        control_step(10)
        assert probe.spin_until(lambda: mode() == "safe", 10, launch.check_alive), mode()
        assert commands and np.isfinite([commands[-1][1].vector.x, commands[-1][1].vector.y]).all()


def test_realtime_mode_runs_on_the_wall_clock_and_counts_deadline_misses(koopman, tmp_path):
    import time

    start = time.monotonic()
    summary = run_demo(
        DemoConfig(
            mode="realtime",
            duration=2.0,
            algorithm="pure_pursuit",
            bag=tmp_path / "bags" / "rt",
            timeout=90.0,
            domain_id=domain_id_for(offset=next(_offsets) * 7),
            plot=False,
            overrides={
                "estimator": {"model_path": str(koopman)},
                "certificate_monitor": {"models": [str(koopman)], "info_models": []},
            },
        )
    )
    assert summary["ok"], summary["text"]
    assert time.monotonic() - start > 2.0
    assert summary["steps"] == 101
    assert int(summary["plant"]["ticks"]) == 100 and int(summary["plant"]["deadline_misses"]) >= 0
    assert "deadline misses" in summary["text"]
