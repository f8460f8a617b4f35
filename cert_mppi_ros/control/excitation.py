r"""Excitation for data collection: pure pursuit on a random reference with a bounded dither (no rclpy).

A model of a vehicle is only as good as the data it was fitted on: driving one lane change at one speed
teaches it nothing about the rest of its envelope. :class:`Exciter` drives a vehicle (state ``[x, y, psi,
v]``, command ``[delta rad, a m/s^2]``) over a seeded random reference inside a geofence, with a random
speed profile and a band-limited dither on both inputs, so that the recorded odometry and commands span
the speeds, curvatures and accelerations the model must predict. The ``exciter`` node
(:mod:`cert_mppi_ros.nodes.exciter`) wraps it; ``docs/exciter.md`` describes a run.

**The reference** (:func:`random_reference`) is generated up front, in the start frame (origin at the
start position, heading 0, then rotated and shifted onto the start pose), ``length = duration * max_speed
+`` the braking distance, the largest look-ahead and the projection window: a path the vehicle can never
run off the end of. Its heading is integrated from a curvature in arc length that is a random
piecewise-linear function (knots every ``curvature_distance_min`` to ``curvature_distance_max`` metres,
values uniform in ``[-kappa_max, kappa_max]``)::

    kappa_max = min(max_lateral_accel / max_speed^2, tan(steer_limit) / wheelbase)    [1/m]

so that at any speed up to ``max_speed`` it asks for at most ``max_lateral_accel`` and a steering angle
within ``steer_limit``. The curvature changes at most at ``kappa_rate = 2 kappa_max /
curvature_distance_min`` per metre (steering moves smoothly). **Geofence**: beyond the turn radius
``r_turn`` the curvature is a heading controller towards the start position, ``kappa = clip(4 kappa_max /
pi * e, -kappa_max, kappa_max)`` with ``e`` the angle from the heading to the bearing of the centre, with
the same rate limit. From ``r_turn`` the path needs at most ``curvature_distance_min`` metres to reverse
its curvature and then stays on a circle of radius ``1 / kappa_max`` until it heads inwards, so it never
gets farther than::

    r_turn + curvature_distance_min + 2 / kappa_max  =  geofence_radius - geofence_margin

(which defines ``r_turn``; :func:`turn_radius` requires ``r_turn >= 1 / kappa_max``, where the heading
controller is monotone, and raises :class:`~cert_mppi_ros.core.errors.ConfigError` otherwise; the
generated path is checked against the bound). The margin is room for the vehicle's tracking error.

**The speed profile** (:class:`SpeedProfile`) is piecewise linear in time: every ``speed_hold_min`` to
``speed_hold_max`` seconds a new level uniform in ``[min_speed, max_speed]`` (redrawn while it is within a
quarter of the range of the current one), reached at a random rate of 25 to 75 % of ``max_accel`` (up) or
``max_decel`` (down), from the vehicle's speed at the start.

**The dither** (:class:`Dither`, one on each input) is a smoothed multi-level random sequence: levels
uniform in ``[-amplitude, amplitude]`` held for random times in ``[dither_hold_min, dither_hold_max]``
seconds, each change a linear ramp over ``dither_transition`` seconds. Its spectrum is flat up to about
``1 / dither_hold_max`` and falls off as ``1/f^2`` above ``1 / dither_transition``: band-limited, so a
steering servo and an engine follow it.

**A command** (:meth:`Exciter.command`) is pure pursuit on the reference (steering ``delta = atan(2 L
sin(alpha) / d)`` towards the point ``min_lookahead + lookahead_time v`` metres of arc length ahead of the
vehicle's projection, ``d`` its distance) plus the steering dither, and ``a = dv_ref/dt + speed_gain
(v_ref - v)`` plus the acceleration dither. The projection is LOCAL: only the arc length from 2 m behind
the last progress to ``min(projection_window, pi / kappa_max)`` ahead is searched (a long random path
crosses itself; a global nearest point would jump to another lap). Within ``pi / kappa_max`` of arc
length the path cannot come back within ``2 / kappa_max`` of itself, so the window is unambiguous.

**The safety envelope** (:func:`apply_envelope`) is applied last, to every command: ``|delta| <=
min(steer_limit, atan(wheelbase max_lateral_accel / v^2))``, ``a`` in ``[-max_decel, max_accel]``, ``a <=
-min(max_decel, 2 (v - max_speed))`` above ``max_speed``, and ``a >= 0`` while rolling backwards. Each
clipping is an intervention, counted by reason (:attr:`Exciter.interventions`, :attr:`Exciter.last_intervention`).

**The end** (:meth:`Exciter.finished`): ``duration`` seconds after the first command, or earlier when the
vehicle itself leaves the geofence or strays more than ``max_tracking_error`` metres from the reference,
the command brakes to rest and holds there (:class:`~cert_mppi_ros.control.stop.BrakeToHold`, at up to
``max_decel``, landing softly at ``a = -v / stop_ramp_time`` below ``max_decel * stop_ramp_time`` m/s: a
brake or engine that lags by up to ``stop_ramp_time / 4`` does not carry the vehicle into reverse), steering
along the reference while it rolls. :meth:`Exciter.hold` is the command without a state (stale odometry):
the same stop on the speed dead-reckoned from the last state and the commands since
(:class:`~cert_mppi_ros.control.stop.SpeedTracker`), the steering held.

Same seed, same start pose and the same states at the same times: the same commands.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, fields

import numpy as np

from ..core.errors import CertMppiError, ConfigError, NonFiniteError, ShapeError
from ..core.paths import ReferencePath
from ..plants import NOMINAL_EXTRINSIC, BicycleParams, KinematicBicycle
from .stop import BrakeToHold, SpeedTracker

# modes (the node reports them on /diagnostics)
WAITING, EXCITING, STOPPING, DONE, STALE = "waiting", "exciting", "stopping", "done", "stale"
MAX_SPEED = 40.0  # [m/s] the fastest any node commands (cert_mppi_ros.ros.conversions.MAX_SPEED)
OVERSPEED_GAIN = 2.0  # [1/s] braking above max_speed: a <= -min(max_decel, OVERSPEED_GAIN (v - max_speed))
RAMP_FRACTION = (0.25, 0.75)  # speed-profile ramps at this fraction of max_accel / max_decel
MIN_CHANGE = 0.25  # a new target speed differs from the current one by at least this fraction of the range
BEHIND = 2.0  # [m] the local projection also searches this far behind the last progress


def _positive(owner: str, name: str, value: object, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{owner}.{name}={value!r} must be a finite number")
    if value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(f"{owner}.{name}={value!r} must be {'>= 0' if allow_zero else '> 0'}")
    return float(value)


@dataclass(frozen=True)
class ExcitationLimits:
    """The safety limits of an excitation run (SI units; every command is clipped to them).

    min_speed, max_speed : range of the target speed [m/s], 0 <= min < max <= 40.
    max_accel, max_decel : largest acceleration and braking [m/s^2], both > 0.
    max_lateral_accel : bound on curvature * speed^2 of the reference and on the lateral acceleration the
        steering asks for, v^2 tan(delta) / L [m/s^2].
    steer_limit : largest steering angle [rad], in (0, pi/2).
    geofence_radius : the reference never leaves the disc of this radius around the start position [m];
        the vehicle leaving it ends the run (brake to rest).
    max_tracking_error : the vehicle farther than this from the reference ends the run [m].
    """

    min_speed: float = 3.0
    max_speed: float = 12.0
    max_accel: float = 1.5
    max_decel: float = 3.0
    max_lateral_accel: float = 4.0
    steer_limit: float = 0.5
    geofence_radius: float = 150.0
    max_tracking_error: float = 10.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _positive("ExcitationLimits", f.name, getattr(self, f.name), allow_zero=f.name == "min_speed")
        if self.max_speed > MAX_SPEED:
            raise ConfigError(f"ExcitationLimits.max_speed={self.max_speed!r} m/s must be <= {MAX_SPEED:g}")
        if self.min_speed >= self.max_speed:
            raise ConfigError(
                f"ExcitationLimits.min_speed={self.min_speed!r} m/s must be below max_speed={self.max_speed!r}"
            )
        if self.steer_limit >= math.pi / 2:
            raise ConfigError(f"ExcitationLimits.steer_limit={self.steer_limit!r} rad must be below pi/2")


@dataclass(frozen=True)
class ExcitationSettings:
    """How an excitation run drives (SI units; see the module docstring for what each shapes).

    seed : seed of the reference, the speed profile and the dither (integer >= 0).
    duration : excitation time [s] after the first command; then brake to rest and hold.
    wheelbase : the vehicle's wheelbase L [m] (its parameter, not code).
    lookahead_time, min_lookahead : pure pursuit looks ``min_lookahead + lookahead_time * v`` m ahead.
    speed_gain : proportional gain of the speed loop [1/s].
    steer_dither, accel_dither : dither amplitudes [rad], [m/s^2] (>= 0; 0 switches one off).
    dither_hold_min, dither_hold_max : a dither level is held this long [s].
    dither_transition : a dither level change ramps over this time [s], <= dither_hold_min.
    speed_hold_min, speed_hold_max : a new target speed every this many seconds.
    curvature_distance_min, curvature_distance_max : distance between curvature knots [m].
    geofence_margin : room between the reference's farthest point and the geofence [m].
    path_spacing : arc length between reference samples [m].
    projection_window : arc length ahead of the last progress searched by the local projection [m].
    stop_ramp_time : the stop's soft landing [s]: below ``max_decel * stop_ramp_time`` m/s it brakes at
        ``v / stop_ramp_time`` (no overshoot into reverse for an actuator lag up to a quarter of it).
    resume_after_stale : False (default): a stale-odometry episode ends the run (brake to rest and hold;
        a person restarts it); True: the excitation resumes when the odometry returns.
    """

    seed: int = 0
    duration: float = 360.0
    wheelbase: float = 2.5
    lookahead_time: float = 0.6
    min_lookahead: float = 4.0
    speed_gain: float = 0.8
    steer_dither: float = 0.03
    accel_dither: float = 0.4
    dither_hold_min: float = 0.5
    dither_hold_max: float = 2.0
    dither_transition: float = 0.2
    speed_hold_min: float = 4.0
    speed_hold_max: float = 12.0
    curvature_distance_min: float = 15.0
    curvature_distance_max: float = 60.0
    geofence_margin: float = 5.0
    path_spacing: float = 0.5
    projection_window: float = 40.0
    stop_ramp_time: float = 0.8
    resume_after_stale: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"ExcitationSettings.seed={self.seed!r} must be an integer >= 0")
        zero_ok = {"steer_dither", "accel_dither", "geofence_margin", "lookahead_time"}
        if not isinstance(self.resume_after_stale, bool):
            raise ConfigError(
                f"ExcitationSettings.resume_after_stale={self.resume_after_stale!r} must be a bool"
            )
        for f in fields(self):
            if f.name not in ("seed", "resume_after_stale"):
                _positive("ExcitationSettings", f.name, getattr(self, f.name), allow_zero=f.name in zero_ok)
        for low, high in (
            ("dither_hold_min", "dither_hold_max"),
            ("speed_hold_min", "speed_hold_max"),
            ("curvature_distance_min", "curvature_distance_max"),
            ("dither_transition", "dither_hold_min"),
            ("path_spacing", "curvature_distance_min"),
        ):
            if getattr(self, low) > getattr(self, high):
                raise ConfigError(
                    f"ExcitationSettings.{low}={getattr(self, low)!r} must not exceed {high}={getattr(self, high)!r}"
                )


def curvature_bound(limits: ExcitationLimits, wheelbase: float) -> float:
    """``kappa_max`` [1/m]: the largest curvature of the reference (lateral and steering limit)."""
    return min(limits.max_lateral_accel / limits.max_speed**2, math.tan(limits.steer_limit) / wheelbase)


def turn_radius(limits: ExcitationLimits, settings: ExcitationSettings) -> float:
    """``r_turn`` [m]: beyond it the reference turns back towards the start (module docstring).

    Raises :class:`ConfigError` naming ``geofence_radius`` when the disc is too small for the U-turn.
    """
    kappa = curvature_bound(limits, settings.wheelbase)
    need = settings.geofence_margin + settings.curvature_distance_min + 2.0 / kappa
    r_turn = limits.geofence_radius - need
    if r_turn < 1.0 / kappa:
        raise ConfigError(
            f"geofence_radius={limits.geofence_radius:g} m is too small: a reference with curvature <= "
            f"{kappa:.4g} 1/m (max_lateral_accel={limits.max_lateral_accel:g} m/s^2 at max_speed="
            f"{limits.max_speed:g} m/s) needs >= {need + 1.0 / kappa:.1f} m (3 / kappa_max + "
            f"curvature_distance_min + geofence_margin); lower max_speed or enlarge the area"
        )
    return r_turn


def reference_length(limits: ExcitationLimits, settings: ExcitationSettings) -> float:
    """Arc length [m] of the reference: ``duration * max_speed`` plus the braking distance, the largest
    look-ahead and the projection window (the vehicle never reaches its end)."""
    braking = limits.max_speed**2 / (2.0 * limits.max_decel)
    lookahead = settings.min_lookahead + settings.lookahead_time * limits.max_speed
    return settings.duration * limits.max_speed + braking + lookahead + settings.projection_window + 10.0


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def random_reference(
    limits: ExcitationLimits, settings: ExcitationSettings, rng: np.random.Generator, length: float
) -> ReferencePath:
    """The random reference in the start frame (starts at the origin, heading 0), ``length`` metres.

    Curvature from random piecewise-linear knots, rate-limited, replaced by the turn back towards the
    origin beyond :func:`turn_radius` (module docstring). Raises :class:`ConfigError` if the limits do
    not fit the geofence (or, as a last check, if the path came closer to it than ``geofence_margin``).
    """
    kappa_max = curvature_bound(limits, settings.wheelbase)
    r_turn = turn_radius(limits, settings)
    ds = settings.path_spacing
    n = int(math.ceil(length / ds)) + 1
    s = ds * np.arange(n)
    knots = [0.0]
    while knots[-1] < s[-1]:
        knots.append(
            knots[-1] + rng.uniform(settings.curvature_distance_min, settings.curvature_distance_max)
        )
    values = rng.uniform(-kappa_max, kappa_max, size=len(knots))
    values[0] = 0.0  # start straight ahead
    planned = np.interp(s, np.asarray(knots), values)
    max_change = 2.0 * kappa_max / settings.curvature_distance_min * ds
    gain = kappa_max / (math.pi / 4.0)
    x, y, heading, curvature = (np.zeros(n) for _ in range(4))
    px = py = h = k = 0.0
    for i in range(1, n):
        if math.hypot(px, py) > r_turn:
            error = _wrap(math.atan2(-py, -px) - h)
            target = min(kappa_max, max(-kappa_max, gain * error))
        else:
            target = float(planned[i])
        k_new = k + min(max_change, max(-max_change, target - k))
        mid = h + 0.25 * (k + k_new) * ds
        px, py = px + ds * math.cos(mid), py + ds * math.sin(mid)
        h, k = h + 0.5 * (k + k_new) * ds, k_new
        x[i], y[i], heading[i], curvature[i] = px, py, h, k
    reach = float(np.hypot(x, y).max())
    if reach > limits.geofence_radius - settings.geofence_margin + 1e-6:
        raise ConfigError(
            f"geofence_radius={limits.geofence_radius:g} m: the reference reached {reach:.1f} m, beyond "
            f"geofence_radius - geofence_margin; enlarge geofence_radius"
        )
    return ReferencePath(x=x, y=y, s=s, heading=heading, curvature=curvature)


def transform_path(path: ReferencePath, pose: np.ndarray) -> ReferencePath:
    """``path`` rotated by ``pose[2]`` [rad] and shifted to ``pose[:2]`` [m] (start frame -> world)."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    return ReferencePath(
        x=pose[0] + c * path.x - s * path.y,
        y=pose[1] + s * path.x + c * path.y,
        s=path.s,
        heading=path.heading + float(pose[2]),
        curvature=path.curvature,
    )


