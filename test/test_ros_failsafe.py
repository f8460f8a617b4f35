"""Fail-safe behaviour of the controller as a real process against inputs we did not produce (issue 12).

Wall-clock stamps, far and non-finite waypoints, a missing xi stream, a certificate monitor that goes
silent, input bursts, bad parameters and params files: each ends in the documented safe state, is
reported on /diagnostics, and never takes the node down.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import time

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
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(211)
STEP = 20_000_000  # 50 Hz in ns


@pytest.fixture
def ros(tmp_path):
    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        yield launch, probe


def _status(diags, name="controller: tracking"):
    return [s for _, a in diags for s in a.status if s.name == name]


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as handle:
        line = next(x for x in handle if x.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def _publish_path(probe, points=None):
    if points is None:
        path = double_lane_change(140.0)
        points, headings = np.stack([path.x, path.y], -1), path.heading
    else:
        headings = None
    assert probe.wait_for_subscribers(topics.REFERENCE_PATH, 1, 20)
    probe.publisher(topics.REFERENCE_PATH).publish(path_from_points(points, 0, "odom", headings=headings))


def _wait_inputs(probe):
    for topic in (topics.EXTRINSIC, topics.ESTIMATE):
        assert probe.wait_for_subscribers(topic, 1, 20), f"the controller did not subscribe to {topic}"


def _send(probe, stamp_ns, state, xi=(0.9, 0.0), extrinsic=True):
    if extrinsic:
        probe.publisher(topics.EXTRINSIC).publish(vector_from_array(list(xi), stamp_ns, "extrinsic"))
    probe.publisher(topics.ESTIMATE).publish(odometry_from_state(np.asarray(state), stamp_ns, "bicycle"))


PURE_PURSUIT = {"algorithm": "pure_pursuit", "startup_grace": 1.0, "stale_timeout": 0.4, "mode": "lockstep"}


def test_wall_clock_stamps_and_far_waypoints_do_not_kill_the_controller(ros):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    commands = probe.subscribe(topics.COMMAND)
    proc = launch.start("controller", {**PURE_PURSUIT, "use_sim_time": False})
    _publish_path(probe)
    _wait_inputs(probe)
    assert probe.spin_until(
        lambda: any(status_values(s).get("reference") == "True" for s in _status(diags)),
        20,
        launch.check_alive,
    )
    rss0 = _rss_mb(proc.process.pid)
    # a foreign vehicle: wall-clock stamps (~1.8e9 s), 50 Hz, off the controller's grid by a few ms
    start = time.time_ns()
    n0 = len(commands)
    for k in range(50):
        _send(probe, start + k * STEP + 3_000_000, [0.1 * k, 0.0, 0.0, 10.0])
        probe.spin(0.02)
    assert probe.spin_until(lambda: len(commands) - n0 >= 15, 10, launch.check_alive), (
        f"{len(commands) - n0} commands for 50 wall-clock-stamped estimates"
    )
    assert all(np.isfinite(array_from_vector(m, 2)).all() for _, m in commands[n0:])
    # far and non-finite waypoints are refused (reported), not allocated
    for far in (1e8, 1e300):
        _publish_path(probe, np.array([[0.0, 0.0], [far, 0.0]]))
    assert probe.spin_until(
        lambda: any("dropped_bad_path" in status_values(s) for s in _status(diags)), 10, launch.check_alive
    ), "far waypoints were not reported as a dropped path"
    probe.spin(0.5)
    assert proc.alive()
    assert _rss_mb(proc.process.pid) - rss0 < 150.0, "memory grew with the stamp or waypoint magnitude"


def test_missing_extrinsic_stream_stops_and_says_which_input(ros):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    commands = probe.subscribe(topics.COMMAND)
    launch.start("controller", {**PURE_PURSUIT, "use_sim_time": False, "startup_grace": 30.0})
    _publish_path(probe)
    _wait_inputs(probe)
    start = time.time_ns()
    # estimates keep arriving, xi never does: no complete input set, so a stop within stale_timeout
    first = time.monotonic()
    for k in range(60):
        _send(probe, start + k * STEP, [0.1 * k, 0.0, 0.0, 5.0], extrinsic=False)
        probe.spin(0.02)
        if any(status_values(s).get("mode") == "stop" for s in _status(diags)):
            break
    stop = [s for s in _status(diags) if status_values(s).get("mode") == "stop"]
    assert stop, "no stop while /plant/extrinsic is missing"
    assert topics.EXTRINSIC in stop[0].message, stop[0].message
    assert time.monotonic() - first < 0.4 + 0.5, "the stop came later than stale_timeout plus slack"
    # the stop commands: the status that says so may reach the probe before the first of them
    assert probe.spin_until(lambda: bool(commands), 2.0), "stop mode, but no (stop) command published"
    assert launch.nodes["controller"].alive()


def test_silent_certificate_monitor_is_a_certificate_nobody_checks(ros):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    commands = probe.subscribe(topics.COMMAND)
    launch.start(
        "controller",
        {**PURE_PURSUIT, "use_sim_time": False, "certificate_timeout": 1.0, "stale_timeout": 5.0},
    )
    _publish_path(probe)
    _wait_inputs(probe)
    status = probe.publisher(topics.CERTIFICATE_STATUS)
    start = time.time_ns()
    k = 0

    def run(seconds, heartbeat):
        nonlocal k
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if heartbeat and k % 10 == 0:  # the monitor republishes at 5 Hz here
                status.publish(make_status("certificate_monitor: certificate", "OK", "certificates hold"))
            _send(probe, start + k * STEP, [0.1 * k, 0.0, 0.0, 10.0])
            k += 1
            probe.spin(0.02)
            launch.check_alive()

    run(1.5, heartbeat=True)
    assert any(status_values(s).get("mode") == "nominal" for s in _status(diags))
    silent_from = time.monotonic()
    run(2.0, heartbeat=False)  # the monitor dies: no more status
    unsafe = [s for s in _status(diags) if status_values(s).get("certificate_ok") == "False"]
    assert unsafe, "a silent monitor went unnoticed"
    assert "no /certificate/status" in unsafe[0].message
    assert any(status_values(s).get("mode") == "safe" for s in _status(diags)), "no safe mode"
    assert time.monotonic() - silent_from < 3.0
    run(1.0, heartbeat=True)  # the monitor is back: nominal again
    last = _status(diags)[-1]
    assert status_values(last).get("certificate_ok") == "True", last.message
    assert len(commands) > 50  # the controller answered all along (about 20 Hz)


def test_input_burst_is_counted_as_skipped_steps_and_degrades(ros):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    commands = probe.subscribe(topics.COMMAND)
    launch.start("controller", {**PURE_PURSUIT, "use_sim_time": False, "stale_timeout": 5.0, "max_age": 0.0})
    _publish_path(probe)
    _wait_inputs(probe)
    start = time.time_ns() - 25 * 10**9  # 20 s of recorded inputs, all in the past (none "future")
    # The first input set is answered before the burst, so every step the controller answers later is
    # counted against it. The burst (20 s of inputs at once, far more than the queues hold) has a hole of
    # 2 s (40 control steps) that no queue can fill: whether the queues lose part of the burst or, with a
    # controller fast enough to keep up, none of it, steps are lost that the controller must count.
    _send(probe, start, [0.0, 0.0, 0.0, 10.0])
    assert probe.spin_until(lambda: len(commands) > 0, 10, launch.check_alive), "no answer to the first input"
    for k in range(1, 1000):
        if not 400 <= k < 500:
            _send(probe, start + k * STEP, [0.01 * k, 0.0, 0.0, 10.0])
    assert probe.spin_until(
        lambda: any(int(status_values(s).get("skipped_steps", 0)) > 0 for s in _status(diags)),
        20,
        launch.check_alive,
    ), "the burst's lost control steps were not counted"
    settled = [len(commands), time.monotonic()]

    def quiet() -> bool:  # no new command for 1.5 s: the burst is worked off
        if len(commands) != settled[0]:
            settled[:] = [len(commands), time.monotonic()]
        return time.monotonic() - settled[1] > 1.5

    assert probe.spin_until(quiet, 30, launch.check_alive)
    probe.spin(1.0)  # the next periodic status carries the final counters
    degraded = [s for s in _status(diags) if "degraded" in s.message]
    assert degraded and degraded[-1].level == b"\x01", "a burst must be visible as WARN"
    answered = len(commands)
    skipped = max(int(status_values(s).get("skipped_steps", 0)) for s in _status(diags))
    # 1000 inputs hold 400 control steps (the 20 Hz grid on the 50 Hz inputs): each from the first to the
    # last answered one was answered or counted as skipped (the hole's 40 among them). The burst's tail
    # after the last answered one may be lost in the queues (the publisher's history overwrites what the
    # subscriber has not taken yet; more of it on a loaded machine), and nothing can count what never
    # arrived.
    burst = [
        t for t in (stamp_to_ns(m.header.stamp) for _, m in commands) if start <= t < start + 1000 * STEP
    ]
    first, last = min(burst), max(burst)
    due = int(round((last - first) / STEP) / 2.5) + 1  # control steps from the first answered to the last
    assert due >= 100, (due, answered, skipped)  # the controller worked through much of the burst
    assert skipped >= 40, (skipped, answered, due)  # at least the hole
    assert answered + skipped >= due - 5, (answered, skipped, due, (first - start) // STEP)


def test_a_whole_number_sets_a_float_parameter():
    """`-p duration:=360` (an INTEGER for a DOUBLE, which rclpy refuses with a type error) is taken as
    360.0; a string is still refused, naming the parameter, and ranges still hold."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from cert_mppi_ros.core.errors import ConfigError
    from cert_mppi_ros.ros.params import ParamSpec, declare

    context = Context()
    rclpy.init(context=context)
    try:
        specs = [ParamSpec("duration", 10.0, "s", low=1.0), ParamSpec("count", 1, "n", low=0)]
        overrides = [Parameter("duration", value=360), Parameter("count", value=3)]
        node = Node("whole_number", context=context, parameter_overrides=overrides)
        values = declare(node, specs)
        assert values == {"duration": 360.0, "count": 3} and isinstance(values["duration"], float)
        for bad, message in (("long", "duration='long' must be a number"), (0, "duration=0 is below")):
            other = Node(
                "bad_number", context=context, parameter_overrides=[Parameter("duration", value=bad)]
            )
            with pytest.raises(ConfigError, match=message):
                declare(other, specs[:1])
    finally:
        rclpy.shutdown(context=context)


