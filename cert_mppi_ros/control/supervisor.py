"""The controller node's mode logic, without ROS: which controller produces the command, and why.

Modes (reported on ``/diagnostics`` as ``mode``):

``nominal``
    the configured tracking controller (ICODE-MPPI) runs.
``safe``
    the documented safe mode: model-free pure pursuit at ``safe_speed_scale`` times the reference speed
    (bicycle) or PD plus feed-forward (Duffing), :mod:`cert_mppi_ros.control.baseline`. Entered while the
    certificate monitor reports ERROR (a certificate failed, or the data left its bound), while the
    nominal controller could not be built (missing or corrupt model file), while the tracking error
    exceeds ``max_tracking_error`` (until it is back below half of it), and for any step in which the
    nominal controller returns a non-finite command or raises.
``stop``
    the safe command for stale inputs: no complete input set (estimate and xi) for ``stale_timeout``
    seconds (or none yet after the start-up grace), or a non-finite state. Bicycle: steering 0 and
    :class:`~cert_mppi_ros.control.stop.BrakeToHold`: brake at up to ``brake_accel`` to zero speed and
    hold it there, never reversing (the speed is the newest estimate dead-reckoned with the commanded
    accelerations, :class:`~cert_mppi_ros.control.stop.SpeedTracker`; unknown speed: a = 0); Duffing:
    u = 0. Published on a wall-clock watchdog, since stale inputs produce no step to answer.

Also here: :class:`ComputeStats` and :class:`DegradationLog` (what the status counts) and
:func:`roll_up`, the status level and message the node publishes.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cert_mppi_ros.control.stop import BrakeToHold, SpeedTracker
from cert_mppi_ros.plants.simulate import Controller

NOMINAL, SAFE, STOP = "nominal", "safe", "stop"


@dataclass
class Decision:
    """A command (m,), the mode that produced it, and the reason when it is not ``nominal``."""

    command: np.ndarray
    mode: str
    reason: str = ""


@dataclass
class Supervisor:
    """Choose between the nominal controller, the safe controller and the stop command.

    ``nominal`` may be None (it failed to build: ``nominal_error`` says why). ``certificate_ok`` is
    updated from the monitor's status. ``speed`` (None: the plant has no speed, the stop is zeros) sees
    every estimate and every command given, so that a stop knows the speed. ``tracking_error(state)`` [m]
    (e.g. the distance to the reference path) with ``tracking_limit`` > 0: safe mode from the step the
    error exceeds the limit until it is back below half of it (hysteresis, so the modes do not chatter).
    """

    safe: Controller
    stopper: BrakeToHold
    speed: SpeedTracker | None = None
    nominal: Controller | None = None
    nominal_error: str = ""
    certificate_ok: bool = True
    certificate_reason: str = ""
    tracking_error: Callable[[np.ndarray], float] | None = None
    tracking_limit: float = 0.0
    counts: dict[str, int] = field(default_factory=lambda: {NOMINAL: 0, SAFE: 0, STOP: 0})
    off_track: bool = False

    def reset(self) -> None:
        self.safe.reset()
        if self.nominal is not None:
            self.nominal.reset()

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> Decision:
        """The command for ``state`` (n,) and ``extrinsic`` (k,) at ``time`` [s]."""
        if not (np.isfinite(state).all() and np.isfinite(extrinsic).all()):
            return self.stop(time, "non-finite state or extrinsic input")
        if self.speed is not None:
            self.speed.measured(time, state, extrinsic)
        reason = ""
        if self.nominal is None:
            reason = f"nominal controller unavailable: {self.nominal_error}"
        elif not self.certificate_ok:
            reason = f"certificate monitor: {self.certificate_reason or 'ERROR'}"
        elif self._is_off_track(state):
            reason = (
                f"tracking error above max_tracking_error={self.tracking_limit:g} m (safe mode until it is "
                f"below {0.5 * self.tracking_limit:g} m)"
            )
        else:
            try:
                command = np.asarray(self.nominal.command(time, state, extrinsic), dtype=float)
            except Exception as exc:  # a failing model must not take the vehicle with it
                reason = f"nominal controller raised {type(exc).__name__}: {exc}"
            else:
                flag = getattr(self.nominal, "last_flag", "")
                if np.isfinite(command).all() and command.shape == (self.stopper.control_dim,) and not flag:
                    return self._count(Decision(command, NOMINAL, ""), time)
                reason = f"nominal controller returned {command.tolist()}" + (f" ({flag})" if flag else "")
        try:
            command = np.asarray(self.safe.command(time, state, extrinsic), dtype=float)
        except Exception as exc:  # the safe mode must not fail open either
            return self.stop(time, f"{reason}; safe controller raised {type(exc).__name__}: {exc}")
        if not np.isfinite(command).all() or command.shape != (self.stopper.control_dim,):
            return self.stop(time, f"{reason}; safe controller returned {command.tolist()}")
        return self._count(Decision(command, SAFE, reason), time)

    def _is_off_track(self, state: np.ndarray) -> bool:
        """Whether the tracking error is too large (entered above the limit, left below half of it)."""
        if self.tracking_error is None or self.tracking_limit <= 0:
            self.off_track = False
            return False
        error = float(self.tracking_error(state))
        if not np.isfinite(error) or error > self.tracking_limit:
            self.off_track = True
        elif error < 0.5 * self.tracking_limit:
            self.off_track = False
        return self.off_track

    def stop(self, time: float, reason: str, count: bool = True) -> Decision:
        """The stop command at ``time`` [s]: brake to zero speed and hold (never reverse). ``count=False``
        for a stop that is not a control step (the one a deactivation publishes): not in :attr:`counts`."""
        speed = self.speed.speed(time) if self.speed is not None else None
        return self._count(Decision(self.stopper.command(speed), STOP, reason), time, count)

    def _count(self, decision: Decision, time: float, count: bool = True) -> Decision:
        if count:
            self.counts[decision.mode] += 1
        if decision.mode != STOP:
            self.stopper.reset()
        if self.speed is not None:
            self.speed.commanded(time, decision.command)
        return decision


class ComputeStats:
    """Compute time per control step [ms]: count, and median / p95 / p99 / max over the last ``keep`` steps
    (bounded memory for runs of any length; the max is over the whole run)."""

    def __init__(self, keep: int = 20_000) -> None:
        self.recent: deque[float] = deque(maxlen=keep)
        self.count = 0
        self.max = 0.0

    def add(self, ms: float) -> None:
        self.recent.append(float(ms))
        self.count += 1
        self.max = max(self.max, float(ms))

    def summary(self) -> dict[str, float]:
        if not self.recent:
            return {}
        ms = np.fromiter(self.recent, float, len(self.recent))
        return {
            "compute_ms_median": float(np.median(ms)),
            "compute_ms_p95": float(np.percentile(ms, 95)),
            "compute_ms_p99": float(np.percentile(ms, 99)),
            "compute_ms_max": self.max,
        }


class DegradationLog:
    """Events that degrade control (stale drops, deadline misses, skipped steps...) with their wall time;
    ``recent(now)`` counts those of the last ``window`` seconds per kind (at most ``keep`` kept)."""

    def __init__(self, window: float, keep: int = 10_000) -> None:
        self.window = float(window)
        self.events: deque[tuple[float, str, int]] = deque(maxlen=keep)

    def add(self, kind: str, count: int = 1, now: float | None = None) -> None:
        import time as wallclock

        self.events.append((wallclock.monotonic() if now is None else now, kind, int(count)))

    def recent(self, now: float) -> dict[str, int]:
        while self.events and self.events[0][0] < now - self.window:
            self.events.popleft()
        counts: Counter[str] = Counter()
        for _, kind, count in self.events:
            counts[kind] += count
        return dict(counts)


LIFECYCLE_SAYS = {
    "unconfigured": "no controller built, waiting for configure",
    "inactive": "built, not subscribed, publishing no command",
    "finalized": "shut down",
}


def roll_up(
    mode: str,
    reason: str,
    nominal_error: str,
    certificate_ok: bool,
    certificate_reason: str,
    recent: dict[str, int],
    window: float,
    algorithm: str,
    lifecycle_state: str = "active",
) -> tuple[str, list[str]]:
    """The controller's status: (level 'OK' | 'WARN' | 'ERROR', message parts, most important first).

    ``mode`` is the last control step's ('' before any: waiting) and ``reason`` why; ``nominal_error`` a
    nominal controller that failed to build (ERROR: the vehicle runs on the safe mode); a certificate that
    is not OK is WARN (the next step will be safe mode); degradation events of the last ``window``
    seconds (``recent``, kind -> count, :class:`DegradationLog`) are WARN; a node that is not active says
    its lifecycle state first and drops what only an active controller can be doing.
    """
    mode = mode or "waiting"
    level, parts = "OK", []
    if mode == STOP:
        level, parts = "WARN", [f"stop command: {reason}"]
    elif mode == SAFE:
        level, parts = "WARN", [f"safe mode: {reason}"]
    if nominal_error:
        level = "ERROR"
        if mode != SAFE:
            parts.append(f"nominal controller unavailable: {nominal_error}")
    if not certificate_ok and mode != SAFE:
        level = "ERROR" if level == "ERROR" else "WARN"
        parts.append(f"will use safe mode: {certificate_reason}")
    if recent:
        level = "ERROR" if level == "ERROR" else "WARN"
        parts.append(
            f"degraded (last {window:g} s): " + ", ".join(f"{n} {what}" for what, n in recent.items())
        )
    if not parts:
        parts = ["waiting for inputs" if mode == "waiting" else f"{algorithm} running"]
    if lifecycle_state != "active":  # no subscriptions, no commands: say so first
        what = LIFECYCLE_SAYS.get(lifecycle_state, "not commanding")
        kept = [
            p for p in parts if not p.startswith(("waiting", "stop command")) and not p.endswith(" running")
        ]
        parts = [f"{lifecycle_state}: {what}", *kept]
    return level, parts
