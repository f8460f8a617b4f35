"""``controller`` node: ICODE-MPPI (or pure pursuit) tracking a path from a state estimate, a managed node.

Names are relative (``-r __ns:=/car1`` moves them; docs/ros.md has the table): in ``odom``
(nav_msgs/Odometry, the estimate), ``plan`` (nav_msgs/Path, transient-local or volatile), ``extrinsic``
(xi, Vector3Stamped; optional in timer mode: ``extrinsic_default``), ``vehicle_odom`` (the raw odometry:
its speed keeps the stop's dead-reckoned speed honest while the estimates are stale), ``certificate/status``
(DiagnosticStatus, the monitor's verdict and heartbeat); out ``cmd`` (Vector3Stamped: bicycle x =
steering angle delta [rad], y = acceleration a [m/s^2]; Duffing x = u), ``cmd_vel`` (TwistStamped),
``optimal_path`` and ``rollouts``.

``mode: timer`` (default): a command every ``1/control_rate`` s of the node's clock from the newest
estimate, rolled forward through the plant model by its age plus ``actuation_delay``; MPPI's rollout step
is the command period. ``mode: lockstep``: the estimates of the plant's call grid (20 Hz on the 50 Hz
plant grid), synchronized with xi by stamp (:class:`~cert_mppi_ros.ros.gate.StampSync`), each answered
by a command stamped like it (the demo, the replay: deterministic). Modes nominal / safe / stop are those
of :mod:`cert_mppi_ros.control.supervisor`; the mode and the compute time per step are on ``/diagnostics``
(``controller: tracking``).

Lifecycle (:mod:`cert_mppi_ros.ros.managed`): configure builds (and compiles) the nominal controller;
activate subscribes and starts the timers; deactivate publishes one stop command and unsubscribes;
``autostart`` (default true) does configure + activate at start-up.

Watchdogs (wall clock, every ``watchdog_period``): no estimate (lockstep: no complete input set) for
``stale_timeout`` s -> stop (brake to zero speed and hold), the reason naming the input that is missing;
a tick that comes late (this process stalled) defers that decision by max(3 ``watchdog_period``, 0.1 s),
never twice in a row; no ``certificate/status`` for
``certificate_timeout`` s after one was received (or at all, with ``require_certificate``) -> the
certificate counts as unknown -> safe mode. Degradation (inputs dropped as stale, deadline misses, skipped
control steps, incomplete input sets, stalls, callback errors) in the last ``degraded_window`` s makes the
status WARN ("degraded: ...") with cumulative counters.
"""

from __future__ import annotations

import sys
import time as wallclock
from typing import TYPE_CHECKING, cast

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.qos_overriding_options import QoSOverridingOptions
from visualization_msgs.msg import MarkerArray

