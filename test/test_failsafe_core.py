"""The ROS-free pieces of the fail-safe behaviour: the stop, the call grid, degradation, the demo verdict."""

from __future__ import annotations

import numpy as np
import pytest

from cert_mppi_ros.control.stop import BrakeToHold, SpeedTracker
from cert_mppi_ros.control.supervisor import NOMINAL, STOP, ComputeStats, DegradationLog, Supervisor
from cert_mppi_ros.core.dynamics import rk4_step
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.ros.gate import call_steps, calls_between, is_call_stamp, is_call_step, step_index


def test_brake_to_hold_brakes_to_zero_and_never_reverses():
    stop = BrakeToHold(2, 1, brake_accel=-2.0, hold_time=0.1)
    np.testing.assert_allclose(stop.command(10.0), [0.0, -2.0])
    np.testing.assert_allclose(stop.command(0.1), [0.0, -1.0])  # deadbeat near zero: no overshoot
    np.testing.assert_allclose(stop.command(0.0), [0.0, 0.0])
    np.testing.assert_allclose(stop.command(-3.0), [0.0, 2.0])  # rolling backwards: back to zero
    np.testing.assert_allclose(stop.command(None), [0.0, 0.0])  # unknown speed: do not accelerate
    np.testing.assert_allclose(BrakeToHold(1, None).command(5.0), [0.0])  # Duffing: u = 0
    with pytest.raises(ConfigError, match="brake_accel"):
        BrakeToHold(2, 1, brake_accel=0.0)


def test_stop_without_estimates_brakes_the_bicycle_to_rest_and_holds():
    """The estimator dies at 10 m/s: the stop dead-reckons the speed from the commands it gives, brakes
    the real plant (RK4, friction 0.3, wind) to rest and holds it there for 20 s: never below zero."""
    plant = make_plant("bicycle")
    stopper = BrakeToHold(2, 1, brake_accel=-2.0, hold_time=0.1)
    tracker = SpeedTracker(plant, speed_index=3)
    supervisor = Supervisor(safe=None, stopper=stopper, speed=tracker)  # type: ignore[arg-type]
    state = np.array([0.0, 0.0, 0.0, 10.0])
    xi = np.array([0.3, 3.0])
    tracker.measured(0.0, state, xi)  # the last estimate (friction 0.3: braking is friction-limited)
    dt, speeds = 0.02, []
    command = np.zeros(2)
    for k in range(1, 1500):
        t = k * dt
        if k % 3 == 0:  # the watchdog stops at about 16 Hz; the plant holds the command in between
            command = supervisor.stop(t, "no estimate").command
        state = rk4_step(plant, t, state[None], command[None], xi[None], dt)[0]
        speeds.append(state[3])
    speeds = np.array(speeds)
    assert speeds.min() > -0.01, f"reversed to {speeds.min():.3f} m/s"
    assert abs(speeds[int(8 / dt) :]).max() < 0.02, "not at rest 8 s after a 10 m/s stop"
    assert supervisor.counts[STOP] > 400


def test_speed_tracker_rolls_the_plant_model_forward_with_the_commands():
    plant = make_plant("bicycle")
    tracker = SpeedTracker(plant, speed_index=3)
    assert tracker.speed(1.0) is None
    xi = np.array([0.9, 0.0])
    tracker.measured(1.0, np.array([0.0, 0.0, 0.0, 8.0]), xi)
    assert tracker.speed(5.0) == 8.0  # no command of ours yet: nothing to roll forward with
    tracker.commanded(1.0, np.array([0.0, -2.0]))
    grip = 0.9 * 9.81
    expected = (
        8.0 + (grip * np.tanh(-2.0 / grip) - 0.02 * 6.4) * 1.5
    )  # friction-limited braking, drag at ~6.4 m/s
    assert tracker.speed(2.5) == pytest.approx(expected, abs=0.01)
    tracker.measured(11.0, np.array([0.0, 0.0, 0.0, 4.0]), xi)  # a new estimate restarts from it
    assert tracker.speed(11.0) == pytest.approx(4.0)


