"""The controller on a vehicle we did not build (issue 13's acceptance): a dynamic bicycle with tyre slip
and a steering servo (test/foreign_vehicle.py), wall-clock stamps with jitter, best-effort odometry, a
volatile path, no extrinsic topic; the nodes started as plain executables with remaps and parameters only.

``FOREIGN_VEHICLE_SECONDS=300`` runs the long version (5 minutes of laps, one controller process).
"""

from __future__ import annotations

import itertools
import os

import pytest
from foreign_vehicle import drive as drive_on

from cert_mppi_ros.rostools.launch import domain_id_for

pytestmark = [pytest.mark.ros, pytest.mark.slow]
_offsets = itertools.count(391)


def drive(tmp_path, algorithm: str, seconds: float, params=None, estimator=None) -> dict:
    domain = domain_id_for(offset=next(_offsets) * 7)
    return drive_on(tmp_path, domain, algorithm, seconds, params, estimator)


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
# vehicle says how noisy it is) and Q = 3 x the model's (the pose-frame model's calibrated Q): of 1, 3, 10,
# 30 the scale whose median NIS (offline, 3 seeds of this manoeuvre on SlipBicycle) came closest to
# chi-square's 3.36 for n = 4 (3.7-3.9, 3.4-3.5, 3.1-3.2, 2.7-2.8). The world-frame lifted filter needed
# x 10 here (10.9, 6.0, 3.7, 2.4); with Q x 1 it lagged the heading by up to 0.08 rad in the lane changes
# and MPPI oscillated. docs/ros.md, "A foreign vehicle".
FOREIGN_FILTER = {"use_message_covariance": True, "process_noise_scale": 3.0}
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
