"""The certificate monitor fires (issue 16): a live-node episode with an injected actuator fault raises
ERROR from the prediction test, the controller enters its safe mode, and the alarm is reproduced offline
from the bag; a nominal episode stays OK.

Lockstep demos (deterministic: the plant noise and the MPPI noise are seeded), the shipped residual and
its shipped calibration, a smaller eager MPPI (M = 256) to keep the test short.
"""

from __future__ import annotations

import itertools
import re

import pytest

from cert_mppi_ros.data.bag import deserialize, read_bag
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import status_level as _level
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.episode import DemoConfig, run_demo
from cert_mppi_ros.rostools.launch import domain_id_for

pytestmark = pytest.mark.ros
_offsets = itertools.count(331)
CONTROLLER = {"samples": 256, "compile": False}


def _episode(tmp_path, name, plant):
    config = DemoConfig(
        duration=6.0,
        bag=tmp_path / name,
        timeout=150.0,
        domain_id=domain_id_for(offset=next(_offsets) * 7),
        plot=False,
        overrides={"plant": plant, "controller": CONTROLLER},
    )
    summary = run_demo(config)
    monitor = [deserialize(m.data, m.msgtype) for m in read_bag(config.bag, [topics.CERTIFICATE_STATUS])]
    diags = [deserialize(m.data, m.msgtype) for m in read_bag(config.bag, [topics.DIAGNOSTICS])]
    controller = [s for a in diags for s in a.status if is_node_status(s.name, "controller")]
    return summary, monitor, controller


def _values(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def test_a_nominal_short_episode_stays_ok(tmp_path):
    summary, monitor, controller = _episode(tmp_path, "nominal", {})
    assert summary["verdict"] == "ok", summary["text"]
    messages = [(_level(s), s.message) for s in monitor]
    # OK throughout, but for the start-up WARN "no estimator residual" before the plant's first step
    assert messages and messages[-1][0] == "OK", messages
    assert all(level == "OK" or message.endswith("no estimator residual") for level, message in messages)
    last = _values(monitor[-1])
    assert int(last["prediction_steps"]) > 200  # the test ran: 6 s at 50 Hz, minus the start
    assert float(last["prediction_max"]) < float(last["prediction_threshold"])
    assert all(_values(s).get("mode") != "safe" for s in controller)


def test_an_actuator_fault_raises_error_and_the_controller_enters_safe_mode(tmp_path):
    plant = {"fault_start": 2.0, "fault_control_gain": [0.4, 1.0]}  # the steering delivers 40 %
    summary, monitor, controller = _episode(tmp_path, "fault", plant)
    errors = [s for s in monitor if _level(s) == "ERROR"]
    assert errors, [s.message for s in monitor]
    assert errors[0].message.startswith("model prediction test"), errors[0].message
    alarm = float(re.search(r"at t=([0-9.]+) s", errors[0].message).group(1))
    assert 2.0 <= alarm <= 4.0, errors[0].message
    safe = [s for s in controller if _values(s).get("mode") == "safe"]
    assert safe, [s.message for s in controller]
    since = float(_values(safe[0])["mode_since_s"])
    # the first safe command follows the alarm within one control period (0.05 s), plus the one plant
    # step the monitor checks late and the DDS delivery; measured here ~0.02-0.06 s
    assert 0.0 <= since - alarm <= 0.12, (since, alarm)
    assert summary["verdict"] == "degraded", summary["text"]  # the demo's exit code 3

    # reproduced by replay: the test run offline over the bag's odometry, commands and xi alarms at the
    # recorded stamp (what `cert-mppi replay` adds to its report)
    from cert_mppi_ros.rostools.episode import recorded_parameters
    from cert_mppi_ros.rostools.monitor_replay import recorded_alarm_s, replay_monitor_alarm, replayed_alarm_s

    bag = tmp_path / "fault"
    params = recorded_parameters(bag)
    assert recorded_alarm_s(bag) == alarm
    replayed, checked = replayed_alarm_s(bag, params["certificate_monitor"])
    assert checked > 200 and replayed is not None and round(replayed, 2) == alarm
    assert replay_monitor_alarm(bag, params).ok