@dataclass(frozen=True)
class SpeedProfile:
    """A piecewise-linear target speed: breakpoints ``times`` (K,) [s], strictly increasing, and
    ``speeds`` (K,) [m/s]; constant before the first and after the last."""

    times: np.ndarray
    speeds: np.ndarray

    def speed(self, time: float) -> float:
        """Target speed [m/s] at ``time`` [s]."""
        return float(np.interp(time, self.times, self.speeds))

    def slope(self, time: float) -> float:
        """d(target speed)/dt [m/s^2] at ``time`` [s] (0 outside the breakpoints)."""
        i = int(np.searchsorted(self.times, time, side="right")) - 1
        if i < 0 or i >= len(self.times) - 1:
            return 0.0
        return float((self.speeds[i + 1] - self.speeds[i]) / (self.times[i + 1] - self.times[i]))


def random_speed_profile(
    limits: ExcitationLimits,
    settings: ExcitationSettings,
    rng: np.random.Generator,
    initial_speed: float = 0.0,
) -> SpeedProfile:
    """Random levels in ``[min_speed, max_speed]`` every ``speed_hold_min..max`` s, reached from
    ``initial_speed`` [m/s] at 25..75 % of ``max_accel`` / ``max_decel``, over ``duration`` s."""
    t, v = 0.0, float(min(max(initial_speed, 0.0), limits.max_speed))
    times, speeds = [t], [v]
    while t < settings.duration:
        level = rng.uniform(limits.min_speed, limits.max_speed)
        for _ in range(20):  # a change of at least a quarter of the range (deterministic: same rng)
            if abs(level - v) >= MIN_CHANGE * (limits.max_speed - limits.min_speed):
                break
            level = rng.uniform(limits.min_speed, limits.max_speed)
        limit = limits.max_accel if level > v else limits.max_decel
        rate = rng.uniform(*RAMP_FRACTION) * limit
        hold = rng.uniform(settings.speed_hold_min, settings.speed_hold_max)
        ramp = abs(level - v) / rate
        if ramp < hold:
            if ramp > 1e-9:
                times.append(t + ramp)
                speeds.append(level)
            v = level
        else:  # the next level comes before this one is reached
            v = v + math.copysign(rate * hold, level - v)
        t += hold
        times.append(t)
        speeds.append(v)
    return SpeedProfile(np.asarray(times), np.asarray(speeds))