def test_supervisor_records_every_command_for_the_stop():
    class Fixed:
        def reset(self):
            pass

        def command(self, time, state, extrinsic):
            return np.array([0.1, -1.0])

    tracker = SpeedTracker(make_plant("bicycle"), speed_index=3)
    supervisor = Supervisor(safe=Fixed(), stopper=BrakeToHold(2, 1), speed=tracker, nominal=Fixed())
    decision = supervisor.command(0.0, np.array([0.0, 0.0, 0.0, 6.0]), np.array([0.9, 0.0]))
    assert decision.mode == NOMINAL
    assert tracker.speed(2.0) == pytest.approx(4.0, abs=0.3)  # 6 m/s, then about -1 m/s^2 for 2 s
    assert supervisor.stop(2.0, "stale").command[1] == pytest.approx(-2.0)
    nan = supervisor.command(3.0, np.array([0.0, np.nan, 0.0, 6.0]), np.array([0.9, 0.0]))
    assert nan.mode == STOP and np.isfinite(nan.command).all()


def test_a_vehicle_far_off_its_path_is_driven_by_the_safe_mode_until_it_is_back():
    """The tracking-error watchdog: above max_tracking_error the model-free safe mode drives (an MPPI
    whose model mispredicts a sliding vehicle can oscillate away from the path); it hands back only
    below half the limit (no chattering at the threshold); off (limit 0) nothing changes."""
    from cert_mppi_ros.control.supervisor import SAFE
    from cert_mppi_ros.core.paths import ReferencePath

    class Fixed:
        def __init__(self, steer):
            self.steer = steer

        def reset(self):
            pass

        def command(self, time, state, extrinsic):
            return np.array([self.steer, 0.0])

    path = ReferencePath.from_waypoints(np.array([[0.0, 0.0], [100.0, 0.0]]))
    supervisor = Supervisor(
        safe=Fixed(-0.1), stopper=BrakeToHold(2, 1), nominal=Fixed(0.1), tracking_error=path.distance
    )
    supervisor.tracking_limit = 2.0
    xi = np.array([0.9, 0.0])
    modes = []
    for lateral in (0.5, 1.9, 2.5, 1.5, 1.01, 0.99, 0.5, -2.2, np.nan):
        decision = supervisor.command(0.0, np.array([50.0, lateral, 0.0, 10.0]), xi)
        modes.append(decision.mode)
    assert modes == [NOMINAL, NOMINAL, SAFE, SAFE, SAFE, NOMINAL, NOMINAL, SAFE, STOP]
    assert "max_tracking_error=2 m" in supervisor.command(0.0, np.array([50.0, 3.0, 0.0, 10.0]), xi).reason
    supervisor.tracking_limit = 0.0
    assert supervisor.command(0.0, np.array([50.0, 30.0, 0.0, 10.0]), xi).mode == NOMINAL


@pytest.mark.parametrize("rate", [20.0, 10.0, 50.0, 7.0, 33.3, 12.5, 0.3])
def test_the_o1_call_grid_matches_the_closed_loop_grid(rate):
    dt = 0.02
    grid = call_steps(600, dt, rate)
    offline = set(np.unique(np.ceil(np.arange(0.0, 600 * dt, 1.0 / rate) * 50.0 - 1e-9)).astype(int).tolist())
    assert grid == {k for k in offline if k < 600}
    assert [k for k in range(600) if is_call_step(k, dt, rate)] == sorted(grid)
    for first, last in ((0, 1), (0, 7), (3, 40), (17, 599)):
        assert calls_between(first, last, dt, rate) == len([k for k in grid if first < k < last])


def test_call_grid_is_constant_time_for_wall_clock_stamps():
    stamp = 1_800_000_000_000_000_000 + 3_000_000  # 1.8e9 s, off the grid by 3 ms
    k = step_index(stamp, 0.02)
    assert k == 90_000_000_000
    assert is_call_stamp(stamp, 0.02, 20.0) == is_call_step(k, 0.02, 20.0)
    assert calls_between(0, k, 0.02, 20.0) == pytest.approx(0.4 * k, abs=2)
    with pytest.raises(ConfigError, match="control_rate"):
        is_call_step(3, 0.02, 100.0)


def test_degradation_log_forgets_after_its_window_and_compute_stats_stay_bounded():
    log = DegradationLog(window=5.0)
    log.add("stale input", now=0.0)
    log.add("skipped control steps", 3, now=1.0)
    assert log.recent(2.0) == {"stale input": 1, "skipped control steps": 3}
    assert log.recent(5.5) == {"skipped control steps": 3}
    assert log.recent(7.0) == {}
    stats = ComputeStats(keep=100)
    for ms in range(1000):
        stats.add(float(ms))
    assert stats.count == 1000 and len(stats.recent) == 100 and stats.summary()["compute_ms_max"] == 999.0


