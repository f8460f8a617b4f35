"""``plant`` node: simulates a benchmark at 50 Hz and publishes its state, measurements, xi and ``/clock``.

Each step ``k`` (time ``t_k = k dt``) publishes, all stamped ``t_k``: ``/clock``; ``/plant/odom_true`` (the
true state); ``/plant/odom_measured`` (state plus seeded Gaussian noise, the noise covariance in the
message); ``/plant/extrinsic`` (xi over ``[t_k, t_k+1)``); ``/plant/control_applied`` (the clipped control
that was applied over ``[t_k-1, t_k)``, zeros at k = 0). The reference path is latched on
``/reference/path`` (bicycle). Commands arrive on ``/controller/command``.

Modes: ``lockstep`` (deterministic: at each controller call step, see
:func:`~cert_mppi_ros.ros.gate.call_steps`, the plant waits for the command stamped ``t_k``; between
calls it holds the last command, as :func:`cert_mppi_ros.plants.simulate.run_closed_loop` does) and
``realtime`` (a wall-clock timer at the plant rate applies the newest command; a tick more than 1.5
periods after the previous one counts as a deadline miss, and the real-time factor sim time / wall time
is reported, both
deadline misses on ``/diagnostics``). The simulation is the same RK4 step of the same plant class as
every offline experiment.

Like a vehicle's base, the plant stops on its own when commands stop arriving: in real time when the
newest command is older than ``command_timeout`` (simulated seconds), in lockstep when the command of a
call step has not come for ``lockstep_timeout`` wall seconds, it applies
:class:`~cert_mppi_ros.control.stop.BrakeToHold` on its true speed (brake at up to ``brake_accel`` to
zero speed and hold; never reverse) and reports WARN until commands return. ``mute`` silences chosen
output topics from a simulated time on (fault injection: ``'/plant/extrinsic@8'``). The ``fault_*``
parameters inject the faults of :mod:`cert_mppi_ros.plants.faults` from ``fault_start`` on: a reported xi
that differs from the truth (``fault_reported_extrinsic: [0.9, .nan]``, a stuck friction estimate), a true
xi outside the trained range, an actuator gain or offset; ``/plant/control_applied`` then carries what the
actuators delivered, ``/plant/extrinsic`` what is reported. ``/diagnostics`` names the fault.
"""

from __future__ import annotations

