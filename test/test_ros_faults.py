"""Fault injection against the whole system (``cert-mppi demo --fault``): each fault ends in its documented
safe state within its documented time, checked from the bag (issue 12's acceptance).

Real time (the reaction times are wall-clock seconds, as a vehicle sees them), pure pursuit as the
nominal controller (the faults are the supervisor's business, not the optimizer's), 4 m/s so that the
stop to rest fits the 8 s episode. More faults (plant kill, stalls, muted /clock and odometry) are
measured by the command in docs/ros.md, "Faults and what each node does".
"""

from __future__ import annotations

import itertools

import pytest

from cert_mppi_ros.data.bag import bag_info
from cert_mppi_ros.rostools.episode import DemoConfig, run_demo
from cert_mppi_ros.rostools.faults import Fault
from cert_mppi_ros.rostools.launch import domain_id_for

pytestmark = [pytest.mark.ros, pytest.mark.slow]
_offsets = itertools.count(281)

FAULTS = [
    "estimator:KILL@2",  # controller stop: brake to rest, never reverse
    "certificate_monitor:KILL@2",  # controller safe mode (certificate unknown)
    "controller:STOP@2",  # the plant brakes on its own
    "mute:/plant/extrinsic@2",  # an input stream dies: controller stop
    "recorder:KILL@3",  # the bag stays readable up to its last flush
]


@pytest.mark.parametrize("fault", FAULTS)
def test_fault_reaches_its_documented_safe_state(tmp_path, fault):
    config = DemoConfig(
        mode="realtime",
        duration=8.0,
        algorithm="pure_pursuit",
        overrides={"plant": {"speed": 4.0}, "controller": {"reference_speed": 4.0}},
        bag=tmp_path / "bag",
        timeout=120.0,
        domain_id=domain_id_for(offset=next(_offsets) * 7),
        plot=False,
        faults=(Fault.parse(fault),),
    )
    summary = run_demo(config)
    (check,) = summary["faults"]
    assert check["ok"], summary["text"]
    assert summary["verdict"] == "ok" and not summary["failure"], summary["text"]
    if check["reaction_s"] is not None and check["limit_s"] is not None:
        # a wall-clock reaction minus the machine's stall within it (late plant ticks, reported in the message)
        assert 0.0 <= check["stall_s"] <= check["reaction_s"], check
        assert check["reaction_s"] - check["stall_s"] <= check["limit_s"], check
    if not fault.startswith("recorder"):
        # nothing lost from the bag: complete, every plant step of the episode recorded
        assert bag_info(config.bag).complete, summary["text"]
        assert summary["steps"] == 401, summary["text"]


def test_a_run_spent_in_safe_mode_is_degraded_not_ok(tmp_path):
    """The controller cannot load its model: it drives the whole episode in safe mode. The run finishes,
    but its verdict (and `cert-mppi demo`'s exit code 3) says it was degraded, and why."""
    config = DemoConfig(
        duration=3.0,
        overrides={"controller": {"model_path": str(tmp_path / "missing.safetensors")}},
        bag=tmp_path / "bag",
        timeout=120.0,
        domain_id=domain_id_for(offset=next(_offsets) * 7),
        plot=False,
    )
    summary = run_demo(config)
    assert not summary["failure"], summary["text"]
    assert summary["verdict"] == "degraded", summary["text"]
    assert any("safe mode" in reason for reason in summary["degraded"]), summary["degraded"]
    assert "verdict: degraded (exit 3)" in summary["text"]
