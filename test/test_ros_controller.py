"""The controller node as a real process: bad input, stale inputs, missing topics, certificate ERROR."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cert_mppi_ros.core.paths import double_lane_change
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import (
    array_from_vector,
    make_status,
    odometry_from_state,
    path_from_points,
    stamp_to_ns,
    status_values,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(41)
STEP = 20_000_000  # 50 Hz in ns


@pytest.fixture
def ros(tmp_path):
    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        yield launch, probe


def _controller_status(diags):
    return [s for _, a in diags for s in a.status if is_node_status(s.name, "controller")]


def _send_step(probe, k, state, frame="odom"):
    # the input streams are volatile: a message sent before the controller's subscription matched is lost
    for topic in (topics.EXTRINSIC, topics.ESTIMATE):
        assert probe.wait_for_subscribers(topic, 1, 20), f"the controller did not subscribe to {topic}"
    probe.publisher(topics.EXTRINSIC).publish(vector_from_array([0.9, 0.0], k * STEP, "extrinsic"))
    probe.publisher(topics.ESTIMATE).publish(odometry_from_state(state, k * STEP, "bicycle", frame_id=frame))


def test_controller_bad_inputs_stale_inputs_and_certificate_error(ros):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    commands = probe.subscribe(topics.COMMAND)
    launch.start(
        "controller",
        {
            "algorithm": "pure_pursuit",
            "mode": "lockstep",
            "startup_grace": 1.5,
            "stale_timeout": 0.3,
            "max_age": 0.5,
            "use_sim_time": True,
        },
    )
    # topics missing at start-up: after the grace period the controller commands a stop and says why
    assert probe.spin_until(lambda: len(commands) >= 1, 120, launch.check_alive), (
        "no stop command at start-up"
    )
    stop = array_from_vector(commands[0][1], 2)
    np.testing.assert_allclose(stop, [0.0, 0.0])  # no speed known yet: no braking into reverse
    assert probe.spin_until(
        lambda: any("stop command" in s.message for s in _controller_status(diags)), 5, launch.check_alive
    )

    path = double_lane_change(140.0)
    probe.publisher(topics.REFERENCE_PATH).publish(
        path_from_points(np.stack([path.x, path.y], -1), 0, "odom", headings=path.heading)
    )
    assert probe.spin_until(
        lambda: any(status_values(s).get("reference") == "True" for s in _controller_status(diags)),
        20,
        launch.check_alive,
    ), "the controller did not get the reference path"
    n0 = len(commands)
    # the stop command took stamp 0 (no /clock yet): the next call step is k = 5
    _send_step(probe, 5, np.array([0.0, 0.0, 0.0, 10.0]))
    assert probe.spin_until(lambda: len(commands) > n0, 10, launch.check_alive)
    cmd = commands[-1][1]
    assert stamp_to_ns(cmd.header.stamp) == 5 * STEP and cmd.header.frame_id == "base_link"
    assert np.isfinite(array_from_vector(cmd, 2)).all()
    assert probe.spin_until(
        lambda: any(status_values(s).get("mode") == "nominal" for s in _controller_status(diags)), 5
    )

    # malformed estimates: NaN, wrong frame, out of order -> dropped, reported, no command
    n1 = len(commands)
    nan_state = np.array([1.0, 0.0, 0.0, 10.0])
    msg = odometry_from_state(nan_state, 8 * STEP, "bicycle")
    msg.pose.pose.position.y = float("nan")
    probe.publisher(topics.EXTRINSIC).publish(vector_from_array([0.9, 0.0], 8 * STEP, "extrinsic"))
    probe.publisher(topics.ESTIMATE).publish(msg)
    _send_step(probe, 10, np.array([1.0, 0.0, 0.0, 10.0]), frame="map")
    probe.spin(0.3)
    want = ("dropped_non_finite", "dropped_frame_id")
    assert probe.spin_until(
        lambda: any(all(k in status_values(s) for k in want) for s in _controller_status(diags)),
        5,
        launch.check_alive,
    ), "the controller did not report the malformed estimates"
    _send_step(probe, 13, np.array([2.0, 0.0, 0.0, 10.0]))
    assert probe.spin_until(lambda: len(commands) > n1, 5, launch.check_alive)
    assert stamp_to_ns(commands[-1][1].header.stamp) == 13 * STEP  # only the valid step was answered
    _send_step(probe, 10, np.array([2.0, 0.0, 0.0, 10.0]))  # older than step 13: out of order
    assert probe.spin_until(
        lambda: any("dropped_out_of_order" in status_values(s) for s in _controller_status(diags)), 5
    )

    # the monitor reports ERROR -> safe mode (pure pursuit at reduced speed)
    probe.publisher(topics.CERTIFICATE_STATUS).publish(
        make_status("certificate_monitor: certificate", "ERROR", "certificate koopman_bicycle failed")
    )
    assert probe.spin_until(
        lambda: any(status_values(s).get("certificate_ok") == "False" for s in _controller_status(diags)),
        5,
        launch.check_alive,
    ), "the controller did not hear the certificate ERROR"
    n2 = len(commands)
    _send_step(probe, 15, np.array([3.0, 0.0, 0.0, 6.0]))
    assert probe.spin_until(lambda: len(commands) > n2, 5, launch.check_alive)
    assert probe.spin_until(
        lambda: any(
            status_values(s).get("mode") == "safe" and "certificate monitor" in s.message
            for s in _controller_status(diags)
        ),
        5,
    ), "no safe mode after a certificate ERROR"
    safe_accel = array_from_vector(commands[-1][1], 2)[1]
    assert safe_accel == pytest.approx(1.0 * (0.5 * 10.0 - 6.0))  # speed loop towards half the speed

    # the clock runs on, the inputs do not: a stale estimate is dropped, and a stop command follows
    from rosgraph_msgs.msg import Clock

    from cert_mppi_ros.ros.conversions import ns_to_stamp

    # (counted from before the clock jump: the watchdog may already stop at the new clock time when the last
    # valid input is older than stale_timeout, as on a loaded machine, and it stops once per clock time)
    n3 = len(commands)
    # the /clock publisher must be matched before its one message: a publisher made at the jump can lose
    # it to discovery, and the estimate (on a matched publisher) then arrives before the new clock
    clock = probe.publisher(topics.CLOCK)
    assert probe.spin_until(lambda: clock.get_subscription_count() >= 1, 10)
    probe.spin(0.2)
    clock.publish(Clock(clock=ns_to_stamp(10 * 10**9)))
    probe.spin(0.3)
    _send_step(probe, 18, np.array([3.0, 0.0, 0.0, 10.0]))  # 0.36 s, 9.6 s behind the clock
    assert probe.spin_until(
        lambda: any("dropped_stale" in status_values(s) for s in _controller_status(diags)),
        5,
        launch.check_alive,
    )
    assert probe.spin_until(lambda: len(commands) > n3, 5)
    stop = commands[-1][1]
    assert stamp_to_ns(stop.header.stamp) == 10 * 10**9
    # the stop brakes towards zero speed from the dead-reckoned one: 6 m/s at t = 0.3 s, then the safe
    # mode's -1 m/s^2 held to t = 10 s gives -3.7 m/s (rolling backwards), so it accelerates forwards
    np.testing.assert_allclose(array_from_vector(stop, 2), [0.0, 2.0])
    probe.spin(0.5)
    assert len(commands) == n3 + 1, "a stop command is not repeated while the clock stands still"
    assert launch.nodes["controller"].alive()
