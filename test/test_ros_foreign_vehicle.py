"""The controller on a vehicle we did not build (issue 13's acceptance): a dynamic bicycle with tyre slip
and a steering servo (test/foreign_vehicle.py), wall-clock stamps with jitter, best-effort odometry, a
volatile path, no extrinsic topic; the nodes started as plain executables with remaps and parameters only.

``FOREIGN_VEHICLE_SECONDS=300`` runs the long version (5 minutes of laps, one controller process).
"""

from __future__ import annotations

import itertools
import os

import pytest
from foreign_vehicle import FOREIGN_FILTER, FOREIGN_MPPI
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


def test_icode_mppi_with_the_estimator_drives_the_foreign_vehicle(tmp_path):
    """Issue 13's acceptance: estimator (inputs: held) + controller, plain executables with remaps and
    parameters only, on the foreign vehicle. ICODE-MPPI (compiled; rollouts at the command period, the
    vehicle holds each command that long): commands at >= 19 Hz, never stop or safe mode, a consistent
    filter, and lateral RMSE below 0.2 m (pure pursuit: 0.06-0.076 m). The comparison with pure pursuit
    on the same plant and filter, with its run-to-run spread, is ``scripts/foreign_vehicle_compare.py``
    (docs/ros.md): a measurement over several runs, not a one-run test on a machine under load."""
    seconds = float(os.environ.get("FOREIGN_VEHICLE_SECONDS", "12"))
    mppi = drive(tmp_path / "mppi", "mppi", seconds, FOREIGN_MPPI, estimator=FOREIGN_FILTER)
    print(f"\nforeign vehicle, estimator + ICODE-MPPI: {mppi}")
    assert mppi["rate_hz"] >= 19.0, mppi
    assert mppi["steps_stop"] == 0 and mppi["steps_safe"] == 0, mppi
    assert 2.0 <= mppi["estimator_nis_median"] <= 6.0, mppi  # the filter is consistent here
    assert mppi["lateral_rmse_m"] < 0.2, mppi
