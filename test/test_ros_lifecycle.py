"""Managed (lifecycle) estimator, controller and certificate monitor as live processes (issue 13, item 4).

With ``autostart: false`` a node waits in ``unconfigured`` and publishes nothing but ``/diagnostics``;
configure and activate through the lifecycle_msgs services (``cert_mppi_ros.ros.lifecycle``) make it
work, deactivate stops its outputs, the transition events are published; a configure that cannot load
the model fails, leaves the node up with ERROR and can be retried; the default (autostart) is as before.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

import cert_mppi_ros
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import (
    odometry_from_state,
    stamp_to_ns,
    status_level,
    status_values,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.ros.lifecycle import LifecycleError, bring_up, change_state, get_state
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(351)
DT_NS = 20_000_000  # 50 Hz
STATE = np.array([0.0, 0.0, 0.0, 10.0])
MODELS = Path(cert_mppi_ros.__file__).resolve().parent / "models"
INPUTS = (topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC)


def _quiet_probe() -> Probe:
    """A probe on a domain where no other node runs (other test runs share this machine; these tests
    address nodes by name, so a stranger's ``estimator`` on the same domain would answer)."""
    for _ in range(20):
        probe = Probe(domain_id_for(offset=next(_offsets) * 7))
        probe.spin(1.0)  # discovery
        if set(probe.node.get_node_names()) <= {probe.node.get_name()}:
            return probe
        probe.close()
    pytest.skip("no quiet ROS domain")


@pytest.fixture
def ros(tmp_path):
    with _quiet_probe() as probe, Launch(probe.context.get_domain_id(), tmp_path / "logs") as launch:
        yield launch, probe


def _install_shipped_koopman(directory: Path) -> Path:
    """The shipped bicycle Koopman model and its certificates, copied into ``directory``."""
    for file in MODELS.glob("koopman_bicycle.*"):
        shutil.copy(file, directory)
    return directory / "koopman_bicycle.npz"


def _last(diags: list, name: str):
    found = [s for _, a in diags for s in a.status if s.name == name]
    return found[-1] if found else None


def _says(diags: list, name: str, level: str, *words: str):
    """A condition: the newest status ``name`` has ``level`` and every word in its message."""

    def condition() -> bool:
        status = _last(diags, name)
        return (
            status is not None and status_level(status) == level and all(w in status.message for w in words)
        )

    return condition


def _goals(events: list) -> list[str]:
    return [m.goal_state.label for _, m in events]


def _in_order(seen: list[str], wanted: list[str]) -> bool:
    it = iter(seen)
    return all(any(label == w for label in it) for w in wanted)


def _feed(probe: Probe, steps: range) -> None:
    for k in steps:
        stamp = k * DT_NS
        probe.publisher(topics.EXTRINSIC).publish(vector_from_array([0.9, 0.0], stamp, "extrinsic"))
        probe.publisher(topics.CONTROL_APPLIED).publish(vector_from_array([0.0, 0.0], stamp, "base_link"))
        probe.publisher(topics.ODOM_MEASURED).publish(
            odometry_from_state(STATE + [0.2 * k, 0.0, 0.0, 0.0], stamp, "bicycle")
        )
        probe.spin(0.01)


def test_estimator_waits_unconfigured_and_follows_configure_activate_deactivate(ros):
    launch, probe = ros
    estimates = probe.subscribe(topics.ESTIMATE)
    residuals = probe.subscribe(topics.RESIDUAL)
    diags = probe.subscribe(topics.DIAGNOSTICS)
    events = probe.transition_events("estimator")
    launch.start("estimator", {"use_sim_time": True, "autostart": False, "diagnostics_period": 0.2})
    assert get_state(probe, "estimator", 60) == "unconfigured"
    assert probe.spin_until(_says(diags, "estimator: filter", "OK", "unconfigured"), 10, launch.check_alive)
    assert probe.spin_until(_says(diags, "estimator: runtime", "OK", "unconfigured (lifecycle)"), 10)
    assert status_values(_last(diags, "estimator: runtime"))["lifecycle_state"] == "unconfigured"

    # unconfigured, then inactive: subscribed (the graph is as before), inputs ignored, nothing published
    for topic in INPUTS:
        assert probe.wait_for_subscribers(topic, 1, 10), topic
    for transition, state in ((None, "unconfigured"), ("configure", "inactive")):
        if transition is not None:
            assert change_state(probe, "estimator", transition, 60)
        assert get_state(probe, "estimator") == state
        _feed(probe, range(0, 10))
        probe.spin(0.5)
        assert not estimates and not residuals, f"published while {state}"
    assert probe.spin_until(_says(diags, "estimator: filter", "OK", "inactive"), 10)
    assert int(status_values(_last(diags, "estimator: filter")).get("ignored_while_inactive", 0)) > 0

    assert change_state(probe, "estimator", "activate")
    assert get_state(probe, "estimator") == "active"
    _feed(probe, range(10, 20))
    assert probe.spin_until(lambda: len(estimates) >= 10, 10, launch.check_alive), len(estimates)
    assert len(residuals) >= 10
    assert probe.spin_until(_says(diags, "estimator: filter", "OK", "filtering"), 10)

    assert change_state(probe, "estimator", "deactivate")
    count = len(estimates)
    _feed(probe, range(20, 30))
    probe.spin(1.0)
    assert len(estimates) == count, "estimates after deactivate"
    assert probe.spin_until(_says(diags, "estimator: filter", "OK", "inactive"), 10)

    # a transition that is not available from the current state is refused, by label or by id (as
    # ros2 lifecycle and Nav2's manager send it); the node lives on, without a callback error
    assert not change_state(probe, "estimator", "deactivate")
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    from cert_mppi_ros.ros.lifecycle import call_service

    request = ChangeState.Request()
    request.transition.id = Transition.TRANSITION_DEACTIVATE
    assert not call_service(probe, ChangeState, "/estimator/change_state", request, 10).success
    assert get_state(probe, "estimator") == "inactive"
    probe.spin(1.2)  # a runtime status period
    assert int(status_values(_last(diags, "estimator: runtime"))["callback_errors"]) == 0
    launch.check_alive()

    # re-activated: a fresh input state, the first measurement initializes the filter (z = 1)
    assert change_state(probe, "estimator", "activate")
    residuals.clear()
    _feed(probe, range(30, 40))
    assert probe.spin_until(lambda: len(residuals) >= 10, 10, launch.check_alive)
    assert residuals[0][1].vector.z == 1.0 and all(m.vector.z == 0.0 for _, m in residuals[1:])

    assert probe.spin_until(lambda: _goals(events).count("active") >= 2, 5)
    wanted = ["configuring", "inactive", "activating", "active", "deactivating", "inactive", "activating"]
    assert _in_order(_goals(events), wanted + ["active"]), _goals(events)


def test_controller_builds_in_configure_commands_only_while_active_and_stops_on_deactivate(ros):
    """unconfigured: nothing built, not subscribed; configure builds the nominal controller (inactive: still
    not subscribed, no command); activate: subscribed, commands on its timer; deactivate: exactly the one
    stop command (brake), then silence; activate again: commands again."""
    import time

    from cert_mppi_ros.core.paths import double_lane_change
    from cert_mppi_ros.ros.conversions import path_from_points

    launch, probe = ros
    commands = probe.subscribe(topics.COMMAND)
    diags = probe.subscribe(topics.DIAGNOSTICS)
    name = "controller: tracking"
    launch.start(
        "controller",
        {"autostart": False, "algorithm": "pure_pursuit", "diagnostics_period": 0.2, "startup_grace": 600.0},
    )
    assert get_state(probe, "controller", 60) == "unconfigured"
    assert probe.spin_until(_says(diags, name, "OK", "unconfigured"), 10, launch.check_alive)
    path = double_lane_change(200.0)
    probe.publisher(topics.REFERENCE_PATH).publish(
        path_from_points(np.stack([path.x, path.y], -1), time.time_ns(), "odom")
    )

    def feed(seconds: float) -> None:
        end = time.monotonic() + seconds
        x = 0.0
        while time.monotonic() < end:
            x += 0.2
            probe.publisher(topics.ESTIMATE).publish(
                odometry_from_state(STATE + [x, 0.0, 0.0, 0.0], time.time_ns(), "bicycle")
            )
            probe.spin(0.02)

    for transition, state in ((None, "unconfigured"), ("configure", "inactive")):
        if transition is not None:
            assert change_state(probe, "controller", transition, 60)
        assert get_state(probe, "controller") == state
        probe.publisher(topics.ESTIMATE)
        probe.spin(0.2)
        assert probe.node.count_subscribers(topics.ESTIMATE) == 0, f"subscribed while {state}"
        feed(0.5)
        assert not commands, f"commanded while {state}"
    assert probe.spin_until(_says(diags, name, "OK", "inactive"), 10)

    assert change_state(probe, "controller", "activate")
    assert probe.spin_until(lambda: probe.node.count_subscribers(topics.ESTIMATE) == 1, 10)
    feed(1.5)
    assert len(commands) >= 15, len(commands)  # 20 Hz
    assert probe.spin_until(_says(diags, name, "OK", "pure_pursuit running"), 10)

    count = len(commands)
    assert change_state(probe, "controller", "deactivate")
    probe.spin(0.3)
    # the stop, and the tick commands that were still in flight when deactivate was asked for
    after = sorted((stamp_to_ns(m.header.stamp), m) for _, m in commands[count:])
    stops = [m for _, m in after if (m.vector.x, m.vector.y) == (0.0, -2.0)]  # steering 0, brake_accel
    assert len(stops) == 1, f"{len(stops)} stop commands among {len(after)} after deactivate"
    assert after[-1][1] is stops[0], "the stop is the last command (by stamp)"
    count = len(commands)
    feed(1.0)
    assert len(commands) == count, "commands while inactive"
    assert probe.spin_until(_says(diags, name, "OK", "inactive"), 10)

    assert change_state(probe, "controller", "activate")
    feed(1.0)
    assert len(commands) >= count + 10
    launch.check_alive()


def test_a_failed_configure_leaves_the_estimator_up_with_error_and_can_be_retried(ros, tmp_path):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    models = tmp_path / "models"
    models.mkdir()
    path = models / "koopman_bicycle.npz"  # not there yet
    launch.start(
        "estimator",
        {"model_path": str(path), "use_sim_time": True, "autostart": False, "diagnostics_period": 0.2},
    )
    assert get_state(probe, "estimator", 60) == "unconfigured"
    assert not change_state(probe, "estimator", "configure", 60)
    assert get_state(probe, "estimator") == "unconfigured"
    name = "estimator: filter"
    assert probe.spin_until(
        _says(diags, name, "ERROR", "no model", "koopman_bicycle.npz"), 10, launch.check_alive
    )
    assert probe.spin_until(_says(diags, "estimator: runtime", "ERROR", "configure failed"), 10)
    probe.spin(1.5)  # still up, still saying why, with the periodic status
    launch.check_alive()
    assert status_level(_last(diags, name)) == "ERROR"
    with pytest.raises(LifecycleError, match="configure of estimator failed"):
        bring_up(probe, ["estimator"], 30)

    _install_shipped_koopman(models)  # the file is there now: a retry succeeds
    assert change_state(probe, "estimator", "configure", 60)
    assert get_state(probe, "estimator") == "inactive"
    assert probe.spin_until(_says(diags, name, "OK", "inactive"), 10, launch.check_alive)
    assert probe.spin_until(lambda: status_level(_last(diags, "estimator: runtime")) == "OK", 5)
    assert change_state(probe, "estimator", "cleanup")
    assert get_state(probe, "estimator") == "unconfigured"


def test_monitor_publishes_its_status_only_while_active_and_a_failed_configure_is_an_error(ros, tmp_path):
    launch, probe = ros
    status = probe.subscribe(topics.CERTIFICATE_STATUS)
    diags = probe.subscribe(topics.DIAGNOSTICS)
    events = probe.transition_events("certificate_monitor")
    common = {"use_sim_time": True, "autostart": False, "status_period": 0.2, "info_models": []}
    launch.start("certificate_monitor", common)
    missing = tmp_path / "models" / "koopman_bicycle.npz"
    missing.parent.mkdir()
    launch.start("certificate_monitor", dict(common, models=[str(missing)]), name="monitor_bad")

    def of(name: str) -> list:
        return [m for _, m in status if is_node_status(m.name, name)]

    for node in ("certificate_monitor", "monitor_bad"):
        assert get_state(probe, node, 60) == "unconfigured"
    assert probe.spin_until(
        _says(diags, "certificate_monitor: certificate", "OK", "unconfigured"), 10, launch.check_alive
    )
    assert change_state(probe, "certificate_monitor", "configure", 60)
    assert probe.spin_until(_says(diags, "certificate_monitor: certificate", "OK", "inactive"), 10)
    probe.spin(1.0)  # five status periods
    assert not of("certificate_monitor") and not of("monitor_bad"), "a status before activation"

    assert change_state(probe, "certificate_monitor", "activate")
    assert probe.spin_until(lambda: len(of("certificate_monitor")) >= 3, 10, launch.check_alive)
    first = of("certificate_monitor")[0]
    assert status_level(first) in ("OK", "WARN") and "gamma" in status_values(first), first.message

    assert change_state(probe, "certificate_monitor", "deactivate")
    assert probe.spin_until(_says(diags, "certificate_monitor: certificate", "OK", "inactive"), 10)
    count = len(of("certificate_monitor"))
    probe.spin(1.5)
    assert len(of("certificate_monitor")) == count, "status published while inactive"
    wanted = ["configuring", "inactive", "activating", "active", "deactivating", "inactive"]
    assert probe.spin_until(lambda: _in_order(_goals(events), wanted), 5), _goals(events)

    # a gating model that cannot be loaded fails the configure: up, unconfigured, ERROR naming the file on
    # /diagnostics and (fail-safe: a monitor that cannot check says so) on /certificate/status
    assert not change_state(probe, "monitor_bad", "configure", 60)
    assert get_state(probe, "monitor_bad") == "unconfigured"
    assert probe.spin_until(
        _says(diags, "monitor_bad: certificate", "ERROR", "koopman_bicycle.npz"), 10, launch.check_alive
    )
    assert probe.spin_until(lambda: bool(of("monitor_bad")), 10)
    assert (
        status_level(of("monitor_bad")[-1]) == "ERROR" and "does not exist" in of("monitor_bad")[-1].message
    )
    assert probe.spin_until(_says(diags, "monitor_bad: runtime", "ERROR", "configure failed"), 10)
    launch.check_alive()

    _install_shipped_koopman(missing.parent)  # retried with the file in place: configured
    assert change_state(probe, "monitor_bad", "configure", 60)
    assert probe.spin_until(
        _says(diags, "monitor_bad: certificate", "OK", "inactive"), 10, launch.check_alive
    )
    assert probe.spin_until(lambda: status_level(_last(diags, "monitor_bad: runtime")) == "OK", 5)


def test_autostart_by_default_and_shutdown_on_sigint(ros):
    launch, probe = ros
    estimates = probe.subscribe(topics.ESTIMATE)
    status = probe.subscribe(topics.CERTIFICATE_STATUS)
    diags = probe.subscribe(topics.DIAGNOSTICS)
    launch.start("estimator", {"use_sim_time": True, "diagnostics_period": 0.2})
    launch.start("certificate_monitor", {"use_sim_time": True, "status_period": 0.2, "info_models": []})
    for node in ("estimator", "certificate_monitor"):
        assert get_state(probe, node, 60) == "active"
    assert probe.spin_until(lambda: bool(status), 120, launch.check_alive), "no /certificate/status"
    assert status_level(status[-1][1]) in ("OK", "WARN"), status[-1][1].message
    for topic in INPUTS:
        assert probe.wait_for_subscribers(topic, 1, 10), topic
    _feed(probe, range(0, 5))
    assert probe.spin_until(lambda: len(estimates) >= 5, 10, launch.check_alive)
    assert probe.spin_until(_says(diags, "estimator: filter", "OK", "filtering"), 10)
    assert probe.spin_until(_says(diags, "estimator: runtime", "OK", "running"), 10)
    assert status_values(_last(diags, "estimator: runtime"))["lifecycle_state"] == "active"

    for node in ("estimator", "certificate_monitor"):
        proc = launch.nodes[node]
        proc.signal(signal.SIGINT)
        assert proc.process.wait(20) == 0
        assert "lifecycle: finalized" in proc.log(), proc.log()[-2000:]


def test_hooks_that_raise_fail_the_transition_and_never_kill_the_node():
    """In-process: the guarded hooks of ``ManagedNode`` (no DDS traffic needed)."""
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from std_msgs.msg import String

    from cert_mppi_ros.core.errors import CertMppiError
    from cert_mppi_ros.ros.managed import ManagedNode

    failing: set[str] = {"configure"}
    calls: list[tuple[str, bool]] = []  # (hook, lifecycle publisher enabled during it)

    class Node(ManagedNode):
        def _hook(self, name: str) -> None:
            calls.append((name, self.pub.is_activated))
            if name in failing:
                raise CertMppiError(f"{name} cannot")

        def configure(self) -> None:
            self._hook("configure")

        def activate(self) -> None:
            self._hook("activate")

        def deactivate(self) -> None:
            self._hook("deactivate")

        def shutdown(self) -> None:
            self._hook("shutdown")

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id_for(offset=next(_offsets) * 7))
    node = Node("managed_hooks", context=context)
    node.pub = node.create_lifecycle_publisher(String, "/managed_hooks/out", 10)
    success, failure = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
    try:
        assert node.trigger_configure() == failure
        assert node.lifecycle_state == "unconfigured" and "configure cannot" in node.lifecycle_error
        failing.clear()
        assert node.trigger_configure() == success  # a retry
        assert node.lifecycle_state == "inactive" and node.lifecycle_error == ""

        failing.add("activate")
        calls.clear()
        assert node.trigger_activate() == failure
        assert node.lifecycle_state == "inactive" and not node.pub.is_activated
        assert [c[0] for c in calls] == ["activate", "deactivate"]  # the half-done activation is undone
        failing.clear()
        assert node.trigger_activate() == success and node.pub.is_activated and node.is_active

        failing.add("deactivate")  # a deactivation completes all the same, and says why
        calls.clear()
        assert node.trigger_deactivate() == success
        assert calls == [("deactivate", True)]  # publishers still enabled in the hook (a stop command)
        assert node.lifecycle_state == "inactive" and not node.pub.is_activated
        assert "deactivate cannot" in node.lifecycle_error
        failing.clear()

        assert node.trigger_activate() == success and node.lifecycle_error == ""
        calls.clear()
        node.finish_lifecycle()  # shutdown from active: deactivate first
        assert [c[0] for c in calls] == ["deactivate", "shutdown"] and calls[0][1]
        assert node.lifecycle_state == "finalized" and not node.pub.is_activated
        node.finish_lifecycle()  # again: nothing to do
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _thread_policies(pid: int) -> set[tuple[int, int]]:
    """(policy, priority) of every thread of process ``pid``."""
    out = set()
    for name in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add((os.sched_getscheduler(int(name)), os.sched_getparam(int(name)).sched_priority))
        except ProcessLookupError:
            continue
    return out


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling calls")
def test_real_time_scheduling_applies_at_activation_and_bad_cpus_are_refused(ros, tmp_path):
    """``thread_priority`` / ``cpu_affinity`` (docs/ros.md, "Real-time scheduling"): a managed node runs
    configure at the normal policy and every thread at SCHED_FIFO from its activation, said on
    ``<node>: runtime``; where the system refuses, that status WARNs with the reason and nothing changed.
    The heap is frozen at activation."""
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    cpu = min(os.sched_getaffinity(0))
    proc = launch.start(
        "estimator",
        {"use_sim_time": True, "autostart": False, "thread_priority": 3, "cpu_affinity": [cpu]},
    )
    assert get_state(probe, "estimator", 60) == "unconfigured"
    assert change_state(probe, "estimator", "configure", 60)
    assert _thread_policies(proc.process.pid) == {(os.SCHED_OTHER, 0)}  # not before activation
    assert "scheduling" not in status_values(_last(diags, "estimator: runtime"))
    assert change_state(probe, "estimator", "activate", 30)
    assert probe.spin_until(
        lambda: "scheduling" in status_values(_last(diags, "estimator: runtime")), 10, launch.check_alive
    )
    values = status_values(_last(diags, "estimator: runtime"))
    assert int(values["frozen_objects"]) > 10_000  # the heap built by configure, out of later collections
    if "scheduling_error" not in values:
        assert values["scheduling"] == f"SCHED_FIFO 3, CPUs [{cpu}]"
        assert _thread_policies(proc.process.pid) == {(os.SCHED_FIFO, 3)}
        tasks = os.listdir(f"/proc/{proc.process.pid}/task")
        assert len(tasks) > 1 and all(os.sched_getaffinity(int(t)) == {cpu} for t in tasks)
        assert status_level(_last(diags, "estimator: runtime")) == "OK"
    else:  # no CAP_SYS_NICE here
        assert "not applied" in values["scheduling_error"]
        assert _thread_policies(proc.process.pid) == {(os.SCHED_OTHER, 0)}
        assert status_level(_last(diags, "estimator: runtime")) == "WARN"

    # a CPU the machine does not have: the plant refuses to start, naming the parameter
    missing = max(os.sched_getaffinity(0)) + 1000
    plant = launch.start("plant", {"cpu_affinity": [missing]}, name="plant_bad_cpus")
    assert plant.process.wait(60) == 2
    assert f"cpu_affinity=[{missing}]" in plant.log(), plant.log()[-2000:]