from cert_mppi_ros.control.baseline import DuffingPD, PurePursuit
from cert_mppi_ros.control.stop import BrakeToHold, SpeedTracker, roll
from cert_mppi_ros.control.supervisor import (
    NOMINAL,
    STOP,
    ComputeStats,
    DegradationLog,
    Supervisor,
    roll_up,
)
from cert_mppi_ros.core.errors import CertMppiError, ConfigError, NonFiniteError
from cert_mppi_ros.core.paths import PathDistance, ReferencePath
from cert_mppi_ros.plants import NOMINAL_EXTRINSIC, Plant, make_plant
from cert_mppi_ros.plants.benchmark import (
    BENCHMARKS,
    DEFAULT_HORIZON,
    DEFAULT_SAMPLES,
    Benchmark,
    get_benchmark,
)
from cert_mppi_ros.plants.scenario import Schedule, TrackingScenario
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import (
    MAX_SPEED,
    array_from_vector,
    path_from_states,
    points_from_path,
    rollout_markers,
    seconds_to_ns,
    stamp_to_ns,
    state_from_odometry,
    status_level,
    twist_from_command,
    unwrap_to,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import TASKS, DiagnosticsReporter
from cert_mppi_ros.ros.gate import InputGate, StampSync, calls_between, is_call_step, reason_kind, step_index
from cert_mppi_ros.ros.lifecycle import AUTOSTART
from cert_mppi_ros.ros.managed import ManagedNode
from cert_mppi_ros.ros.params import (
    SCHEDULING_SPECS,
    VEHICLE_SPECS,
    ParamSpec,
    declare,
    renamed_error,
    vehicle_parameters,
)
from cert_mppi_ros.ros.runtime import code_hash, wall_timer

if TYPE_CHECKING:
    from cert_mppi_ros.plants import Duffing, KinematicBicycle
    from cert_mppi_ros.plants.simulate import Controller

MAX_STAMP_NS = 2**31 * 1_000_000_000 - 1  # builtin_interfaces/Time.sec is int32
# the optimal path and rollout markers are published only while the step, with them, stays within this
# fraction of the control period (they cost an extra rollout of the model, 20-30 ms on a slow 2-core VM)
VISUAL_BUDGET = 0.8
VISUAL_COST_DECAY = 0.98  # per skipped visual: the estimate shrinks until they fit, and they are re-measured

# keys of the inputs (InputGate / StampSync topics; messages name the resolved topic, self.names)
ODOM, XI, PLAN, CERTIFICATE, VEHICLE_ODOM, CMD = (
    "odom",
    "extrinsic",
    "plan",
    "certificate",
    "vehicle_odom",
    "cmd",
)

# the code a replay diff names (code_hash on /diagnostics)
CODE = (
    "cert_mppi_ros.mppi",
    "cert_mppi_ros.control.baseline",
    "cert_mppi_ros.nodes.controller",
    "cert_mppi_ros.control.supervisor",
    "cert_mppi_ros.control.mppi_nominal",
    "cert_mppi_ros.neural.residual",
    "cert_mppi_ros.neural.features",
)

DESCRIPTION = """Track the reference with ICODE-MPPI on the state estimate and the extrinsic input xi; publish the
command (geometry_msgs/Vector3Stamped: bicycle x = steering angle [rad], y = acceleration [m/s^2];
Duffing x = u), the optimal trajectory (nav_msgs/Path) and sampled rollouts
(visualization_msgs/MarkerArray). Falls back to the documented safe mode (pure pursuit at reduced speed)
when the certificate monitor reports ERROR, stops republishing its status, or the model cannot be loaded,
and to a stop command (brake to zero speed and hold, never reverse) when its inputs are stale."""

SPECS = (
    ParamSpec("benchmark", "bicycle", "plant being controlled", choices=BENCHMARKS),
    ParamSpec("algorithm", "mppi", "nominal controller", choices=("mppi", "pure_pursuit")),
    ParamSpec(
        "model",
        "residual",
        "MPPI rollout model, a name of cert_mppi_ros.mppi.models.ROLLOUT_MODELS: residual, plant (this "
        "vehicle at the measured xi), nominal (at the nominal xi), koopman, node, csode, icode, file",
    ),
    ParamSpec("model_path", "", "model file for the rollout model; empty: the shipped default"),
    ParamSpec("predictor", "", "renamed `model` (its `nominal` is now `plant`); a value is refused"),
    ParamSpec("samples", DEFAULT_SAMPLES, "MPPI rollouts per step M", low=1),
    ParamSpec(
        "horizon", DEFAULT_HORIZON, "MPPI horizon T [s] (rounded to whole rollout steps)", low=0.02, high=10.0
    ),
    ParamSpec(
        "rollout_dt",
        0.0,
        "MPPI rollout step [s]; 0: the command period 1/control_rate in timer mode (the vehicle holds each "
        "command that long), the plant step in lockstep; a discrete-time predictor keeps its own step",
        low=0.0,
        high=1.0,
    ),
    ParamSpec("seed", 0, "seed of the MPPI noise", low=0),
    ParamSpec(
        "target_ess",
        0.0,
        "MPPI: the weights' temperature makes the effective sample size this fraction of M (0: the fixed "
        "temperature lambda_T = 0.05)",
        low=0.0,
        high=0.99,
    ),
    # the vehicle (bicycle): the nominal model's, pure pursuit's and the stop's parameters; a model trained
    # for other values is refused (its artifact records them)
    *VEHICLE_SPECS,
    ParamSpec("threads", 1, "torch threads of the MPPI rollouts (0: leave torch's default)", low=0, high=64),
    ParamSpec(
        "compile",
        False,
        "fuse the rollout step: traced (make_fx), columnized, compiled by Inductor (seconds at start-up)",
    ),
    ParamSpec(
        "workers",
        1,
        "MPPI rollout processes (>1: this node runs one block; samples must divide)",
        low=1,
        high=64,
    ),
    ParamSpec(
        "prefetch_noise",
        True,
        "draw the next MPPI step's perturbations between steps, off the command's latency (the same "
        "draws as drawing them in the step)",
    ),
    ParamSpec(
        "mode",
        "timer",
        "timer: a command every 1/control_rate s of the node's clock from the newest estimate; lockstep: "
        "answer the estimates of the plant's call grid, synchronized with xi by stamp (demo, replay)",
        choices=("timer", "lockstep"),
    ),
    ParamSpec(
        "actuation_delay",
        0.0,
        "the vehicle's actuation lag [s] (e.g. its steering servo's time constant): the nominal controller "
        "plans from the state rolled this far ahead under the held command, the state its command meets",
        low=0.0,
        high=1.0,
    ),
    ParamSpec("control_rate", 20.0, "control rate [Hz] (lockstep: on the plant grid)", low=0.1),
    ParamSpec("plant_rate", 50.0, "plant rate [Hz] (stamps are multiples of 1/plant_rate)", low=1.0),
    ParamSpec("reference_speed", 10.0, "bicycle: speed along the reference path [m/s]", low=0.1, high=40.0),
    ParamSpec("ref_amplitude", 1.0, "duffing: q_ref = A sin(omega t), A [m]", low=0.0),
    ParamSpec("ref_omega", 0.5, "duffing: omega [rad/s]", low=0.0),
    ParamSpec("safe_speed_scale", 0.5, "safe mode: fraction of the reference speed", low=0.0, high=1.0),
    ParamSpec(
        "brake_accel", -2.0, "stop command: strongest braking to zero speed [m/s^2]", low=-4.0, high=-0.1
    ),
    ParamSpec(
        "stop_hold_time",
        0.5,
        "stop command: the longest the vehicle may hold one stop command without it reversing the vehicle "
        "(a machine stall up to this long cannot reverse it; match the vehicle's command timeout) [s]",
        low=0.0,
        high=5.0,
    ),
    ParamSpec("require_certificate", False, "stay in safe mode until the monitor has reported OK or WARN"),
    ParamSpec(
        "max_tracking_error",
        2.0,
        "bicycle: safe mode while the estimate is farther than this from the path (until back below half) "
        "[m]; 0: off",
        low=0.0,
    ),
    ParamSpec(
        "certificate_timeout",
        3.0,
        "safe mode when /certificate/status has not been republished for this long [s wall]",
        low=0.1,
    ),
    ParamSpec(
        "stale_timeout", 0.4, "publish the stop command after this long without inputs [s wall]", low=0.01
    ),
    ParamSpec(
        "watchdog_period", 0.02, "period of the input and certificate watchdogs [s wall]", low=0.005, high=0.5
    ),
    ParamSpec(
        "degraded_window",
        5.0,
        "WARN while stale drops, misses or skips happened this recently [s wall]",
        low=0.1,
    ),
    ParamSpec(
        "startup_grace",
        10.0,
        "no stop command before this long after start-up while no input has come [s wall]",
        low=0.0,
    ),
    ParamSpec("max_age", 1.0, "drop an estimate older than this relative to /clock [s]", low=0.0),
    ParamSpec(
        "max_future", 1.0, "drop an estimate stamped more than this ahead of the clock [s] (0: off)", low=0.0
    ),
    ParamSpec(
        "extrinsic_default",
        [],
        "timer mode: xi while no extrinsic is published (bicycle mu, wind; duffing a_w); empty: nominal",
        array_of="double",
    ),
    ParamSpec(
        "extrinsic_timeout",
        1.0,
        "timer mode: an xi older than this is replaced by the default [s wall]",
        low=0.01,
    ),
    ParamSpec("frame_id", "odom", "frame_id the estimate and the path must carry"),
    ParamSpec("command_frame_id", "base_link", "frame_id of the published command"),
    ParamSpec("rollouts_shown", 16, "sampled rollouts published as markers (0: none)", low=0),
    ParamSpec(
        "visual_every",
        4,
        "publish the optimal path and rollouts every N control steps (later while they would take the step "
        "past 80 % of the control period: counted as visuals_skipped)",
        low=1,
    ),
    ParamSpec("diagnostics_period", 1.0, "period of the /diagnostics status [s]", low=0.05),
    AUTOSTART,
    *SCHEDULING_SPECS,  # thread_priority, cpu_affinity (docs/ros.md, "Real-time scheduling")
)


def build_nominal(values: dict, plant: Plant, scenario: TrackingScenario) -> Controller:
    """The nominal tracking controller for ``scenario`` (raises on a missing or corrupt model)."""
    if values["algorithm"] == "pure_pursuit":
        if get_benchmark(values["benchmark"]).tracks_path:
            # duck-typed: any vehicle plant with the bicycle's parameters (no runtime check of the class)
            return PurePursuit(cast("KinematicBicycle", plant), scenario)
        return DuffingPD(cast("Duffing", plant), scenario)
    from cert_mppi_ros.control.mppi_nominal import build_mppi

    return build_mppi(values, plant, scenario)


class ControllerNode(ManagedNode):
    """The controller as a managed ROS node (topics and lifecycle in the module docstring)."""

    def __init__(self) -> None:
        super().__init__("controller")
        v = self.values = declare(self, SPECS)
        renamed = renamed_error("controller", v)  # an old launch file: refused, never silently ignored
        if renamed:
            raise ConfigError(renamed)
        self.benchmark = v["benchmark"]
        self.record = record = get_benchmark(self.benchmark)
        self.plant = make_plant(self.benchmark, vehicle_parameters(v))
        self.dt = 1.0 / v["plant_rate"]
        if v["control_rate"] > v["plant_rate"]:
            raise ConfigError(
                f"parameter control_rate={v['control_rate']!r} Hz must not exceed plant_rate={v['plant_rate']!r} Hz"
            )
        # the stop is held until the next one (the next control step or watchdog tick), or longer when the
        # machine stalls: no held stop may reverse the vehicle within stop_hold_time
        hold = max(2.0 / v["control_rate"], 2.0 * v["watchdog_period"], v["stop_hold_time"])
        stopper = BrakeToHold(
            self.plant.control_dim, record.accel_control, brake_accel=v["brake_accel"], hold_time=hold
        )
        speed = (
            None if record.speed_state is None else SpeedTracker(self.plant, speed_index=record.speed_state)
        )
        self.supervisor = Supervisor(safe=_Unready(), stopper=stopper, speed=speed)
        self.supervisor.tracking_limit = v["max_tracking_error"] if record.tracks_path else 0.0
        self.supervisor.certificate_ok = not v["require_certificate"]
        self.supervisor.certificate_reason = "no certificate status yet" if v["require_certificate"] else ""
        self.diag = DiagnosticsReporter(self, TASKS["controller"], period=v["diagnostics_period"])
        self.diag.update(code_hash=code_hash(*CODE)[:16])
        self.scenario: TrackingScenario | None = None
        self.started = wallclock.monotonic()
        self.last_input: float | None = None  # wall time of the last complete input set
        self.last_seen: dict[str, float] = {}  # wall time of the last valid message per input topic
        self.busy_until = 0.0  # wall time the last control step ended
        self.first_input: float | None = None  # wall time the first valid input of any kind arrived
        self.certificate_seen: float | None = None  # wall time of the last /certificate/status
        self.lockstep = v["mode"] == "lockstep"
        self.gate = InputGate(
            frame_ids={ODOM: v["frame_id"]},
            max_age_ns=seconds_to_ns(v["max_age"]),
            max_future_ns=seconds_to_ns(v["max_future"]),
        )
        self.sync = StampSync([ODOM, XI])
        self.latest: tuple[int, np.ndarray] | None = None  # timer mode: (stamp, state) of the newest estimate
        self.latest_xi: tuple[float, np.ndarray] | None = None  # timer mode: (wall time, xi)
        self.default_xi = np.asarray(v["extrinsic_default"] or NOMINAL_EXTRINSIC[self.benchmark], dtype=float)
        if self.default_xi.shape != (self.plant.extrinsic_dim,) or not np.isfinite(self.default_xi).all():
            raise ConfigError(
                f"parameter extrinsic_default={v['extrinsic_default']!r} must be "
                f"{self.plant.extrinsic_dim} finite numbers ({', '.join(self.plant.extrinsic_names)})"
            )
        # command age [ms]: the clock at the command minus the stamp of the estimate it answers
        self.ages = ComputeStats(keep=2000)
        # MPPI's clock: seconds since the first estimate (a path-tracking vehicle's models are time-invariant,
        # and a wall-clock stamp of ~1.8e9 s would lose precision in float32), or the stamp when the
        # reference and forcing are timed (Duffing)
        self.epoch_ns: int | None = 0 if record.timed_reference else None
        self.last_angles: dict[int, float] = {}  # the last value of each angle state, to unwrap the next
        self.last_command_stamp = -1  # stamp of the last published command (any mode)
        self.last_answered = -1  # plant step of the last step answered by the supervisor
        self.compute = ComputeStats()
        self.last_watchdog: float | None = None  # wall time of the last watchdog tick
        self.stalls = 0  # watchdog ticks that came late: this process was not running
        self.deferred = False  # the stale decision is deferred after a stall, until defer_until [s wall]
        self.defer_until = 0.0
        self.visuals_due = 0  # nominal steps since the last optimal path / rollouts were published
        self.visual_cost = 0.0  # what publishing them last cost [s] (decays while skipped: retried)
        self.visuals_skipped = 0  # due but left out: they would have taken the step past its budget
        self.deadline_misses = 0
        self.skipped_steps = 0
        self.events = DegradationLog(v["degraded_window"])
        self.mode = ""
        self.mode_reason = ""
        self.mode_since: float | None = None
        C = topics.CONTROLLER
        self.pub_command = self.create_lifecycle_publisher(Vector3Stamped, C.CMD, qos.STREAM)
        self.pub_cmd_vel = self.create_lifecycle_publisher(TwistStamped, C.CMD_VEL, qos.STREAM)
        self.pub_path = self.create_lifecycle_publisher(PathMsg, C.OPTIMAL_PATH, qos.VISUAL)
        self.pub_rollouts = self.create_lifecycle_publisher(MarkerArray, C.ROLLOUTS, qos.VISUAL)
        # the resolved names (after remapping and namespaces), for messages that name a topic
        inputs = {
            ODOM: C.ODOM,
            XI: C.EXTRINSIC,
            PLAN: C.PLAN,
            CERTIFICATE: C.CERTIFICATE,
            VEHICLE_ODOM: C.VEHICLE_ODOM,
        }
        self.names = {key: self.resolve_topic_name(name) for key, name in inputs.items()}
        self.names[CMD] = self.pub_command.topic_name
        self.active_entities: list = []  # subscriptions and timers of the active state
        wall_timer(self, v["diagnostics_period"], self.refresh)  # in every state: /diagnostics says which

    # -- lifecycle (cert_mppi_ros.ros.managed) ------------------------------------------------
    def configure(self) -> None:
        """Build (and, with ``compile``, compile: seconds) the nominal controller, before any subscription
        exists: a lockstep plant waits for them, so it never starts while the controller is not ready.
        A nominal model that does not load does not fail the transition: the safe mode needs no model,
        so the controller runs it and reports ERROR (fail safe)."""
        if not self.record.tracks_path:
            self.set_scenario(None)
        else:  # the reference path replaces this placeholder when the plan arrives
            self.set_scenario(ReferencePath.from_waypoints(np.array([[0.0, 0.0], [1.0, 0.0]])))
            self.scenario = None

    def activate(self) -> None:
        """Subscribe and start the watchdog and (timer mode) the control timer, from a fresh input state."""
        v = self.values
        self.gate = InputGate(
            frame_ids={ODOM: v["frame_id"]},
            max_age_ns=seconds_to_ns(v["max_age"]),
            max_future_ns=seconds_to_ns(v["max_future"]),
        )
        self.sync = StampSync([ODOM, XI])
        self.latest, self.latest_xi, self.last_input, self.first_input = None, None, None, None
        self.last_seen.clear()
        self.certificate_seen = None
        self.last_path_key: tuple | None = None  # the last path taken (both path readers may deliver it)
        self.supervisor.reset()
        self.started = wallclock.monotonic()
        overrides = QoSOverridingOptions.with_default_policies()
        # lockstep must not lose a message (reliable, deep); a vehicle's streams are sensor data: a
        # best-effort reader matches reliable and best-effort publishers alike, whenever they appear
        stream = qos.STREAM if self.lockstep else qos.SENSOR
        C = topics.CONTROLLER
        subs = [
            # the path: a latched reader hears a path published before it existed, a volatile best-effort
            # one every publisher, also one that appears later (on_path skips the second copy)
            self.create_subscription(PathMsg, C.PLAN, self.on_path, qos.LATCHED),
            self.create_subscription(
                PathMsg, C.PLAN, self.on_path, qos.PATH_ANY, qos_overriding_options=overrides
            ),
            self.create_subscription(DiagnosticStatus, C.CERTIFICATE, self.on_certificate, qos.LATCHED),
            self.create_subscription(
                Odometry, C.ODOM, self.on_estimate, stream, qos_overriding_options=overrides
            ),
            self.create_subscription(
                Vector3Stamped,
                C.EXTRINSIC,
                self.on_extrinsic,
                stream,
                qos_overriding_options=overrides,
            ),
        ]
        # the vehicle's own odometry: the stop's speed when estimates stall
        if self.record.speed_state is not None:
            subs.append(
                self.create_subscription(
                    Odometry, C.VEHICLE_ODOM, self.on_odometry, stream, qos_overriding_options=overrides
                )
            )
        self.last_watchdog, self.deferred = None, False
        self.active_entities = subs + [wall_timer(self, v["watchdog_period"], self.watchdog)]
        if not self.lockstep:  # on the node's clock: wall time, or /clock with use_sim_time
            self.active_entities.append(self.create_timer(1.0 / v["control_rate"], self.tick))

    def deactivate(self) -> None:
        """Publish one stop command (the vehicle brakes to rest and holds), then unsubscribe."""
        try:
            if self.pub_command.is_activated:
                stamp = self.command_stamp(self.now_ns())
                time = self.seconds(stamp) if self.epoch_ns is not None else 0.0
                decision = self.supervisor.stop(time, "deactivated (lifecycle)", count=False)
                self.publish_command(stamp, decision.command, stopping=True)
                self.diag.update(deactivation_stop=f"t={time:.3f} s")
        finally:
            for entity in self.active_entities:
                destroy = (
                    self.destroy_timer if hasattr(entity, "timer_period_ns") else self.destroy_subscription
                )
                destroy(entity)
            self.active_entities = []

    def cleanup(self) -> None:
        self.supervisor.nominal, self.supervisor.nominal_error = None, ""
        self.supervisor.safe = _Unready()
        self.scenario = None

    def lifecycle_changed(self, state: str) -> None:
        self.report()  # the mode stays that of the last control step; lifecycle_state says the rest

    # -- reference ---------------------------------------------------------------------------
    def set_scenario(self, path: ReferencePath | None) -> None:
        """(Re)build the safe and nominal controllers for a new reference."""
        v = self.values
        nominal: Schedule | Controller | None  # the nominal xi, later the nominal controller
        nominal = Schedule.constant(list(self.record.nominal_extrinsic))
        safe: Controller
        if self.record.tracks_path:
            assert path is not None
            scenario = TrackingScenario(
                benchmark=self.benchmark,
                duration=max(path.length / v["reference_speed"], self.dt),
                extrinsic=nominal,
                initial_state=np.array([path.x[0], path.y[0], path.heading[0], v["reference_speed"]]),
                path=path,
                speed=v["reference_speed"],
                name="reference",
            )
            safe = PurePursuit(
                cast("KinematicBicycle", self.plant), scenario, speed_scale=v["safe_speed_scale"]
            )
        else:
            scenario = TrackingScenario(
                benchmark=self.benchmark,
                duration=1e6,
                extrinsic=nominal,
                initial_state=np.zeros(self.record.state_dim),
                ref_amplitude=v["ref_amplitude"],
                ref_omega=v["ref_omega"],
                name="reference",
            )
            safe = DuffingPD(cast("Duffing", self.plant), scenario)
        self.scenario = scenario
        self.supervisor.safe = safe
        if scenario is not None and scenario.path is not None:  # local projection: O(window) per step
            limit = self.supervisor.tracking_limit
            self.supervisor.tracking_error = PathDistance(scenario.path, exact_above=0.5 * limit)
        nominal = self.supervisor.nominal
        try:
            if nominal is not None and hasattr(nominal, "set_scenario"):
                nominal.set_scenario(scenario)  # keeps the built (compiled) MPPI rollouts
            else:
                self.supervisor.nominal = build_nominal(v, self.plant, scenario)
            self.supervisor.nominal_error = ""
        except (CertMppiError, OSError, ImportError, RuntimeError, MemoryError) as exc:
            self.supervisor.nominal = None
            self.supervisor.nominal_error = f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"nominal controller unavailable, safe mode: {exc}")
        self.supervisor.reset()
        if self.last_input is None:  # the start-up grace counts from when the controller is ready
            self.started = wallclock.monotonic()

    def on_path(self, msg: PathMsg) -> None:
        if not self.record.tracks_path:
            return
        stamp, poses = msg.header.stamp, msg.poses
        probes = (
            [poses[i].pose.position for i in sorted({0, len(poses) // 2, len(poses) - 1})] if poses else []
        )
        key = (stamp.sec, stamp.nanosec, msg.header.frame_id, len(poses), *((p.x, p.y) for p in probes))
        if key == self.last_path_key:  # the same message through the other reader
            return
        self.last_path_key = key
        if msg.header.frame_id != self.values["frame_id"]:
            self.diag.drop(
                "frame_id",
                f"{self.names[PLAN]}: frame_id {msg.header.frame_id!r}, expected {self.values['frame_id']!r}",
            )
            return
        try:
            path = ReferencePath.from_waypoints(points_from_path(msg))
        except (CertMppiError, ValueError) as exc:
            self.diag.drop("bad_path", f"{self.names[PLAN]}: {exc}")
            return
        self.set_scenario(path)
        self.report()

    def on_certificate(self, msg: DiagnosticStatus) -> None:
        self.certificate_seen = wallclock.monotonic()
        level = status_level(msg)
        ok = level in ("OK", "WARN")
        reason = "" if ok else f"{level}: {msg.message[:200]}"
        if (ok, reason) != (self.supervisor.certificate_ok, self.supervisor.certificate_reason):
            self.supervisor.certificate_ok, self.supervisor.certificate_reason = ok, reason
            self.report()

    # -- inputs ---------------------------------------------------------------------------------
    def now_ns(self) -> int:
        """The node's clock [ns], at most what a stamp can hold (a garbage /clock must not make the
        outputs unpublishable)."""
        return min(self.get_clock().now().nanoseconds, MAX_STAMP_NS)

    def command_stamp(self, now: int) -> int:
        """The stamp of the next command: ``now``, strictly after the last one; a clock that went back by
        more than a second (a new epoch) starts the sequence over."""
        if now < self.last_command_stamp - 1_000_000_000:
            self.last_command_stamp = -1
        return min(max(now, self.last_command_stamp + 1), MAX_STAMP_NS)

    def on_estimate(self, msg: Odometry) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        reason = self.gate.check(ODOM, stamp, msg.header.frame_id, self.now_ns())
        if reason is not None:
            reason = reason.replace(ODOM, self.names[ODOM], 1)
            kind = reason_kind(reason)
            self.diag.drop(kind, reason)
            if kind == "stale":
                self.events.add("stale input")
            return
        try:
            state = state_from_odometry(msg, self.benchmark)
            check_envelope(state, self.record)
        except CertMppiError as exc:
            self.gate.reject(ODOM)
            kind = "implausible" if "envelope" in str(exc) else "non_finite"
            self.diag.drop(kind, f"{self.names[ODOM]}: {exc}")
            return
        for index in self.record.angle_states:  # continuous angles: the heading as it was last seen
            if index in self.last_angles:
                state[index] = unwrap_to(state[index], self.last_angles[index])
            self.last_angles[index] = float(state[index])
        self.last_seen[ODOM] = wallclock.monotonic()
        self.first_input = self.first_input or self.last_seen[ODOM]
        if self.lockstep:
            self.process(self.sync.add(ODOM, stamp, state))
        else:  # timer mode: an estimate is a complete input set (xi has its default)
            self.latest = (stamp, state)
            self.last_input = self.last_seen[ODOM]

    def on_odometry(self, msg: Odometry) -> None:
        """Raw vehicle odometry: blended into the stop's dead-reckoned speed while estimates are stale."""
        tracker = self.supervisor.speed
        seen = self.last_seen.get(ODOM)
        if (
            tracker is None
            or self.epoch_ns is None
            or (seen is not None and wallclock.monotonic() - seen < 0.1)
        ):
            return
        speed = float(msg.twist.twist.linear.x)
        tracker.observed_speed(self.seconds(stamp_to_ns(msg.header.stamp)), speed)

    def on_extrinsic(self, msg: Vector3Stamped) -> None:
        try:
            xi = array_from_vector(msg, self.plant.extrinsic_dim)
        except CertMppiError as exc:
            self.diag.drop("non_finite", f"{self.names[XI]}: {exc}")
            return
        self.last_seen[XI] = wallclock.monotonic()
        self.first_input = self.first_input or self.last_seen[XI]
        if self.lockstep:
            self.process(self.sync.add(XI, stamp_to_ns(msg.header.stamp), xi))
        else:
            self.latest_xi = (self.last_seen[XI], xi)

    # -- control ----------------------------------------------------------------------------------
    def process(self, ready: list) -> None:
        discarded = self.sync.discarded
        if discarded > self.diag.values.get("incomplete_steps", 0):
            self.events.add("incomplete input sets")
            self.diag.update(incomplete_steps=discarded)
        for stamp, inputs in ready:
            self.last_input = wallclock.monotonic()
            k = step_index(stamp, self.dt)
            if k > self.last_answered and is_call_step(k, self.dt, self.values["control_rate"]):
                if self.last_answered >= 0:
                    skipped = calls_between(self.last_answered, k, self.dt, self.values["control_rate"])
                    if skipped:
                        self.skipped_steps += skipped
                        self.events.add("skipped control steps", skipped)
                self.control(stamp, self.ahead(stamp, inputs[ODOM], inputs[XI], 0.0), inputs[XI])
                self.last_answered = k

    def seconds(self, stamp_ns: int) -> float:
        """Controller time [s] of a stamp (relative to :attr:`epoch_ns`, set by the first estimate)."""
        if self.epoch_ns is None:
            self.epoch_ns = int(stamp_ns)
        return (int(stamp_ns) - self.epoch_ns) * 1e-9

    def tick(self) -> None:
        """Timer mode: one command from the newest estimate, rolled forward to now through the plant
        model with the command held since (the delay it answers), and the newest xi (or the default)."""
        if self.latest is None or self.scenario is None:
            return  # nothing to answer, or no plan yet: the vehicle is not ours to command
        stamp, state = self.latest
        now = self.now_ns()
        age = now - stamp
        max_age = seconds_to_ns(self.values["max_age"])
        received = wallclock.monotonic() - self.last_seen.get(ODOM, -1e18)
        if (max_age > 0 and age > max_age) or received > self.values["stale_timeout"]:
            return  # too old to answer (by stamp or by arrival); the watchdog stops
        xi = self.current_xi()
        self.ages.add(age * 1e-6)
        self.control(self.command_stamp(now), self.ahead(stamp, state, xi, age * 1e-9), xi)

    def ahead(self, stamp: int, state: np.ndarray, xi: np.ndarray, age: float) -> np.ndarray:
        """The estimate of ``stamp`` rolled through the plant model, under the command held since, to
        the time the next command takes effect: ``age`` [s] (now minus the stamp) plus
        ``actuation_delay``."""
        command = self.supervisor.speed.control if self.supervisor.speed is not None else None
        span = max(age, 0.0) + self.values["actuation_delay"]
        if span <= 0 or command is None:
            return state
        return roll(self.plant, state, command, xi, self.seconds(stamp), span)

    def current_xi(self) -> np.ndarray:
        """The newest xi if it came within extrinsic_timeout, else extrinsic_default (timer mode)."""
        if self.latest_xi is not None:
            seen, xi = self.latest_xi
            if wallclock.monotonic() - seen <= self.values["extrinsic_timeout"]:
                self.diag.update(extrinsic="measured")
                return xi
        self.diag.update(extrinsic=f"default {self.default_xi.tolist()} (no {self.names[XI]})")
        return self.default_xi

    def control(self, stamp: int, state: np.ndarray, xi: np.ndarray) -> None:
        time = self.seconds(stamp)
        start = wallclock.perf_counter()
        if self.scenario is None:
            decision = self.supervisor.stop(time, "no reference path received yet")
        else:
            decision = self.supervisor.command(time, state, xi)
            elapsed = (wallclock.perf_counter() - start) * 1e3
            self.compute.add(elapsed)
            if elapsed > 1e3 / self.values["control_rate"]:
                self.deadline_misses += 1
                self.events.add("deadline misses")
        self.publish_command(stamp, decision.command, state, stopping=decision.mode == STOP)
        if decision.mode == NOMINAL:
            self.publish_visuals(stamp, wallclock.perf_counter() - start)
        self.busy_until = wallclock.monotonic()
        if decision.mode != self.mode or decision.reason != self.mode_reason:
            if decision.mode != self.mode:
                self.mode_since = time  # the stamp [s] of the first command in this mode
            self.mode = decision.mode
            self.mode_reason = decision.reason
            self.report()

    def publish_command(
        self, stamp: int, command: np.ndarray, state: np.ndarray | None = None, stopping: bool = False
    ) -> None:
        """``cmd`` (steering, acceleration) and, bicycle, ``cmd_vel`` (the speed to reach by the next
        control step and the yaw rate v tan(delta) / L; a stop is a zero twist: target speed 0)."""
        frame = self.values["command_frame_id"]
        self.pub_command.publish(vector_from_array(command, stamp, frame))
        self.last_command_stamp = stamp
        if self.record.speed_state is not None:
            speed = None if stopping or state is None else float(state[self.record.speed_state])
            period = 1.0 / self.values["control_rate"]
            self.pub_cmd_vel.publish(twist_from_command(command, speed, period, self.plant, stamp, frame))

    def publish_visuals(self, stamp: int, spent: float) -> None:
        """The optimal path (one extra rollout of the model) and ``rollouts_shown`` rollouts, every
        ``visual_every`` steps, after the command: best effort. They are left out (counted as
        ``visuals_skipped``, retried on the next step) while ``spent`` [s], this step's time so far, plus
        what they cost last time would exceed VISUAL_BUDGET of the control period: a visual never delays the
        next command. The cost estimate decays by VISUAL_COST_DECAY per skip, so a machine that was busy
        when it was measured gets the visuals back."""
        self.visuals_due += 1
        if self.visuals_due < self.values["visual_every"]:
            return
        if spent + self.visual_cost > VISUAL_BUDGET / self.values["control_rate"]:
            self.visuals_skipped += 1
            self.visual_cost *= VISUAL_COST_DECAY
            return
        start = wallclock.perf_counter()
        self.visuals_due = 0
        nominal = self.supervisor.nominal
        optimal = getattr(nominal, "optimal_trajectory", None)
        trajectory = optimal() if optimal is not None else None
        if trajectory is not None:
            self.pub_path.publish(
                path_from_states(np.asarray(trajectory), stamp, self.benchmark, self.values["frame_id"])
            )
        shown = self.values["rollouts_shown"]
        rollouts = getattr(nominal, "last_rollouts", None)
        if shown and rollouts is not None:
            rollouts = np.asarray(rollouts)[:shown, :, :2]
            self.pub_rollouts.publish(rollout_markers(rollouts, stamp, self.values["frame_id"]))
        self.visual_cost = wallclock.perf_counter() - start

    def stale_reason(self, now: float) -> str | None:
        """Why the inputs are stale (None: a complete input set arrived within ``stale_timeout``)."""
        v = self.values
        # the time of its own compute is not input staleness: inputs queued during a long step are taken
        # right after it, so the clock restarts at the end of the last control step
        if self.last_input is not None:
            reference = self.last_input
        else:  # nothing complete yet: count from the first input (it ended the start-up grace)
            reference = self.first_input if self.first_input is not None else self.started
        # (lockstep only: in timer mode a control step is no evidence that inputs still arrive)
        since = now - (max(reference, self.busy_until) if self.lockstep else reference)
        if not self.last_seen and now - self.started < v["startup_grace"]:
            return None  # nothing has arrived yet: start-up (any input ends the grace)
        if since <= v["stale_timeout"]:
            return None
        limit = f"{v['stale_timeout']:g} s"
        missing = []
        for key in (ODOM, XI) if self.lockstep else (ODOM,):  # timer mode: xi has a default
            seen = self.last_seen.get(key)
            if seen is None:
                missing.append(f"no {self.names[key]} received yet")
            elif now - (max(seen, self.busy_until) if self.lockstep else seen) > v["stale_timeout"]:
                missing.append(f"no {self.names[key]} for over {limit}")
        if not missing:
            missing.append(f"no complete input set (estimate and xi of one stamp) for over {limit}")
        return "; ".join(missing)

    def watchdog(self) -> None:
        now = wallclock.monotonic()
        v = self.values
        # this process itself stalled (a long step, the GC, the OS, SIGSTOP): messages that arrived
        # meanwhile are still queued behind this tick, or not even handed over yet by the middleware's
        # threads, which resume with this one; their absence is no evidence of stale inputs. Count it and
        # defer the decision for ``threshold`` s (the next tick of a missed timer can come at once, before
        # any queued input was taken); never twice in a row (a process that is late on every tick still
        # stops on stale inputs, one watchdog period later).
        threshold = max(3.0 * v["watchdog_period"], 0.1)
        late = now - self.last_watchdog if self.last_watchdog is not None else 0.0
        self.last_watchdog = now
        if late > threshold and not self.deferred:
            self.stalls += 1
            self.deferred, self.defer_until = True, now + threshold
            self.events.add("controller stalls")
            self.diag.update(stalls=self.stalls, last_stall_ms=round(late * 1e3, 1))
            return
        if self.deferred and now < self.defer_until:
            return  # still taking the inputs that queued up during the stall
        self.deferred = False
        # the certificate heartbeat: a monitor that stops republishing is a certificate nobody checks
        sup = self.supervisor
        if self.certificate_seen is not None and not sup.certificate_reason.startswith("no "):
            silent = now - self.certificate_seen
            if silent > v["certificate_timeout"]:
                sup.certificate_ok = False
                sup.certificate_reason = (
                    f"no {self.names[CERTIFICATE]} for {silent:.1f} s (monitor dead or unreachable)"
                )
                self.report()
        reason = self.stale_reason(now)
        if reason is None:
            return
        stamp = self.now_ns()
        if stamp < self.last_command_stamp - 1_000_000_000:
            self.last_command_stamp = -1  # the clock went back (a new epoch): stamps start over
        if stamp > self.last_command_stamp:
            time = self.seconds(stamp) if self.epoch_ns is not None else 0.0
            decision = self.supervisor.stop(time, reason)
            self.publish_command(stamp, decision.command, stopping=True)
            if self.mode != STOP or self.mode_reason != reason:
                if self.mode != STOP:
                    self.mode_since = time
                self.mode, self.mode_reason = STOP, reason
                self.report()

    def on_callback_error(self, exc: BaseException) -> None:
        """A callback raised (caught by the runtime): command a stop now, count it as degradation."""
        self.events.add("callback errors")
        stamp = self.command_stamp(self.now_ns())
        time = self.seconds(stamp) if self.epoch_ns is not None else 0.0
        decision = self.supervisor.stop(time, f"callback raised {type(exc).__name__}")
        self.publish_command(stamp, decision.command, stopping=True)
        self.mode, self.mode_reason = STOP, decision.reason
        self.report()

    # -- diagnostics ---------------------------------------------------------------------------------
    def stats(self) -> dict:
        out = {
            "calls": self.compute.count,
            "deadline_misses": self.deadline_misses,
            "skipped_steps": self.skipped_steps,
            "visuals_skipped": self.visuals_skipped,
            "stale_drops": self.gate.drops.get("stale", 0),
            **{f"command_age_ms_{k.split('_')[-1]}": v for k, v in self.ages.summary().items()},
            **{f"steps_{k}": n for k, n in self.supervisor.counts.items()},
            **self.compute.summary(),
        }
        tracker = self.supervisor.speed
        if tracker is not None and tracker.value is not None:
            out["speed_estimate"] = round(tracker.value, 3)
        ess = getattr(self.supervisor.nominal, "effective_samples", float("nan"))
        if np.isfinite(ess):  # MPPI's last step: 1 / sum w^2 of M samples, and the weights' temperature
            out["effective_samples"] = round(float(ess), 1)
            # only an MPPI nominal (NodeMppi) has effective_samples, hence a temperature
            out["temperature"] = float(f"{self.supervisor.nominal.temperature:.4g}")  # type: ignore[union-attr]
        return out

    def refresh(self) -> None:
        """Periodic: counters, and the status when degradation starts, changes or ends."""
        self.diag.update(**self.stats())
        level, parts = self.level()
        if level != self.diag.level or "; ".join(parts) != self.diag.message:
            self.report()

    def level(self) -> tuple[str, list[str]]:
        sup = self.supervisor
        return roll_up(
            mode=self.mode,
            reason=self.mode_reason,
            nominal_error=sup.nominal_error,
            certificate_ok=sup.certificate_ok,
            certificate_reason=sup.certificate_reason,
            recent=self.events.recent(wallclock.monotonic()),
            window=self.values["degraded_window"],
            algorithm=self.values["algorithm"],
            lifecycle_state=self.lifecycle_state,
        )

    def report(self) -> None:
        sup = self.supervisor
        level, parts = self.level()
        extra = {}
        if self.mode_since is not None:
            extra["mode_since_s"] = round(self.mode_since, 3)
        # mypy picks getattr's bool-default overload from the `and`; model_hash: an MPPI nominal's only
        if sup.nominal is not None and getattr(sup.nominal, "model_hash", ""):  # type: ignore[arg-type]
            extra["model_hash"] = sup.nominal.model_hash[:16]  # type: ignore[attr-defined]
            extra["model"] = self.values["model"]
        self.diag.report(
            level,
            "; ".join(parts),
            mode=self.mode or "waiting",
            lifecycle_state=self.lifecycle_state,
            algorithm=self.values["algorithm"],
            reference=self.scenario is not None,
            certificate_ok=sup.certificate_ok,
            **extra,
            **self.stats(),
        )


def check_envelope(state: np.ndarray, record: Benchmark) -> None:
    """Refuse a state no vehicle can be in (a finite but absurd estimate would otherwise drive MPPI and
    ``cmd_vel``): a vehicle's |position| <= 1e6 m per axis (the path limit) and |speed| <= MAX_SPEED."""
    position = [abs(state[i]) for i in record.position_states]
    speed = 0.0 if record.speed_state is None else abs(state[record.speed_state])
    if any(p > 1e6 for p in position) or speed > MAX_SPEED:
        raise NonFiniteError(
            f"state {np.round(state, 3).tolist()} is outside the envelope |p| <= 1e6 m, |v| <= {MAX_SPEED:g} m/s"
        )


class _Unready:
    """Placeholder safe controller before the reference arrives (the supervisor then only stops)."""

    def reset(self) -> None:
        pass

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        raise CertMppiError("no reference yet")


def main(argv: list[str] | None = None) -> int:
    from cert_mppi_ros.ros.runtime import run_node

    return run_node(ControllerNode, "controller", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