def test_bad_parameters_are_one_line_errors_and_unknown_ones_warn(tmp_path, ros):
    launch, probe = ros
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("controller:\n  ros__parameters:\n    samples: [1,\n")
    cases = [
        ["--params-file", str(bad_yaml)],
        ["--params-file", str(tmp_path / "missing.yaml")],
        ["-p", "threads:=100000"],
        ["-p", "control_rate:=100.0"],
        ["-p", "predictor:=nominal"],  # the old name of `model`: refused, not ignored
    ]
    for extra in cases:
        run = subprocess.run(
            [sys.executable, "-m", "cert_mppi_ros.nodes.controller", "--ros-args", *extra],
            capture_output=True,
            text=True,
            timeout=60,
            env={**launch.env, "ROS_DOMAIN_ID": str(launch.domain_id)},
        )
        assert run.returncode == 2, (extra, run.returncode, run.stderr[-500:])
        lines = [line for line in run.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("controller: error:"), (extra, run.stderr[-500:])
        assert "Traceback" not in run.stderr
        if "predictor" in extra[-1]:
            assert "predictor='nominal' was renamed model" in lines[0], lines[0]
            assert "'nominal' is now 'plant'" in lines[0], lines[0]
    # a typo in a parameter name and a params file for a misspelt node: warnings, not silence
    typo = tmp_path / "typo.yaml"
    typo.write_text("controler:\n  ros__parameters:\n    samples: 10\n")
    diags = probe.subscribe(topics.DIAGNOSTICS)
    proc = launch.start("controller", {"algorithm": "pure_pursuit", "sampels": 10}, params_files=[typo])
    runtime = lambda: [s for _, a in diags for s in a.status if s.name == "controller: runtime"]  # noqa: E731
    assert probe.spin_until(lambda: any(s.level == b"\x01" for s in runtime()), 120, launch.check_alive)
    message = next(s.message for s in runtime() if s.level == b"\x01")
    assert "'sampels'" in message and "did you mean 'samples'" in message, message
    assert "'controler'" in message, message
    assert proc.alive()
    assert "unknown parameter 'sampels'" in proc.log()  # also on /rosout via the logger


def test_a_stalled_controller_resumes_without_a_false_stop(ros):
    """Timer mode: the controller process is stopped (SIGSTOP) for 1 s while the estimates keep coming.
    When it runs again, the estimates that arrived meanwhile are still queued behind its watchdog: that
    tick counts a stall and defers its decision, so the controller goes on commanding instead of
    publishing a stop for inputs that were never stale. Inputs that really stop still stop it."""
    import signal

    from cert_mppi_ros.ros.conversions import path_from_points

    launch, probe = ros
    commands = probe.subscribe(topics.COMMAND)
    diags = probe.subscribe(topics.DIAGNOSTICS)
    launch.start(  # the fed estimates run straight past the lane changes: no tracking-error watchdog
        "controller",
        {
            "algorithm": "pure_pursuit",
            "diagnostics_period": 0.2,
            "startup_grace": 600.0,
            "max_tracking_error": 0.0,
        },
    )
    path = double_lane_change(400.0)
    probe.publisher(topics.REFERENCE_PATH).publish(
        path_from_points(np.stack([path.x, path.y], -1), time.time_ns(), "odom")
    )
    x = [0.0]

    def feed(seconds: float, until=lambda: False) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and not until():
            x[0] += 0.2
            probe.publisher(topics.ESTIMATE).publish(
                odometry_from_state(np.array([x[0], 0.0, 0.0, 10.0]), time.time_ns(), "bicycle")
            )
            probe.spin(0.02)

    # the controller's start (imports, discovery) takes seconds on a loaded machine: feed until it commands
    feed(60.0, until=lambda: len(commands) > 25)
    assert len(commands) > 25, "no commands before the stall"
    launch.nodes["controller"].signal(signal.SIGSTOP)
    feed(1.0)
    launch.nodes["controller"].signal(signal.SIGCONT)
    resumed = len(commands)
    feed(1.5)
    after = [m for _, m in commands[resumed:]]
    assert len(after) > 10, "no commands after the stall"
    assert all(m.vector.y >= -0.5 for m in after), "a stop (brake) command after the stall"
    values = status_values(_status(diags)[-1])
    assert int(values["stalls"]) >= 1 and float(values["last_stall_ms"]) > 500.0, values
    assert int(values.get("steps_stop", 0)) == 0, values
    # inputs that really stop: the stop comes (within stale_timeout plus a watchdog period or two)
    probe.spin(1.0)
    assert int(status_values(_status(diags)[-1]).get("steps_stop", 0)) > 0


@pytest.mark.parametrize("durability", ["volatile", "transient_local"])
def test_a_path_publisher_that_appears_after_the_controller_is_heard(ros, durability):
    """A vehicle's planner that starts after the controller: its path arrives whatever its durability.
    (A BEST_AVAILABLE reader created before any publisher exists decides 'transient local' and never
    matches a volatile publisher that comes later.) A latched path published before the reader appears is
    heard too (the transient-local case publishes once, and only after the controller is up)."""
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from cert_mppi_ros.ros.conversions import path_from_points

    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    launch.start("controller", {**PURE_PURSUIT, "use_sim_time": False, "diagnostics_period": 0.2})
    assert probe.spin_until(lambda: bool(_status(diags)), 60, launch.check_alive), "no controller status"
    probe.spin(1.0)  # the controller's readers exist and have looked for publishers: there were none
    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE
        if durability == "volatile"
        else DurabilityPolicy.TRANSIENT_LOCAL,
    )
    publisher = probe.node.create_publisher(PathMsg, topics.REFERENCE_PATH, profile)
    path = double_lane_change(140.0)
    message = path_from_points(np.stack([path.x, path.y], -1), time.time_ns(), "odom")
    heard = lambda: any(status_values(s).get("reference") == "True" for s in _status(diags))  # noqa: E731
    end = time.monotonic() + 15.0
    published = False
    while time.monotonic() < end and not heard():
        if durability == "volatile" or not published:  # a volatile planner republishes; a latched one once
            publisher.publish(message)
            published = True
        probe.spin(0.5)
    assert heard(), f"the controller never took the {durability} path: {_status(diags)[-1].message}"