def test_demo_verdict_and_unknown_parameter_names():
    from cert_mppi_ros.rostools.episode import EXIT_CODES, DemoConfig, degradation, verdict

    clean = {
        "complete": True,
        "controller": {"steps_safe": "0", "steps_stop": "0"},
        "monitor": {"level": "OK"},
    }
    assert degradation(clean) == [] and verdict(clean) == "ok"
    safe = {**clean, "controller": {"steps_safe": "240", "steps_stop": "0"}}
    assert verdict(safe) == "degraded" and EXIT_CODES["degraded"] == 3
    assert "240 control steps in safe mode" in degradation(safe)
    stale = {
        **clean,
        "controller": {"stale_drops": "20"},
        "mode": "realtime",
        "plant": {"deadline_misses": "2"},
    }
    assert degradation(stale) == ["20 estimates dropped as stale", "2 late plant ticks"]
    assert verdict({**clean, "failure": "the episode did not finish"}) == "failed"
    fault = {**safe, "faults": [{"fault": "estimator:KILL@2", "ok": False}]}
    assert verdict(fault) == "failed"
    refused = {
        **clean,
        "scheduling": {"controller": "normal", "plant": "SCHED_FIFO 52"},
        "scheduling_refused": {"controller": "SCHED_FIFO 50 not applied: Operation not permitted"},
    }
    assert degradation(refused) == ["controller: SCHED_FIFO 50 not applied: Operation not permitted"]
    assert verdict(refused) == "degraded"
    with pytest.raises(ConfigError, match=r"'sampels'.*did you mean 'samples'"):
        DemoConfig(overrides={"controller": {"sampels": 10}})
    from cert_mppi_ros.rostools.episode import node_parameters

    loop = node_parameters(
        DemoConfig(mode="realtime", realtime_priority=50, overrides={"plant": {"thread_priority": 70}})
    )
    priorities = {node: loop[node].get("thread_priority", 0) for node in loop}
    assert priorities == {
        "recorder": 0,
        "certificate_monitor": 0,
        "estimator": 51,
        "controller": 50,
        "plant": 70,
    }
    with pytest.raises(ConfigError, match="realtime_priority=98"):
        DemoConfig(realtime_priority=98)  # the plant would get 100


def test_fault_specs_are_parsed_or_refused_with_the_text():
    from cert_mppi_ros.rostools.faults import Fault, plant_mutes

    fault = Fault.parse("estimator:kill@8")
    assert (fault.node, fault.signal, fault.time) == ("estimator", "KILL", 8.0)
    mute = Fault.parse("mute:/plant/extrinsic@2.5")
    assert mute.mute == "/plant/extrinsic" and plant_mutes([fault, mute]) == ["/plant/extrinsic@2.5"]
    for bad in ("estimator:KILL", "nobody:KILL@1", "estimator:HUP@1", "mute:/nope@1", "plant:STOP@-1"):
        with pytest.raises(ConfigError, match="--fault"):
            Fault.parse(bad)


def test_a_raising_callback_does_not_kill_the_node(monkeypatch):
    """run_node catches what a callback raises (here MemoryError and ValueError, as a huge stamp or a bad
    coordinate once raised), reports it, calls the node's hook, and keeps spinning."""
    from rclpy.node import Node

    from cert_mppi_ros.ros.runtime import run_node
    from cert_mppi_ros.rostools.launch import domain_id_for

    seen: list[BaseException] = []

    class Flaky(Node):
        def __init__(self) -> None:
            super().__init__("flaky")
            self.calls = 0
            self.done = False
            self.create_timer(0.01, self.tick)

        def tick(self) -> None:
            self.calls += 1
            if self.calls == 1:
                raise MemoryError("asked for 410 GiB")
            if self.calls == 2:
                raise ValueError("coordinate 1e300")
            self.done = self.calls >= 5

        def on_callback_error(self, exc: BaseException) -> None:
            seen.append(exc)

    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id_for(offset=977)))
    assert run_node(Flaky, "flaky", "a node whose callbacks raise", (), []) == 0
    assert [type(e) for e in seen] == [MemoryError, ValueError]


