"""``exciter`` node: drive a real vehicle over a random reference with a dither, to record informative data.

A thin adapter around :class:`~cert_mppi_ros.control.excitation.Exciter` (the reference, the speed
profile, the dither and the safety envelope are documented there; the procedure in ``docs/exciter.md``).
Names are relative (``-r odom:=/vehicle/odom -r cmd:=/vehicle/cmd``): in ``odom`` (nav_msgs/Odometry,
the vehicle's own; a best-effort reader, so sensor-data and reliable publishers both match); out ``cmd``
(geometry_msgs/Vector3Stamped: x = steering angle [rad], y = acceleration [m/s^2], stamped with the wall
clock, frame ``command_frame_id``), ``cmd_vel`` (TwistStamped: linear.x = the speed to reach by the next
command, angular.z = that speed times tan(delta) / wheelbase; a zero twist while stopping), and
``excitation/reference`` (nav_msgs/Path in ``frame_id``, transient local, published once at the start).

A wall-clock timer at ``command_rate`` publishes a command from the newest odometry. The excitation
starts at the first odometry (the reference is anchored at that pose); ``duration`` seconds later the
command brakes to rest and holds there, and the node keeps publishing the hold command (a vehicle base
with a command timeout must not be left to coast) with mode ``done``, until SIGINT (then one last hold
command). No odometry for ``odom_timeout`` seconds: brake to rest on the dead-reckoned speed and hold
(mode ``stale``, WARN); that ends the run (brake to rest, hold) unless ``resume_after_stale``, which
resumes the excitation when odometry returns. A malformed odometry message (NaN,
a wrong frame, an impossible state, a repeated or reordered stamp) is dropped and counted; stamps of any
epoch are accepted (freshness is judged by arrival on the wall clock; a stamp more than a second before
the last one is a new epoch). ``/diagnostics`` (``exciter: excitation``): mode (waiting, exciting,
stopping, done, stale), elapsed time, speed, envelope interventions by reason, malformed messages.
"""

from __future__ import annotations

import sys
import time as wallclock

import numpy as np
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions

from cert_mppi_ros.control.excitation import (
    DONE,
    EXCITING,
    STALE,
    STOPPING,
    WAITING,
    ExcitationLimits,
    ExcitationSettings,
    Exciter,
)
from cert_mppi_ros.core.errors import CertMppiError, ConfigError
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import (
    MAX_SPEED,
    path_from_points,
    stamp_to_ns,
    state_from_odometry,
    twist_from_command,
    unwrap_to,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import TASKS, DiagnosticsReporter
from cert_mppi_ros.ros.params import SCHEDULING_SPECS, VEHICLE_SPECS, ParamSpec, declare
from cert_mppi_ros.ros.runtime import wall_timer

MAX_STAMP_NS = 2**31 * 1_000_000_000 - 1  # builtin_interfaces/Time.sec is int32
NEW_EPOCH_NS = 1_000_000_000  # an odometry stamp this far before the last one starts a new epoch

DESCRIPTION = """Record informative data on a real vehicle: pure pursuit on a seeded random reference inside a
geofence, with a random speed profile and a band-limited steering and acceleration dither, every command
clipped to the safety envelope (steering, lateral acceleration, acceleration, braking, speed). Publishes
cmd (geometry_msgs/Vector3Stamped: x = steering [rad], y = acceleration [m/s^2]), cmd_vel
(TwistStamped) and excitation/reference (nav_msgs/Path); after `duration` seconds, or on stale odometry,
it brakes to rest and holds. Record odom and cmd with the recorder; docs/exciter.md. A real run needs a
safety driver and an open area the geofence fits in."""

_L, _S = ExcitationLimits(), ExcitationSettings()
VEHICLE_WHEELBASE = next(spec for spec in VEHICLE_SPECS if spec.name == "wheelbase")
SPECS = (
    ParamSpec("duration", _S.duration, "excitation time [s wall] from the first command; then stop", low=1.0),
    ParamSpec("seed", _S.seed, "seed of the reference, the speed profile and the dither", low=0),
    ParamSpec("min_speed", _L.min_speed, "lowest target speed [m/s]", low=0.0, high=MAX_SPEED),
    ParamSpec(
        "max_speed",
        _L.max_speed,
        "highest target speed [m/s]; above it the command brakes",
        low=0.1,
        high=MAX_SPEED,
    ),
    ParamSpec("max_accel", _L.max_accel, "largest acceleration command [m/s^2]", low=0.01, high=10.0),
    ParamSpec(
        "max_decel", _L.max_decel, "largest braking command [m/s^2] (also the stop's)", low=0.01, high=10.0
    ),
    ParamSpec(
        "max_lateral_accel",
        _L.max_lateral_accel,
        "bound on v^2 * curvature of the reference and on v^2 tan(steering) / wheelbase [m/s^2]",
        low=0.01,
        high=15.0,
    ),
    ParamSpec("steer_limit", _L.steer_limit, "largest steering angle [rad]", low=0.01, high=1.5),
    ParamSpec(
        "geofence_radius",
        _L.geofence_radius,
        "the reference stays within this radius of the start position; the vehicle beyond it stops [m]",
        low=1.0,
    ),
    ParamSpec(
        "max_tracking_error",
        _L.max_tracking_error,
        "stop when the vehicle is farther than this from the reference [m]",
        low=0.1,
    ),
    VEHICLE_WHEELBASE,  # the controller's and the plant's parameter: one params file sets all three
    ParamSpec(
        "lookahead_time", _S.lookahead_time, "pure pursuit look-ahead per speed [s]", low=0.0, high=5.0
    ),
    ParamSpec("min_lookahead", _S.min_lookahead, "pure pursuit look-ahead at rest [m]", low=0.1, high=100.0),
    ParamSpec("speed_gain", _S.speed_gain, "speed loop gain [1/s]", low=0.01, high=10.0),
    ParamSpec(
        "steer_dither", _S.steer_dither, "steering dither amplitude [rad] (0: none)", low=0.0, high=0.5
    ),
    ParamSpec(
        "accel_dither", _S.accel_dither, "acceleration dither amplitude [m/s^2] (0: none)", low=0.0, high=5.0
    ),
    ParamSpec("dither_hold_min", _S.dither_hold_min, "shortest hold of a dither level [s]", low=0.01),
    ParamSpec("dither_hold_max", _S.dither_hold_max, "longest hold of a dither level [s]", low=0.01),
    ParamSpec(
        "dither_transition",
        _S.dither_transition,
        "ramp time between dither levels [s] (band limit)",
        low=0.01,
    ),
    ParamSpec("speed_hold_min", _S.speed_hold_min, "shortest time between target speed changes [s]", low=0.1),
    ParamSpec("speed_hold_max", _S.speed_hold_max, "longest time between target speed changes [s]", low=0.1),
    ParamSpec(
        "curvature_distance_min",
        _S.curvature_distance_min,
        "shortest distance between curvature knots of the reference [m]",
        low=0.5,
    ),
    ParamSpec(
        "curvature_distance_max",
        _S.curvature_distance_max,
        "longest distance between curvature knots of the reference [m]",
        low=0.5,
    ),
    ParamSpec(
        "geofence_margin",
        _S.geofence_margin,
        "room between the reference's farthest point and the geofence (tracking error) [m]",
        low=0.0,
    ),
    ParamSpec(
        "path_spacing", _S.path_spacing, "arc length between reference samples [m]", low=0.05, high=5.0
    ),
    ParamSpec(
        "projection_window",
        _S.projection_window,
        "arc length ahead of the last progress searched by the local projection [m]",
        low=1.0,
    ),
    ParamSpec(
        "resume_after_stale",
        _S.resume_after_stale,
        "false: stale odometry ends the run (brake to rest, hold; restart the node); true: resume when it returns",
    ),
    ParamSpec(
        "stop_ramp_time",
        _S.stop_ramp_time,
        "the stop lands softly: below max_decel * stop_ramp_time m/s it brakes at v / stop_ramp_time [s] "
        "(>= 2 command periods; >= 4 x the vehicle's brake lag, so it never rolls back)",
        low=0.01,
        high=10.0,
    ),
    ParamSpec("command_rate", 20.0, "command rate [Hz wall]", low=1.0, high=200.0),
    ParamSpec(
        "odom_timeout",
        0.3,
        "no odometry for this long: brake to rest and hold (resume_after_stale: until it returns) [s wall]",
        low=0.01,
        high=10.0,
    ),
    ParamSpec("frame_id", "odom", "frame_id the odometry must carry (and the frame of the reference)"),
    ParamSpec("command_frame_id", "base_link", "frame_id of the published commands"),
    ParamSpec("reference_spacing", 1.0, "spacing of the published reference path [m]", low=0.1, high=100.0),
    ParamSpec("diagnostics_period", 1.0, "period of the /diagnostics status [s]", low=0.05),
    *SCHEDULING_SPECS,  # thread_priority, cpu_affinity (docs/ros.md, "Real-time scheduling")
)

LIMIT_FIELDS = tuple(ExcitationLimits.__dataclass_fields__)
SETTING_FIELDS = tuple(ExcitationSettings.__dataclass_fields__)


def build_exciter(values: dict) -> Exciter:
    """The :class:`Exciter` of the node's parameter values (:class:`ConfigError` naming a bad one)."""
    limits = ExcitationLimits(**{name: float(values[name]) for name in LIMIT_FIELDS})
    if values["stop_ramp_time"] < 2.0 / values["command_rate"]:
        raise ConfigError(
            f"parameter stop_ramp_time={values['stop_ramp_time']!r} s must be at least two command periods "
            f"(2 / command_rate = {2.0 / values['command_rate']:g} s): the stop would overshoot into reverse"
        )
    settings = ExcitationSettings(
        # each field's own type (int seed, bool resume_after_stale, float others) does not fit one dict type
        **{  # type: ignore[arg-type]
            name: values[name] if name in ("seed", "resume_after_stale") else float(values[name])
            for name in SETTING_FIELDS
        }
    )
    return Exciter(limits, settings)


class ExciterNode(Node):
    """The exciter as a ROS node (topics and behaviour in the module docstring)."""

    def __init__(self) -> None:
        super().__init__("exciter")
        v = self.values = declare(self, SPECS)
        self.exciter = build_exciter(v)
        self.period = 1.0 / v["command_rate"]
        self.latest: np.ndarray | None = None  # newest accepted state [x, y, psi, v]
        self.latest_wall = -1e18  # monotonic time it arrived
        self.last_stamp: int | None = None  # its stamp [ns]
        self.epochs = 0  # odometry stamps that jumped back (a new epoch)
        self.last_command_stamp = -1
        self.commands = 0
        self.pub_cmd = self.create_publisher(Vector3Stamped, topics.EXCITER.CMD, qos.STREAM)
        self.pub_cmd_vel = self.create_publisher(TwistStamped, topics.EXCITER.CMD_VEL, qos.STREAM)
        self.pub_reference = self.create_publisher(PathMsg, topics.EXCITER.REFERENCE, qos.LATCHED)
        # a vehicle's odometry is sensor data: a best-effort reader matches best-effort and reliable publishers
        self.create_subscription(
            Odometry,
            topics.EXCITER.ODOM,
            self.on_odometry,
            qos.SENSOR,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        )
        self.odom_topic = self.resolve_topic_name(topics.EXCITER.ODOM)
        self.diag = DiagnosticsReporter(self, TASKS["exciter"], period=v["diagnostics_period"])
        self.mode = ""
        self.report()
        wall_timer(self, self.period, self.tick)

    # -- input -------------------------------------------------------------------------------------
    def on_odometry(self, msg: Odometry) -> None:
        if msg.header.frame_id != self.values["frame_id"]:
            self.diag.drop(
                "frame_id",
                f"{self.odom_topic}: frame_id {msg.header.frame_id!r}, expected {self.values['frame_id']!r}",
            )
            return
        try:
            state = state_from_odometry(msg, "bicycle")
        except CertMppiError as exc:
            self.diag.drop("non_finite", f"{self.odom_topic}: {exc}")
            return
        if abs(state[0]) > 1e6 or abs(state[1]) > 1e6 or abs(state[3]) > MAX_SPEED:
            self.diag.drop(
                "implausible",
                f"{self.odom_topic}: state {np.round(state, 3).tolist()} is outside the envelope "
                f"|p| <= 1e6 m, |v| <= {MAX_SPEED:g} m/s",
            )
            return
        stamp = stamp_to_ns(msg.header.stamp)
        if self.last_stamp is not None and self.last_stamp - NEW_EPOCH_NS < stamp <= self.last_stamp:
            self.diag.drop(
                "out_of_order",
                f"{self.odom_topic}: stamp {stamp / 1e9:.3f} s is not after the last accepted "
                f"{self.last_stamp / 1e9:.3f} s (out of order or repeated)",
            )
            return
        if self.last_stamp is not None and stamp <= self.last_stamp:
            self.epochs += 1  # jumped back by more than a second: the vehicle's clock restarted
            self.diag.update(odometry_epochs=self.epochs)
        if self.latest is not None:
            state[2] = unwrap_to(state[2], float(self.latest[2]))
        self.latest, self.latest_wall, self.last_stamp = state, wallclock.monotonic(), stamp

    # -- commands ----------------------------------------------------------------------------------
    def tick(self) -> None:
        now = wallclock.monotonic()
        fresh = self.latest is not None and now - self.latest_wall <= self.values["odom_timeout"]
        exciter = self.exciter
        if not exciter.started:
            if not fresh:
                return  # nothing to anchor the reference at: the vehicle is not ours to command yet
            assert self.latest is not None
            exciter.start(self.latest, time=now)
            self.publish_reference()
        if fresh:
            assert self.latest is not None
            command = exciter.command(now, self.latest)
        else:
            command = exciter.hold(now)
        speed = float(self.latest[3]) if exciter.mode == EXCITING and self.latest is not None else None
        self.publish_command(command, speed)
        self.update(now)

    def publish_command(self, command: np.ndarray, speed: float | None) -> None:
        """``cmd`` and ``cmd_vel`` stamped with the wall clock (strictly increasing); ``speed`` None (a
        stop): a zero twist, as the controller does."""
        now = wallclock.time_ns()
        if now < self.last_command_stamp - NEW_EPOCH_NS:
            self.last_command_stamp = -1  # the wall clock was set back: the stamps start over
        stamp = min(max(now, self.last_command_stamp + 1), MAX_STAMP_NS)
        self.last_command_stamp = stamp
        frame = self.values["command_frame_id"]
        self.pub_cmd.publish(vector_from_array(command, stamp, frame))
        self.pub_cmd_vel.publish(
            twist_from_command(command, speed, self.period, self.exciter.plant, stamp, frame)
        )
        self.commands += 1

    def publish_reference(self) -> None:
        points = self.exciter.reference_points(self.values["reference_spacing"])
        stamp = min(wallclock.time_ns(), MAX_STAMP_NS)
        self.pub_reference.publish(
            path_from_points(points[:, :2], stamp, self.values["frame_id"], headings=points[:, 2])
        )

    def on_callback_error(self, exc: BaseException) -> None:
        """A callback raised (caught by the runtime): publish the hold command (brake to rest)."""
        del exc
        if self.exciter.started:
            self.publish_command(self.exciter.hold(wallclock.monotonic()), None)

    def close(self) -> None:
        """SIGINT/SIGTERM: one last hold command (the vehicle's own command timeout takes over)."""
        if self.exciter.started:
            self.publish_command(self.exciter.hold(wallclock.monotonic()), None)

    # -- diagnostics -------------------------------------------------------------------------------
    def update(self, now: float) -> None:
        exciter = self.exciter
        self.diag.update(
            elapsed=round(exciter.elapsed, 2),
            speed=round(float(self.latest[3]), 3) if self.latest is not None else "unknown",
            target_speed=round(exciter.target_speed(now), 3),
            progress=round(exciter.progress, 1),
            lateral_error=round(exciter.lateral, 3),
            interventions=sum(exciter.interventions.values()),
            **{f"interventions_{k}": n for k, n in sorted(exciter.interventions.items())},
            last_intervention=exciter.last_intervention or "none",
            malformed=sum(self.diag.drops.values()),
            commands=self.commands,
        )
        if exciter.mode != self.mode:
            self.report()

    def report(self) -> None:
        exciter, v = self.exciter, self.values
        self.mode = exciter.mode
        level, message = "OK", ""
        if self.mode == WAITING:
            message = f"waiting for odometry on {self.odom_topic}"
        elif self.mode == EXCITING:
            message = f"exciting for {v['duration']:g} s"
        elif self.mode == STOPPING:
            message = f"braking to rest: {exciter.end_reason or 'duration over'}"
        elif self.mode == DONE:
            message = f"done: at rest, holding ({exciter.end_reason or 'duration over'})"
        elif self.mode == STALE:
            level = "WARN"
            message = (
                f"no odometry on {self.odom_topic} for over {v['odom_timeout']:g} s: braking to rest, holding"
            )
        if exciter.end_reason and level == "OK":
            level = "WARN"
        self.diag.report(
            level,
            message,
            mode=self.mode,
            duration=v["duration"],
            seed=v["seed"],
            geofence_radius=v["geofence_radius"],
            malformed=sum(self.diag.drops.values()),
        )


def main(argv: list[str] | None = None) -> int:
    from cert_mppi_ros.ros.runtime import run_node

    return run_node(ExciterNode, "exciter", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