def test_the_stall_deferral_outlasts_a_missed_timer_that_fires_at_once(monkeypatch):
    """In-process, on a fake wall clock: after a stall, rcl's next watchdog tick can come at once (a timer
    that missed periods is rescheduled to its next period boundary), before the middleware has handed over
    the estimates that queued up. That tick must not stop the vehicle; the decision waits
    max(3 watchdog periods, 0.1 s), and inputs that really stopped still stop it after that."""
    import types

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from cert_mppi_ros.nodes import controller as controller_module

    clock = [1000.0]
    monkeypatch.setattr(
        controller_module,
        "wallclock",
        types.SimpleNamespace(monotonic=lambda: clock[0], perf_counter=time.perf_counter),
    )
    args = ["controller", "--ros-args", "-p", "algorithm:=pure_pursuit", "-p", "startup_grace:=0.1"]
    rclpy.init(
        args=args,
        domain_id=domain_id_for(offset=next(_offsets) * 7),
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        node = controller_module.ControllerNode()
        assert node.start_lifecycle()
        stops: list[float] = []
        original = node.publish_command

        def publish_command(stamp, command, state=None, stopping=False):
            if stopping:
                stops.append(clock[0])
            original(stamp, command, state, stopping)

        node.publish_command = publish_command

        def estimate() -> None:
            node.on_estimate(odometry_from_state(np.array([0.0, 0.0, 0.0, 5.0]), time.time_ns(), "bicycle"))

        def watchdog_at(t: float) -> None:
            clock[0] = 1000.0 + t
            node.watchdog()

        for k in range(10):  # inputs and watchdog ticks at 50 Hz
            watchdog_at(0.02 * k)
            estimate()
        assert not stops
        watchdog_at(1.2)  # the process stalled for 1 s: counted, deferred
        assert node.stalls == 1 and not stops
        watchdog_at(1.201)  # the missed timer's next tick, at once: still deferred
        watchdog_at(1.25)
        assert not stops, "a stop before the queued inputs were taken"
        estimate()  # the queued estimates arrive, then none: ticks at 50 Hz
        for k in range(1, 25):
            watchdog_at(1.25 + 0.02 * k)  # up to 1.73 s: 0.48 s without input
            assert not stops or clock[0] > 1001.25 + 0.4, f"a stop at {clock[0] - 1000:.2f} s"
        assert node.stalls == 1
        assert stops and stops[0] <= 1001.25 + 0.4 + 0.021, "no stop within stale_timeout + a period"
        # a process late on every tick is no stall each time: the stop still comes
        stops.clear()
        for t in (2.0, 2.15, 2.3, 2.45):
            watchdog_at(t)
        assert stops, "a process late on every tick never stopped"
        node.finish_lifecycle()
        node.destroy_node()
    finally:
        rclpy.shutdown()