def test_controller_status_roll_up_levels_and_order():
    """The controller's status roll-up (control.supervisor.roll_up): the worst level wins, the parts say
    why, most important first, and a node that is not active says its lifecycle state first."""
    from cert_mppi_ros.control.supervisor import roll_up

    base = dict(
        mode="nominal",
        reason="",
        nominal_error="",
        certificate_ok=True,
        certificate_reason="",
        recent={},
        window=5.0,
        algorithm="mppi",
    )
    assert roll_up(**base) == ("OK", ["mppi running"])
    assert roll_up(**dict(base, mode="")) == ("OK", ["waiting for inputs"])
    level, parts = roll_up(**dict(base, mode="stop", reason="no /odom for over 0.4 s"))
    assert level == "WARN" and parts == ["stop command: no /odom for over 0.4 s"]
    level, parts = roll_up(**dict(base, certificate_ok=False, certificate_reason="ERROR: gamma"))
    assert level == "WARN" and parts == ["will use safe mode: ERROR: gamma"]
    # a model that did not load is an ERROR even while the safe mode drives well
    level, parts = roll_up(
        **dict(base, mode="safe", reason="nominal unavailable", nominal_error="missing.pt")
    )
    assert level == "ERROR" and parts == ["safe mode: nominal unavailable"]
    level, parts = roll_up(**dict(base, nominal_error="missing.pt", recent={"stale input": 3}))
    assert level == "ERROR"
    assert parts == ["nominal controller unavailable: missing.pt", "degraded (last 5 s): 3 stale input"]
    level, parts = roll_up(**dict(base, recent={"deadline misses": 2, "skipped control steps": 1}))
    assert level == "WARN" and parts == ["degraded (last 5 s): 2 deadline misses, 1 skipped control steps"]
    level, parts = roll_up(**dict(base, mode="stop", reason="x", lifecycle_state="inactive"))
    assert level == "WARN" and parts == ["inactive: built, not subscribed, publishing no command"]
    level, parts = roll_up(**dict(base, lifecycle_state="unconfigured", nominal_error="bad"))
    assert level == "ERROR"
    assert parts == [
        "unconfigured: no controller built, waiting for configure",
        "nominal controller unavailable: bad",
    ]


def test_the_tracked_path_distance_decides_like_the_global_projection():
    """PathDistance (the controller's per-step check, O(window)) against ReferencePath.distance (O(path))
    along a drive with noise and a jump: equal whenever either exceeds exact_above, and never below."""
    from cert_mppi_ros.core.paths import PathDistance, double_lane_change

    path = double_lane_change(600.0)
    tracked = PathDistance(path, exact_above=1.0)
    rng = np.random.default_rng(0)
    for k in range(400):
        s = 1.2 * k if k < 200 else 400.0 + 1.2 * (k - 200)  # a jump of 160 m at k = 200
        pose = path.sample(s)
        offset = rng.normal(0.0, 0.8) if k % 50 else 3.0
        state = np.array(
            [pose[0] - offset * np.sin(pose[2]), pose[1] + offset * np.cos(pose[2]), pose[2], 10.0]
        )
        exact, local = path.distance(state), tracked(state)
        assert local >= exact - 1e-9
        if max(local, exact) > 1.0:
            assert local == pytest.approx(exact, abs=1e-9), (k, local, exact)


def test_a_wall_clock_reaction_is_charged_only_for_the_time_the_machine_ran(monkeypatch):
    """``_stall_s``: the plant's late ticks (more than 1.5 periods apart) inside the reaction window are the
    machine's stall, taken off a wall-clock reaction; on-time ticks and lockstep runs take off nothing."""
    from types import SimpleNamespace

    import cert_mppi_ros.data.bag as bag_module
    from cert_mppi_ros.rostools.faults import _stall_s

    ms = 1_000_000
    ticks = [0, 20, 40, 60, 1310, 1330, 1350, 1400, 1420]  # [ms]: a 1.25 s gap and a 50 ms one
    monkeypatch.setattr(
        bag_module, "read_bag", lambda path, topics: [SimpleNamespace(log_time=t * ms) for t in ticks]
    )
    realtime = {"mode": "realtime", "rate": 50.0}
    assert _stall_s(None, 0, 1420 * ms, realtime) == pytest.approx(1.23 + 0.03)
    assert _stall_s(None, 1310 * ms, 1350 * ms, realtime) == 0.0  # on time inside the window
    assert _stall_s(None, 0, 1420 * ms, {"mode": "lockstep"}) == 0.0


@pytest.mark.parametrize("speed", [0.05, 0.3, 1.0, 4.0, 12.0])
def test_a_stop_command_held_through_a_stall_never_reverses(speed):
    """A stop command held for its whole ``hold_time`` (a machine stall: no newer command comes) brakes to
    zero at most: v + a * hold_time >= 0, and the strongest braking is used above the ramp."""
    stop = BrakeToHold(2, 1, brake_accel=-2.0, hold_time=0.5)
    accel = stop.command(speed)[1]
    assert accel <= 0.0
    assert speed + accel * 0.5 >= -1e-12, f"held 0.5 s from {speed} m/s: reverses to {speed + accel * 0.5}"
    if speed > 2.0 * 0.5:
        assert accel == -2.0
