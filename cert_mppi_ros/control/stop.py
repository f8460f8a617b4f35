"""The stop command: brake to zero speed and hold it, never reverse (no rclpy; the controller node's stop).

A vehicle commanded by acceleration keeps accelerating backwards under a constant braking command once it
has stopped, so a stop must know the speed. :class:`SpeedTracker` keeps the newest measured speed and
dead-reckons it forward with the accelerations the controller has commanded since (what the vehicle was
told to do), so the stop keeps working when the estimate that triggered it is the input that went stale.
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

from ..core.errors import ConfigError


@dataclass
class SpeedTracker:
    """Speed [m/s] now, from the last measured speed plus the commanded accelerations since.

    ``measured(t, v)`` records a measurement at time ``t`` [s]; ``commanded(t, a)`` records that ``a``
    [m/s^2] is held from ``t`` on; ``speed(t)`` integrates the held acceleration from the newest of the
    two to ``t``. Times are the controller clock's; only differences are used (any epoch).
    """

    time: float | None = None
    value: float | None = None
    accel: float = 0.0

    def measured(self, time: float, speed: float) -> None:
        if math.isfinite(time) and math.isfinite(speed):
            self.time, self.value = float(time), float(speed)

    def commanded(self, time: float, accel: float) -> None:
        if self.time is None or not (math.isfinite(time) and math.isfinite(accel)):
            return
        self.value = self.speed(time)
        self.time = max(self.time, float(time))
        self.accel = float(accel)

    def speed(self, time: float) -> float | None:
        """The dead-reckoned speed at ``time`` (None before the first measurement)."""
        if self.value is None or self.time is None:
            return None
        if not math.isfinite(time):
            return self.value
        return self.value + self.accel * max(0.0, float(time) - self.time)


@dataclass(frozen=True)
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
    stopped_speed: float = 0.01
    _zero: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.brake_accel) and self.brake_accel < 0):
            raise ConfigError(f"brake_accel={self.brake_accel!r} must be a finite number < 0 m/s^2")
        if not (math.isfinite(self.hold_time) and self.hold_time > 0):
            raise ConfigError(f"hold_time={self.hold_time!r} must be a finite number > 0 s")
        if self.speed_index is not None and not 0 <= self.speed_index < self.control_dim:
            raise ConfigError(f"speed_index={self.speed_index!r} must be in [0, {self.control_dim})")
        object.__setattr__(self, "_zero", np.zeros(int(self.control_dim)))

    def command(self, speed: float | None) -> np.ndarray:
        """The command for the current ``speed`` [m/s] (None: unknown -> zero acceleration)."""
        out = self._zero.copy()
        if self.speed_index is None or speed is None or not math.isfinite(speed):
            return out
        if abs(speed) > self.stopped_speed:
            limit = -self.brake_accel
            out[self.speed_index] = min(limit, max(-limit, -speed / self.hold_time))
        return out
