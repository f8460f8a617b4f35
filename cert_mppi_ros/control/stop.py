"""The stop command: brake to zero speed and hold it, never reverse (no rclpy; the controller node's stop).

A vehicle commanded by acceleration keeps accelerating backwards under a constant braking command once it
has stopped, so a stop must know the speed. :class:`SpeedTracker` keeps the newest estimate and
dead-reckons it forward through the plant model with the commands the controller has given since (what
the vehicle was told to do), so the stop keeps working when the estimate is the input that went stale.
:class:`BrakeToHold` turns that speed into the command: full braking (``brake_accel``) while the speed
is high, a deadbeat ramp ``a = -v / hold_time`` near zero (no overshoot when the command is held for up
to ``hold_time`` seconds), ``a = 0`` once stopped, and a positive acceleration back to zero if the
vehicle is found rolling backwards. With no speed known at all (no estimate ever received: the
controller never drove the vehicle) the command is ``a = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.dynamics import ContinuousDynamics, rk4_step
from ..core.errors import ConfigError


@dataclass
class SpeedTracker:
    """Speed [m/s] now: the last measured state rolled forward through the plant model with the commands
    the controller has given since (dead reckoning; what the vehicle was told to do).

    ``measured(t, state, xi)`` records an estimate at time ``t`` [s]; ``commanded(t, u)`` records that
    ``u`` (m,) is held from ``t`` on; ``speed(t)`` integrates ``dynamics`` (RK4, steps of at most
    ``max_step`` s, at most ``horizon`` s past the estimate) and returns the state's ``speed_index``
    entry. Times are the controller clock's; only differences are used (any epoch). The plant model is
    the one the controller already holds (for the bicycle its friction-limited braking, at the last xi);
    for a vehicle whose braking differs the prediction is only as good as that model, which is why the
    vehicle side stops on its own too (the plant node's command timeout).
    """

    dynamics: ContinuousDynamics
    speed_index: int
    max_step: float = 0.02
    horizon: float = 60.0
    time: float | None = None
    state: np.ndarray | None = None
    extrinsic: np.ndarray | None = None
    control: np.ndarray | None = None
    since: float = 0.0  # seconds integrated past the last estimate

    @property
    def value(self) -> float | None:
        return None if self.state is None else float(self.state[self.speed_index])

    def measured(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> None:
        state, extrinsic = np.asarray(state, dtype=float), np.asarray(extrinsic, dtype=float)
        if math.isfinite(time) and np.isfinite(state).all() and np.isfinite(extrinsic).all():
            self.time, self.state, self.extrinsic, self.since = (
                float(time),
                state.copy(),
                extrinsic.copy(),
                0.0,
            )

    def observed_speed(self, time: float, speed: float, gain: float = 0.1) -> None:
        """Blend a raw speed measurement [m/s] into the dead-reckoned state (``gain`` in (0, 1]: a
        first-order filter against its noise); keeps the stop honest when the plant brakes differently
        from the model or on its own."""
        if self.state is None or self.time is None or not (math.isfinite(time) and math.isfinite(speed)):
            return
        state = self._roll(time).copy()
        state[self.speed_index] += gain * (float(speed) - state[self.speed_index])
        self.state, self.time, self.since = state, max(self.time, float(time)), 0.0

    def commanded(self, time: float, control: np.ndarray) -> None:
        control = np.asarray(control, dtype=float)
        if self.time is None or not (math.isfinite(time) and np.isfinite(control).all()):
            return
        self.state, self.since = self._roll(time), self.since + max(0.0, float(time) - self.time)
        self.time = max(self.time, float(time))
        self.control = control.copy()

    def speed(self, time: float) -> float | None:
        """The dead-reckoned speed at ``time`` (None before the first estimate)."""
        if self.state is None or self.time is None:
            return None
        return float(self._roll(time)[self.speed_index])

    def _roll(self, time: float) -> np.ndarray:
        assert self.state is not None and self.time is not None and self.extrinsic is not None
        span = min(float(time) - self.time, self.horizon - self.since) if math.isfinite(time) else 0.0
        if span <= 0 or self.control is None:
            return self.state
        return roll(self.dynamics, self.state, self.control, self.extrinsic, self.time, span, self.max_step)


def roll(
    dynamics: ContinuousDynamics,
    state: np.ndarray,
    control: np.ndarray,
    extrinsic: np.ndarray,
    time: float,
    span: float,
    max_step: float = 0.02,
) -> np.ndarray:
    """``state`` (n,) at ``time`` [s] rolled ``span`` seconds forward under the held ``control`` (m,) and
    ``extrinsic`` (k,) (RK4 in steps of at most ``max_step``; ``span <= 0`` returns ``state``)."""
    if not (math.isfinite(span) and span > 0):
        return np.asarray(state, dtype=float)
    steps = max(1, math.ceil(span / max_step))
    h = span / steps
    x = np.asarray(state, dtype=float)[None]
    u, xi = np.asarray(control, dtype=float)[None], np.asarray(extrinsic, dtype=float)[None]
    for i in range(steps):
        x = rk4_step(dynamics, time + i * h, x, u, xi, h)
    return x[0]


@dataclass
class BrakeToHold:
    """Stop command (m,) for a speed: steering 0, acceleration towards v = 0, never beyond it.

    ``speed_index``: index of the acceleration in the command (None: a plant without speed, the stop is
    all zeros, e.g. Duffing's u = 0). ``brake_accel`` < 0 [m/s^2] is the strongest braking used;
    ``hold_time`` [s] the longest the command may be held (the deadbeat ramp below ``|brake_accel| *
    hold_time`` m/s); ``stopped_speed`` [m/s] counts as standing still.
    """

    control_dim: int
    speed_index: int | None = None
    brake_accel: float = -2.0
    hold_time: float = 0.1
    stopped_speed: float = 0.03
    _zero: np.ndarray = field(init=False, repr=False, compare=False)
    holding: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.brake_accel) and self.brake_accel < 0):
            raise ConfigError(f"brake_accel={self.brake_accel!r} must be a finite number < 0 m/s^2")
        if not (math.isfinite(self.hold_time) and self.hold_time > 0):
            raise ConfigError(f"hold_time={self.hold_time!r} must be a finite number > 0 s")
        if self.speed_index is not None and not 0 <= self.speed_index < self.control_dim:
            raise ConfigError(f"speed_index={self.speed_index!r} must be in [0, {self.control_dim})")
        self._zero = np.zeros(int(self.control_dim))

    def reset(self) -> None:
        self.holding = False

    def command(self, speed: float | None) -> np.ndarray:
        """The command for the current ``speed`` [m/s] (None: unknown -> zero acceleration)."""
        out = self._zero.copy()
        if self.speed_index is None or speed is None or not math.isfinite(speed):
            return out
        band = 3.0 * self.stopped_speed if self.holding else self.stopped_speed
        self.holding = abs(speed) <= band
        if not self.holding:
            limit = -self.brake_accel
            out[self.speed_index] = min(limit, max(-limit, -speed / self.hold_time))
        return out