import time as wallclock

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from cert_mppi_ros.control.stop import BrakeToHold
from cert_mppi_ros.core.errors import CertMppiError, ConfigError
from cert_mppi_ros.plants import get_benchmark, make_plant
from cert_mppi_ros.plants.benchmark import BENCHMARKS
from cert_mppi_ros.plants.faults import PlantFault
from cert_mppi_ros.plants.scenario import scenario_from_parameters
from cert_mppi_ros.plants.simulate import PlantSimulation
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import (
    array_from_vector,
    ns_to_stamp,
    odometry_from_state,
    path_from_points,
    seconds_to_ns,
    stamp_to_ns,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import TASKS, DiagnosticsReporter
from cert_mppi_ros.ros.gate import call_steps
from cert_mppi_ros.ros.params import SCHEDULING_SPECS, VEHICLE_SPECS, ParamSpec, declare, vehicle_parameters
from cert_mppi_ros.ros.runtime import wall_timer

DESCRIPTION = """Simulate a benchmark plant (kinematic bicycle or Duffing) at the plant rate and publish its true
and noisy state as nav_msgs/Odometry, the extrinsic input xi and the applied control as
geometry_msgs/Vector3Stamped, /clock, and the latched reference path; apply commands from
/controller/command (lockstep: deterministic, waits for the command of each controller step;
realtime: wall-clock timer)."""


def default_noise(benchmark: str) -> list[float]:
    """The benchmark's odometry noise std (its record's ``measurement_std``): the R the shipped Koopman
    estimator assumes, so filter and sensor agree."""
    return list(get_benchmark(benchmark).measurement_std)


SPECS = (
    ParamSpec("benchmark", "bicycle", "plant to simulate", choices=BENCHMARKS),
    *VEHICLE_SPECS,  # the simulated vehicle (bicycle): the same parameters the controller takes
    ParamSpec("mode", "lockstep", "lockstep (deterministic) or realtime", choices=("lockstep", "realtime")),
    ParamSpec("rate", 50.0, "plant rate [Hz] (dt = 1/rate)", low=1.0, high=1000.0),
    ParamSpec("control_rate", 20.0, "controller call rate [Hz] on the plant grid (lockstep)", low=0.1),
    ParamSpec("duration", 12.0, "episode length [s]; the plant stops stepping after it", low=0.02),
    ParamSpec("speed", 10.0, "bicycle: initial and reference speed [m/s]", low=0.1, high=40.0),
    ParamSpec("mu_before", 0.9, "bicycle: friction before drop_time", low=0.3, high=0.9),
    ParamSpec("mu_after", 0.3, "bicycle: friction after drop_time", low=0.3, high=0.9),
    ParamSpec("drop_time", 5.0, "bicycle: time of the friction step [s]", low=0.0),
    ParamSpec("wind", 3.0, "bicycle: lateral wind [m/s]", low=-6.0, high=6.0),
    ParamSpec("amplitude_w", 0.5, "duffing: disturbance amplitude a_w", low=0.0, high=1.0),
    ParamSpec(
        "extrinsic_schedule",
        "",
        "override xi as 't0:v,v;t1:v,v' (e.g. '0:0.9,3;5:0.3,3'); empty: from the parameters above",
    ),
    ParamSpec(
        "waypoints_csv", "", "bicycle: reference path from an x,y CSV instead of the double lane change"
    ),
    ParamSpec("initial_state", [], "initial state (n values); empty: the scenario's", array_of="double"),
    ParamSpec(
        "noise_std",
        [],
        "measurement noise std per state entry; empty: the R of the shipped Koopman estimator",
        array_of="double",
    ),
    ParamSpec("seed", 0, "seed of the measurement noise", low=0),
    ParamSpec("frame_id", "odom", "world frame of the odometry and the path"),
    ParamSpec("child_frame_id", "base_link", "body frame of the odometry"),
    ParamSpec("command_frame_id", "base_link", "frame_id a command must carry"),
    ParamSpec(
        "wait_for", [], "wait before step 0 until 'topic:count' subscribers are matched", array_of="string"
    ),
    ParamSpec(
        "wait_timeout", 30.0, "give up waiting for wait_for after this many seconds (then start)", low=0.0
    ),
    ParamSpec("start_delay", 0.0, "wall seconds to wait before step 0 (after wait_for)", low=0.0),
    ParamSpec(
        "lockstep_warn_after", 2.0, "lockstep: WARN when a command is awaited longer [s wall]", low=0.01
    ),
    ParamSpec(
        "command_timeout",
        0.5,
        "realtime: brake to a stop when the newest command is older than this [s sim]",
        low=0.0,
    ),
    ParamSpec(
        "lockstep_timeout",
        5.0,
        "lockstep: brake to a stop when a call step's command has not come for this long [s wall]",
        low=0.01,
    ),
    ParamSpec("brake_accel", -2.0, "own stop: strongest braking [m/s^2]", low=-4.0, high=-0.1),
    ParamSpec(
        "mute",
        [],
        "fault injection: stop publishing 'topic@t' from simulated time t [s] on",
        array_of="string",
    ),
    ParamSpec(
        "fault_start", 0.0, "fault injection: the fault_* parameters act from this time on [s sim]", low=0.0
    ),
    ParamSpec(
        "fault_reported_extrinsic",
        [],
        "fault injection: xi published on /plant/extrinsic per entry (NaN: the truth), e.g. [0.9, NaN] "
        "(a stuck friction estimate); empty: the truth",
        array_of="double",
    ),
    ParamSpec(
        "fault_true_extrinsic",
        [],
        "fault injection: xi the physics uses per entry (NaN: the scenario's), e.g. [0.15, NaN] (friction "
        "below the trained range); empty: the scenario's",
        array_of="double",
    ),
    ParamSpec(
        "fault_control_gain",
        [],
        "fault injection: actuators deliver gain * command + offset (bicycle [steering, accel]); empty: 1",
        array_of="double",
    ),
    ParamSpec(
        "fault_control_offset", [], "fault injection: see fault_control_gain; empty: 0", array_of="double"
    ),
    *SCHEDULING_SPECS,  # thread_priority, cpu_affinity (docs/ros.md, "Real-time scheduling")
)


class PlantNode(Node):
    """The plant as a ROS node (topics and modes in the module docstring)."""

    def __init__(self) -> None:
        super().__init__("plant")
        self.values = declare(self, SPECS)
        v = self.values
        self.scenario = scenario_from_parameters(v)
        benchmark = v["benchmark"]
        noise = v["noise_std"] or default_noise(benchmark)
        self.sim = PlantSimulation(
            self.scenario,
            1.0 / v["rate"],
            np.asarray(noise),
            v["seed"],
            vehicle_parameters(v),
            fault_from_parameters(v, benchmark),
        )
        self.noise_cov = np.diag(np.asarray(noise, dtype=float) ** 2)
        self.lockstep = v["mode"] == "lockstep"
        self.calls = call_steps(self.sim.steps + 1, self.sim.dt, v["control_rate"])
        self.wait_for = [_parse_wait(item) for item in v["wait_for"]]
        self.started = False
        self.commands: dict[int, np.ndarray] = {}  # stamp -> command (lockstep)
        self.used_stamp = -1  # stamp of the last command the lockstep plant applied
        self.latest: tuple[int, np.ndarray] | None = None  # (stamp, command) (realtime)
        self.held = np.zeros(self.sim.plant.control_dim)
        self.waiting_since: float | None = None
        self.created = wallclock.monotonic()
        self.deadline_misses = 0
        self.ticks = 0
        self.max_interval = 0.0
        self.rt_start: float | None = None
        self.last_tick: float | None = None
        self.finished_logged = False
        self.mute = [_parse_mute(item) for item in v["mute"]]
        self.stopper = BrakeToHold(
            self.sim.plant.control_dim,
            get_benchmark(benchmark).accel_control,
            brake_accel=v["brake_accel"],
            hold_time=2.0 * self.sim.dt,
        )
        self.speed_state = get_benchmark(benchmark).speed_state
        self.own_stops = 0  # steps the plant braked on its own (no command)

        self.pub_clock = self.create_publisher(Clock, topics.CLOCK, qos.CLOCK)
        self.pub_true = self.create_publisher(Odometry, topics.ODOM_TRUE, qos.STREAM)
        self.pub_measured = self.create_publisher(Odometry, topics.ODOM_MEASURED, qos.STREAM)
        self.pub_extrinsic = self.create_publisher(Vector3Stamped, topics.EXTRINSIC, qos.STREAM)
        self.pub_applied = self.create_publisher(Vector3Stamped, topics.CONTROL_APPLIED, qos.STREAM)
        self.pub_path = self.create_publisher(PathMsg, topics.REFERENCE_PATH, qos.LATCHED)
        self.publishers_by_topic = {
            topics.CLOCK: self.pub_clock,
            topics.ODOM_TRUE: self.pub_true,
            topics.ODOM_MEASURED: self.pub_measured,
            topics.EXTRINSIC: self.pub_extrinsic,
            topics.CONTROL_APPLIED: self.pub_applied,
            topics.REFERENCE_PATH: self.pub_path,
        }
        self.create_subscription(Vector3Stamped, topics.COMMAND, self.on_command, qos.STREAM)
        self.diag = DiagnosticsReporter(self, TASKS["plant"])
        self.diag.report(
            "OK",
            "waiting to start",
            mode=v["mode"],
            benchmark=benchmark,
            steps=self.sim.steps,
            fault=self.sim.fault.describe(),
        )
        if self.scenario.path is not None:
            path = self.scenario.path
            points = np.stack([path.x, path.y], -1)
            self.pub_path.publish(path_from_points(points, 0, v["frame_id"], headings=path.heading))
        self.start_timer = wall_timer(self, 0.05, self.try_start)
        self.watch_timer = wall_timer(self, 0.5, self.watch)
        self.rt_timer = None

    # -- start-up ------------------------------------------------------------------------
    def try_start(self) -> None:
        waited = wallclock.monotonic() - self.created
        missing = []
        for topic, count in self.wait_for:
            publisher = self.publishers_by_topic.get(topic)
            have = (
                publisher.get_subscription_count() if publisher is not None else self.count_subscribers(topic)
            )
            if have < count:
                missing.append(f"{topic} ({have}/{count})")
        if missing and waited < self.values["wait_timeout"]:
            self.diag.report("OK", "waiting for subscribers: " + ", ".join(missing))
            return
        if missing:
            self.diag.report("WARN", "started without subscribers: " + ", ".join(missing))
        if waited < self.values["start_delay"]:
            return
        self.start_timer.cancel()
        self.started = True
        if self.diag.level == "OK":
            self.diag.report("OK", "running")
        self.publish_step()
        if self.lockstep:
            self.advance()
            wall_timer(self, 0.05, self.poll_lockstep)
        else:
            self.rt_start = wallclock.monotonic()
            self.rt_timer = wall_timer(self, self.sim.dt, self.realtime_tick)

    # -- publishing ------------------------------------------------------------------------
    def publish_step(self) -> None:
        v, sim = self.values, self.sim
        stamp = seconds_to_ns(sim.time)
        muted = {topic for topic, start in self.mute if sim.time >= start - 1e-9}
        clock = Clock()
        clock.clock = ns_to_stamp(stamp)
        if topics.CLOCK not in muted:
            self.pub_clock.publish(clock)
        bench = v["benchmark"]
        if topics.ODOM_TRUE not in muted:
            self.pub_true.publish(
                odometry_from_state(sim.state, stamp, bench, v["frame_id"], v["child_frame_id"])
            )
        measured = sim.measure()  # drawn even when muted: the noise sequence does not depend on faults
        if topics.ODOM_MEASURED not in muted:
            self.pub_measured.publish(
                odometry_from_state(
                    measured, stamp, bench, v["frame_id"], v["child_frame_id"], self.noise_cov
                )
            )
        if topics.EXTRINSIC not in muted:
            self.pub_extrinsic.publish(vector_from_array(sim.reported_extrinsic, stamp, "extrinsic"))
        if topics.CONTROL_APPLIED not in muted:
            self.pub_applied.publish(vector_from_array(sim.applied, stamp, v["command_frame_id"]))
        self.diag.update(time=f"{sim.time:.2f}", step=sim.k)
        if sim.k >= sim.steps:
            self.finish()

    def finish(self) -> None:
        if not self.finished_logged:
            self.finished_logged = True
            extra = {}
            if not self.lockstep:
                extra = self.realtime_stats()
            self.diag.report("OK", "finished", **extra)
            if self.rt_timer is not None:
                self.rt_timer.cancel()

    # -- commands --------------------------------------------------------------------------
    def on_command(self, msg: Vector3Stamped) -> None:
        if self.done_stepping():
            return
        stamp = stamp_to_ns(msg.header.stamp)
        if msg.header.frame_id != self.values["command_frame_id"]:
            self.diag.drop(
                "frame_id",
                f"{topics.COMMAND}: frame_id {msg.header.frame_id!r}, expected "
                f"{self.values['command_frame_id']!r}",
            )
            return
        try:
            command = array_from_vector(msg, self.sim.plant.control_dim)
        except CertMppiError as exc:
            self.diag.drop("non_finite", f"{topics.COMMAND}: {exc}")
            return
        now = seconds_to_ns(self.sim.time)
        if stamp - now > 1_000_000_000:  # more than a second ahead of the plant: another epoch, or garbage
            self.diag.drop(
                "future",
                f"{topics.COMMAND}: stamp {stamp / 1e9:.3f} s is ahead of the plant ({now / 1e9:.3f} s)",
            )
            return
        if self.lockstep:
            if stamp < now or stamp <= self.used_stamp:
                self.diag.drop(
                    "stale",
                    f"{topics.COMMAND}: stamp {stamp / 1e9:.3f} s is past (plant at {now / 1e9:.3f} s)",
                )
                return
            self.commands[stamp] = command  # a later command for a step not yet taken replaces an earlier one
            self.advance()
        else:
            if self.latest is not None and stamp <= self.latest[0]:
                self.diag.drop(
                    "out_of_order",
                    f"{topics.COMMAND}: stamp {stamp / 1e9:.3f} s is not after {self.latest[0] / 1e9:.3f} s",
                )
                return
            self.latest = (stamp, command)
            self.latest_wall = wallclock.monotonic()

    latest_wall = -1e18  # wall time the newest command arrived (real time)

    def done_stepping(self) -> bool:
        return self.sim.k >= self.sim.steps

    def advance(self) -> None:
        """Lockstep: step while the command the current step needs is there."""
        sim = self.sim
        while self.started and not self.done_stepping():
            if sim.k in self.calls:
                stamp = seconds_to_ns(sim.time)
                if stamp in self.commands:
                    self.held = self.commands.pop(stamp)
                    self.waiting_since = None
                    for s in [s for s in self.commands if s < stamp]:
                        del self.commands[s]
                    if self.own_stopping:
                        self.own_stopping = False
                        self.diag.report("OK", "running")
                else:
                    now = wallclock.monotonic()
                    if self.waiting_since is None:
                        self.waiting_since = now
                    # once braking on its own, the plant waits one control period per call step (about
                    # real time), so a controller that comes back takes over again
                    limit = 0.05 if self.own_stopping else self.values["lockstep_timeout"]
                    if now - self.waiting_since < limit:
                        return
                    self.waiting_since = None
                    self.start_own_stop(
                        f"no command for t={sim.time:.2f} s within lockstep_timeout "
                        f"{self.values['lockstep_timeout']:g} s"
                    )
            if self.own_stopping:
                self.held = self.own_stop_command()
            sim.step(self.held)
            self.publish_step()

    def poll_lockstep(self) -> None:
        """Lockstep: re-check a call step whose command is late (the own stop after lockstep_timeout)."""
        if self.waiting_since is not None:
            self.advance()

    def realtime_tick(self) -> None:
        sim = self.sim
        if self.done_stepping():
            return
        now = wallclock.monotonic()
        interval = now - (self.last_tick if self.last_tick is not None else now)
        self.last_tick = now
        self.ticks += 1
        self.max_interval = max(self.max_interval, interval)
        if interval > 1.5 * sim.dt:
            self.deadline_misses += 1
        stamp, command = self.latest if self.latest is not None else (0, self.held)
        # by the stamp (simulated seconds) and by arrival (wall seconds): neither can keep an old command
        age = max(sim.time - stamp / 1e9, now - self.latest_wall if self.latest is not None else 0.0)
        if age > self.values["command_timeout"]:
            self.start_own_stop(
                f"newest command is older than command_timeout {self.values['command_timeout']:g} s"
            )
            self.held = self.own_stop_command()
        else:
            if self.own_stopping:
                self.own_stopping = False
                self.diag.report("OK", "running")
            self.held = command
        sim.step(self.held)
        self.publish_step()
        self.diag.update(**self.realtime_stats())

    own_stopping = False

    def start_own_stop(self, reason: str) -> None:
        """Commands stopped arriving: brake to zero speed and hold, on the plant's own true speed."""
        if not self.own_stopping:
            self.own_stopping = True
            self.diag.report("WARN", f"braking to a stop on its own: {reason}")

    def own_stop_command(self) -> np.ndarray:
        self.own_stops += 1
        self.diag.update(own_stop_steps=self.own_stops)
        speed = None if self.speed_state is None else float(self.sim.state[self.speed_state])
        return self.stopper.command(speed)

    def realtime_stats(self) -> dict:
        """Deadline misses (ticks > 1.5 periods after the previous), the longest tick interval and the
        real-time factor (simulated / wall time since the first tick)."""
        wall = (self.last_tick or 0.0) - (self.rt_start or 0.0)
        return {
            "deadline_misses": self.deadline_misses,
            "ticks": self.ticks,
            "max_interval_ms": self.max_interval * 1e3,
            "realtime_factor": self.sim.time / wall if wall > 0 else float("nan"),
        }

    def watch(self) -> None:
        if self.waiting_since is not None and self.started and not self.done_stepping():
            waited = wallclock.monotonic() - self.waiting_since
            if waited > self.values["lockstep_warn_after"]:
                self.diag.report(
                    "WARN", f"lockstep: waiting {waited:.1f} s for the command of t={self.sim.time:.2f} s"
                )
        elif self.diag.level == "WARN" and self.diag.message.startswith("lockstep"):
            self.diag.report("OK", "running")


def fault_from_parameters(values: dict, benchmark: str) -> PlantFault:
    """The :class:`~cert_mppi_ros.plants.faults.PlantFault` of the ``fault_*`` parameters."""
    plant = make_plant(benchmark)
    return PlantFault(
        plant.control_dim,
        plant.extrinsic_dim,
        start=float(values["fault_start"]),
        reported_extrinsic=tuple(values["fault_reported_extrinsic"]),
        true_extrinsic=tuple(values["fault_true_extrinsic"]),
        control_gain=tuple(values["fault_control_gain"]),
        control_offset=tuple(values["fault_control_offset"]),
    )


def _parse_mute(item: str) -> tuple[str, float]:
    topic, _, start = item.rpartition("@")
    try:
        t = float(start)
    except ValueError:
        raise ConfigError(f"mute entry {item!r} must look like '/topic@seconds'") from None
    if not topic.startswith("/") or not np.isfinite(t) or t < 0:
        raise ConfigError(f"mute entry {item!r} must look like '/topic@seconds' (seconds >= 0)")
    return topic, t


def _parse_wait(item: str) -> tuple[str, int]:
    topic, _, count = item.rpartition(":")
    try:
        n = int(count)
    except ValueError:
        raise ConfigError(f"wait_for entry {item!r} must look like '/topic:count'") from None
    if not topic or n < 0:
        raise ConfigError(f"wait_for entry {item!r} must look like '/topic:count'")
    return topic, n


def main(argv: list[str] | None = None) -> int:
    from cert_mppi_ros.ros.runtime import run_node

    return run_node(PlantNode, "plant", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