@dataclass(frozen=True)
class Dither:
    """A smoothed multi-level random signal: ``levels[i]`` from ``times[i]`` on (K,), each change a linear
    ramp over ``transition`` seconds from the previous level (0 before the first)."""

    times: np.ndarray
    levels: np.ndarray
    transition: float

    def __call__(self, time: float) -> float:
        i = int(np.searchsorted(self.times, time, side="right")) - 1
        if i < 0:
            return 0.0
        before = float(self.levels[i - 1]) if i > 0 else 0.0
        frac = min(1.0, max(0.0, (time - float(self.times[i])) / self.transition))
        return before + (float(self.levels[i]) - before) * frac


def random_dither(amplitude: float, settings: ExcitationSettings, rng: np.random.Generator) -> Dither:
    """Levels uniform in ``[-amplitude, amplitude]`` held ``dither_hold_min..max`` s over ``duration``."""
    times = [0.0]
    while times[-1] < settings.duration:
        times.append(times[-1] + rng.uniform(settings.dither_hold_min, settings.dither_hold_max))
    levels = rng.uniform(-amplitude, amplitude, size=len(times)) if amplitude > 0 else np.zeros(len(times))
    return Dither(np.asarray(times), levels, settings.dither_transition)


def apply_envelope(
    command: np.ndarray, speed: float, limits: ExcitationLimits, wheelbase: float
) -> tuple[np.ndarray, list[str]]:
    """The command (2,) [delta rad, a m/s^2] clipped to the safety envelope at ``speed`` [m/s], and the
    reasons it was clipped (empty: untouched): ``steer_limit``, ``lateral_accel`` (|delta| <=
    atan(L max_lateral_accel / v^2)), ``max_accel``, ``max_decel``, ``overspeed`` (v > max_speed: a <=
    -min(max_decel, 2 (v - max_speed))), ``reverse`` (v < 0: a >= 0), ``non_finite`` (-> brake)."""
    steer, accel = float(command[0]), float(command[1])
    v = float(speed) if math.isfinite(speed) else 0.0
    reasons = []
    if not (math.isfinite(steer) and math.isfinite(accel)):
        steer, accel = 0.0 if not math.isfinite(steer) else steer, -limits.max_decel
        reasons.append("non_finite")
    lateral_cap = math.atan(wheelbase * limits.max_lateral_accel / max(v * v, 1e-12))
    cap = min(limits.steer_limit, lateral_cap)
    if abs(steer) > cap:
        steer = math.copysign(cap, steer)
        reasons.append("lateral_accel" if lateral_cap < limits.steer_limit else "steer_limit")
    if accel > limits.max_accel:
        accel = limits.max_accel
        reasons.append("max_accel")
    elif accel < -limits.max_decel:
        accel = -limits.max_decel
        reasons.append("max_decel")
    if v > limits.max_speed:
        ceiling = -min(limits.max_decel, OVERSPEED_GAIN * (v - limits.max_speed))
        if accel > ceiling:
            accel = ceiling
            reasons.append("overspeed")
    if v < 0.0 and accel < 0.0:
        accel = 0.0
        reasons.append("reverse")
    return np.array([steer, accel]), reasons


