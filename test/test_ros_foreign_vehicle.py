"""The controller on a vehicle we did not build (issue 13's acceptance): a dynamic bicycle with tyre slip
and a steering servo (test/foreign_vehicle.py), wall-clock stamps with jitter, best-effort odometry, a
volatile path, no extrinsic topic; the controller started as a plain executable with remaps only.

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
from cert_mppi_ros.nodes import topics
from cert_mppi_ros.nodes.conversions import status_values
from cert_mppi_ros.nodes.launch import Launch, domain_id_for
from cert_mppi_ros.nodes.probe import Probe

pytestmark = [pytest.mark.ros, pytest.mark.slow]
_offsets = itertools.count(391)
SPEED = 10.0
REMAPS = {"odom": "/vehicle/odom", "plan": "/vehicle/plan", "cmd": "/vehicle/cmd"}


def drive(
    tmp_path, algorithm: str, seconds: float, params: dict | None = None, estimator: bool = False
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
        if estimator:
            launch.start(
                "estimator",
                {"inputs": "held"},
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

        def status():
            found = [s for _, a in diags for s in a.status if s.name == "cert_mppi_ros/controller"]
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
            if s.name == "cert_mppi_ros/controller" and status_values(s).get("mode") == "stop"
        ]
        values = status_values(status())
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


def test_estimator_and_controller_with_remaps_only_on_the_foreign_vehicle(tmp_path):
    """The estimator (inputs: held: the vehicle's odometry, the command as sent, no xi) filters the
    foreign vehicle's wall-clock, jittered, best-effort odometry for the controller."""
    seconds = float(os.environ.get("FOREIGN_VEHICLE_SECONDS", "12"))
    result = drive(tmp_path, "pure_pursuit", seconds, estimator=True)
    print(f"\nforeign vehicle, estimator + pure pursuit: {result}")
    assert result["rate_hz"] >= 19.0, result
    assert result["steps_stop"] == 0 and result["steps_safe"] == 0, result
    assert result["lateral_rmse_m"] < 0.5, result


@pytest.mark.skipif(not os.environ.get("FOREIGN_VEHICLE_MPPI"), reason="measurement: FOREIGN_VEHICLE_MPPI=1")
def test_icode_mppi_on_the_foreign_vehicle(tmp_path):
    """ICODE-MPPI (compiled) on the same vehicle: the measurement behind docs/ros.md. Its models know
    neither the tyre slip nor the actuator lags, and it does NOT yet track as well as pure pursuit there
    (the open acceptance item of issue 13), so this asserts only the timing contract."""
    seconds = float(os.environ.get("FOREIGN_VEHICLE_SECONDS", "12"))
    result = drive(tmp_path, "mppi", seconds, {"compile": True})
    print(f"\nforeign vehicle, ICODE-MPPI: {result}")
    assert result["steps_stop"] == 0 and result["steps_safe"] == 0, result
