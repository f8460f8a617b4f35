"""The controller on a vehicle we did not build (issue 13's acceptance): a dynamic bicycle with tyre slip
and a steering servo (test/foreign_vehicle.py), wall-clock stamps with jitter, best-effort odometry, a
volatile path, no extrinsic topic; the nodes started as plain executables with remaps and parameters only.

``FOREIGN_VEHICLE_SECONDS=300`` runs the long version (5 minutes of laps, one controller process).
"""

from __future__ import annotations

import itertools
import os
import time

import numpy as np
import pytest
from foreign_vehicle import ForeignVehicleNode

from cert_mppi_ros.core.paths import ReferencePath, double_lane_change
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import status_values
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = [pytest.mark.ros, pytest.mark.slow]
_offsets = itertools.count(391)
SPEED = 10.0
REMAPS = {"odom": "/vehicle/odom", "plan": "/vehicle/plan", "cmd": "/vehicle/cmd"}


def drive(
    tmp_path,
    algorithm: str,
    seconds: float,
    params: dict | None = None,
    estimator: dict | None = None,
) -> dict:
    """Drive the double lane change on the foreign vehicle; return rate, ages, modes and tracking. With
    ``estimator`` the controller follows the estimator's filtered odometry (inputs: held) instead of the
    raw one."""
    domain = domain_id_for(offset=next(_offsets) * 7)
    path = double_lane_change(SPEED * max(seconds, 12.0) + 40.0)
    points = np.stack([path.x, path.y], -1)
    with Launch(domain, tmp_path / f"logs_{algorithm}") as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        vehicle = ForeignVehicleNode(probe.node, points, speed=SPEED, seed=3)
        remaps = dict(REMAPS)
        if estimator is not None:
            launch.start(
                "estimator",
                {"inputs": "held", **estimator},
                wiring=False,
                remaps={
                    "odom": "/vehicle/odom",
                    "cmd": "/vehicle/cmd",
                    "odometry/filtered": "/vehicle/filtered",
                },
            )
            remaps.update(odom="/vehicle/filtered", vehicle_odom="/vehicle/odom")
        launch.start(
            "controller",
            {"algorithm": algorithm, "reference_speed": SPEED, "startup_grace": 600.0, **(params or {})},
            wiring=False,
            remaps=remaps,
        )

        def status(node: str = "controller"):
            found = [s for _, a in diags for s in a.status if is_node_status(s.name, node)]
            return found[-1] if found else None

        ready = lambda: status() is not None and status_values(status()).get("reference") == "True"  # noqa: E731
        assert probe.spin_until(ready, 240, launch.check_alive), "the controller never got the volatile path"
        assert probe.spin_until(lambda: len(vehicle.command_stamps) > 5, 30, launch.check_alive)
        vehicle.running = True
        start = time.time_ns()
        probe.spin_until(lambda: False, seconds, launch.check_alive)
        end = time.time_ns()
        probe.spin(1.2)  # the last commands and the next periodic status
        # the controller's rate, by the stamps it put on its commands (not by when the test process,
        # busy simulating the vehicle, got round to them)
        stamps = [s for s in vehicle.command_stamps if start <= s < end]
        commands, elapsed = len(stamps) - 1, (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 1.0
        stops = [
            s.message
            for _, a in diags
            for s in a.status
            if is_node_status(s.name, "controller") and status_values(s).get("mode") == "stop"
        ]
        values = status_values(status())
        filtered = status_values(status("estimator")) if estimator is not None else {}
        assert launch.nodes["controller"].alive()
    states = np.array([s for _, s, _ in vehicle.log])
    _, lateral = ReferencePath.from_waypoints(points).project(states[:, :2])
    return {
        "rate_hz": commands / elapsed,
        "age_ms_median": float(values.get("command_age_ms_median", "nan")),
        "steps_stop": int(values.get("steps_stop", 0)),
        "steps_safe": int(values.get("steps_safe", 0)),
        "lateral_rmse_m": float(np.sqrt(np.mean(lateral**2))),
        "lateral_max_m": float(np.abs(lateral).max()),
        "compute_ms_median": float(values.get("compute_ms_median", "nan")),
        "message": status().message,
        "estimator_nis_median": float(filtered.get("nis_median", "nan")),
        "stop_reasons": sorted(set(stops))[:3],
    }


def test_the_controller_drives_a_foreign_vehicle_on_the_wall_clock(tmp_path):
    """The timer-mode contract on a vehicle we did not build, with the node's model-free nominal
    controller (pure pursuit): >= 19 Hz by the commands' own stamps, answers young estimates, never
    stops or falls back, tracks the double lane change."""
    seconds = float(os.environ.get("FOREIGN_VEHICLE_SECONDS", "12"))
    result = drive(tmp_path, "pure_pursuit", seconds)
    print(f"\nforeign vehicle, pure pursuit: {result}")
    assert result["rate_hz"] >= 19.0, result
    assert result["steps_stop"] == 0 and result["steps_safe"] == 0, result
    assert result["age_ms_median"] < 50.0, result  # the command answers an estimate of the last period
    assert result["lateral_rmse_m"] < 0.2, result


# The estimator on a vehicle its model was not identified on: R from the odometry's covariance (the
# vehicle says how noisy it is) and Q = 10 x the model's training residual: of 1, 3, 10, 30 the scale
# whose median NIS (offline, on a logged run) came closest to chi-square's 3.36 for n = 4 (10.9, 6.0, 3.7,
# 2.4). With Q x 1 the estimate lags the heading by up to 0.08 rad in the lane changes and MPPI oscillates. docs/ros.md, "A foreign vehicle".
FOREIGN_FILTER = {"use_message_covariance": True, "process_noise_scale": 10.0}
# MPPI plans from the state its command meets: actuation_delay = the servo's time constant (the vehicle's
# spec, SlipBicycle.servo_lag), so the rollouts' instant steering does not chase a lagging yaw response.
# Pure pursuit runs without it (it has its own look-ahead; with it, it tracks worse: 0.09 vs 0.065 m offline).
FOREIGN_MPPI = {"compile": True, "actuation_delay": 0.08}


def test_icode_mppi_with_the_estimator_on_the_foreign_vehicle_tracks_like_pure_pursuit(tmp_path):
    """Issue 13's acceptance: estimator (inputs: held) + controller, plain executables with remaps and
    parameters only, on the foreign vehicle. ICODE-MPPI (compiled; rollouts at the command period, the
    vehicle holds each command that long) against the pure-pursuit baseline on the same plant and the same
    filter: commands at >= 19 Hz, never stop or safe mode, and MPPI's lateral RMSE not worse than pure
    pursuit's beyond the run-to-run spread (+-10 %, measured)."""
    seconds = float(os.environ.get("FOREIGN_VEHICLE_SECONDS", "12"))
    baseline = drive(tmp_path / "pp", "pure_pursuit", seconds, estimator=FOREIGN_FILTER)
    print(f"\nforeign vehicle, estimator + pure pursuit: {baseline}")
    mppi = drive(tmp_path / "mppi", "mppi", seconds, FOREIGN_MPPI, estimator=FOREIGN_FILTER)
    print(f"foreign vehicle, estimator + ICODE-MPPI: {mppi}")
    for result in (baseline, mppi):
        assert result["rate_hz"] >= 19.0, result
        assert result["steps_stop"] == 0 and result["steps_safe"] == 0, result
        assert 2.0 <= result["estimator_nis_median"] <= 6.0, result  # the filter is consistent here
    assert mppi["lateral_rmse_m"] <= 1.1 * baseline["lateral_rmse_m"], (mppi, baseline)
    assert mppi["lateral_rmse_m"] < 0.2, mppi