class Exciter:
    """Commands for an excitation run (module docstring): ``start(pose)``, then ``command(time, state)``
    every command period (or ``hold(time)`` while no state is fresh), until ``finished(time)`` and beyond
    (the hold command at rest).

    Times are seconds of any monotonic clock (only differences are used). After :meth:`start`,
    :attr:`reference` is the reference in the world frame, :attr:`mode` one of waiting, exciting,
    stopping, done, stale, :attr:`interventions` counts envelope clippings by reason and
    :attr:`last_intervention` names the last (empty: none), :attr:`end_reason` says why the excitation
    ended early (empty: it did not).
    """

    def __init__(self, limits: ExcitationLimits, settings: ExcitationSettings) -> None:
        self.limits = limits
        self.settings = settings
        self.kappa_max = curvature_bound(limits, settings.wheelbase)
        self.r_turn = turn_radius(limits, settings)  # raises now when the geofence is too small
        self.window = min(settings.projection_window, math.pi / self.kappa_max)
        self.plant = KinematicBicycle(
            BicycleParams(
                wheelbase=settings.wheelbase,
                steer_limit=limits.steer_limit,
                accel_min=-limits.max_decel,
                accel_max=limits.max_accel,
            )
        )
        self.xi = np.asarray(NOMINAL_EXTRINSIC["bicycle"], dtype=float)
        self.reference: ReferencePath | None = None
        self.origin: np.ndarray | None = None
        self.profile: SpeedProfile | None = None
        self.steer_dither: Dither | None = None
        self.accel_dither: Dither | None = None
        self.mode = WAITING
        self.interventions: Counter = Counter()
        self.last_intervention = ""
        self.end_reason = ""
        self.progress = 0.0
        self.lateral = 0.0
        self.t0: float | None = None
        self.elapsed = 0.0
        self.last_command = np.zeros(2)
        self._stopper = BrakeToHold(2, 1, brake_accel=-limits.max_decel, hold_time=settings.stop_ramp_time)
        self._tracker = SpeedTracker(self.plant, speed_index=3)

    # -- set-up ------------------------------------------------------------------------------------
    def start(self, pose: np.ndarray, time: float | None = None) -> None:
        """Anchor a fresh reference at ``pose`` [x m, y m, psi rad] (or a state [x, y, psi, v]: the speed
        profile starts from v); the excitation clock starts at ``time`` [s] (None: the first command)."""
        pose = np.asarray(pose, dtype=float).reshape(-1)
        if pose.shape not in ((3,), (4,)):
            raise ShapeError(
                f"start pose: expected shape (3,) [x, y, psi] or (4,) [x, y, psi, v], got {pose.shape}"
            )
        if not np.isfinite(pose).all():
            raise NonFiniteError(f"start pose {pose.tolist()} is not finite")
        seeds = np.random.SeedSequence(self.settings.seed).spawn(4)
        rngs = [np.random.default_rng(seed) for seed in seeds]
        local = random_reference(
            self.limits, self.settings, rngs[0], reference_length(self.limits, self.settings)
        )
        self.reference = transform_path(local, pose[:3])
        self.origin = pose[:2].copy()
        self.profile = random_speed_profile(
            self.limits, self.settings, rngs[1], pose[3] if pose.size == 4 else 0.0
        )
        self.steer_dither = random_dither(self.settings.steer_dither, self.settings, rngs[2])
        self.accel_dither = random_dither(self.settings.accel_dither, self.settings, rngs[3])
        self.mode = EXCITING
        self.interventions.clear()
        self.last_intervention = ""
        self.end_reason = ""
        self.progress, self.lateral = 0.0, 0.0
        self.t0 = None if time is None else float(time)
        self.elapsed = 0.0
        self.last_command = np.zeros(2)
        self._stopper.reset()
        self._tracker = SpeedTracker(self.plant, speed_index=3)

    @property
    def started(self) -> bool:
        return self.reference is not None

    def reference_points(self, spacing: float = 1.0) -> np.ndarray:
        """The reference in the world frame, (P, 3) rows [x m, y m, heading rad], every ``spacing`` m."""
        if self.reference is None:
            return np.zeros((0, 3))
        return self.reference.sample(np.arange(0.0, self.reference.length, float(spacing)))

    def finished(self, time: float) -> bool:
        """Whether the excitation is over at ``time`` [s]: ``duration`` has passed, or it ended early."""
        if not self.started or self.t0 is None:
            return False
        return bool(self.end_reason) or time - self.t0 >= self.settings.duration

    # -- commands ----------------------------------------------------------------------------------
    def command(self, time: float, state: np.ndarray) -> np.ndarray:
        """The command (2,) [steering rad, acceleration m/s^2] for ``state`` (4,) [x, y, psi, v] at
        ``time`` [s], within the safety envelope."""
        if self.reference is None:
            raise CertMppiError("Exciter.command: call start(pose) first")
        state = np.asarray(state, dtype=float).reshape(-1)
        if state.shape != (4,):
            raise ShapeError(f"state: expected shape (4,) [x, y, psi, v], got {state.shape}")
        if not np.isfinite(state).all():
            raise NonFiniteError(f"state {state.tolist()} is not finite")
        time = float(time)
        if self.t0 is None:
            self.t0 = time
        elapsed = self.elapsed = time - self.t0
        v = float(state[3])
        self._tracker.measured(elapsed, state, self.xi)
        self.progress, self.lateral = self.reference.project_local(
            state[:2], self.progress - BEHIND, self.progress + self.window
        )
        self._check_vehicle(state)
        steer = self._pursuit(state)
        if self.finished(time):
            braking = self._stopper.command(v)
            if self._stopper.holding or self.mode == DONE:
                self.mode, steer = DONE, float(self.last_command[0])
            else:
                self.mode = STOPPING
            raw = np.array([steer, braking[1]])
        else:
            assert (
                self.profile is not None and self.steer_dither is not None and self.accel_dither is not None
            )
            self.mode = EXCITING
            self._stopper.reset()
            accel = self.profile.slope(elapsed) + self.settings.speed_gain * (self.profile.speed(elapsed) - v)
            raw = np.array([steer + self.steer_dither(elapsed), accel + self.accel_dither(elapsed)])
        return self._output(elapsed, raw, v)

    def hold(self, time: float) -> np.ndarray:
        """The command (2,) without a fresh state (stale odometry): brake to rest on the dead-reckoned
        speed and hold, steering held; mode ``stale``. Unless ``resume_after_stale``, this ends the run:
        when the odometry returns the exciter brakes to rest and holds (``done``). (Before :meth:`start`:
        zeros.)"""
        if self.reference is None or self.t0 is None:
            return np.zeros(2)
        elapsed = self.elapsed = float(time) - self.t0
        if not self.settings.resume_after_stale and not self.end_reason:
            self.end_reason = "the odometry went stale (resume_after_stale is false: restart to drive again)"
        speed = self._tracker.speed(elapsed)
        braking = self._stopper.command(speed)
        self.mode = STALE
        return self._output(elapsed, np.array([self.last_command[0], braking[1]]), speed)

    def target_speed(self, time: float) -> float:
        """The speed profile's target [m/s] at ``time`` [s] (0 once the excitation is over)."""
        if self.profile is None or self.t0 is None or self.finished(time):
            return 0.0
        return self.profile.speed(float(time) - self.t0)

    # -- internals -----------------------------------------------------------------------------------
    def _pursuit(self, state: np.ndarray) -> float:
        assert self.reference is not None
        px, py, psi, v = (float(value) for value in state)
        lookahead = self.settings.min_lookahead + self.settings.lookahead_time * max(v, 0.0)
        target = self.reference.sample(self.progress + lookahead)
        alpha = math.atan2(target[1] - py, target[0] - px) - psi
        distance = max(math.hypot(target[0] - px, target[1] - py), 1e-3)
        return math.atan2(2.0 * self.settings.wheelbase * math.sin(alpha), distance)

    def _check_vehicle(self, state: np.ndarray) -> None:
        """End the excitation early when the vehicle left the geofence or the reference."""
        if self.end_reason or self.origin is None:
            return
        radius = float(np.hypot(*(state[:2] - self.origin)))
        if radius > self.limits.geofence_radius:
            self.end_reason = (
                f"the vehicle left the geofence: {radius:.1f} m > geofence_radius="
                f"{self.limits.geofence_radius:g} m from the start"
            )
        elif abs(self.lateral) > self.limits.max_tracking_error:
            self.end_reason = (
                f"the vehicle is {abs(self.lateral):.1f} m from the reference > max_tracking_error="
                f"{self.limits.max_tracking_error:g} m"
            )

    def _output(self, elapsed: float, raw: np.ndarray, speed: float | None) -> np.ndarray:
        command, reasons = apply_envelope(
            raw, 0.0 if speed is None else speed, self.limits, self.settings.wheelbase
        )
        self.interventions.update(reasons)
        if reasons:
            self.last_intervention = "+".join(reasons)
        self.last_command = command
        self._tracker.commanded(elapsed, command)
        return command.copy()
