"""Input checks and stamp synchronization for the nodes (pure Python, no rclpy; unit-tested alone).

A node never dies on a bad message: :class:`InputGate` says why a message must be dropped (wrong frame,
stale or out-of-order stamp), the conversions raise on NaN/inf, and the node reports the reason on
``/diagnostics``. :class:`StampSync` groups messages of several topics that carry the same stamp, so a
lockstep run processes step ``k`` only once all of its inputs are there, whatever order DDS delivered them
in: that is what makes a lockstep run (and its replay) deterministic.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from cert_mppi_ros.core.errors import ConfigError


@dataclass
class InputGate:
    """Accept or refuse a message by its header.

    ``frame_ids`` maps topic -> the frame its messages must carry (missing: any frame). A stamp older than
    ``max_age_ns`` relative to the node's clock is stale (``max_age_ns <= 0`` disables the check; so does a
    clock at 0, i.e. no ``/clock`` yet); one more than ``max_future_ns`` ahead of the clock is refused as
    future (a wrong epoch, or garbage: accepted, it would make every later genuine message "out of
    order"); a stamp not later than the last accepted one of the same topic is out of order. When the
    clock jumps back by more than a second (a simulator restarted) the last accepted stamps are forgotten.
    ``drops`` counts the reasons.
    """

    frame_ids: dict[str, str] = field(default_factory=dict)
    max_age_ns: int = 0
    max_future_ns: int = 0
    last_now: int = 0
    last_stamp: dict[str, int] = field(default_factory=dict)
    drops: Counter = field(default_factory=Counter)
    _before: dict[str, int | None] = field(default_factory=dict, repr=False)

    def check(self, topic: str, stamp_ns: int, frame_id: str, now_ns: int) -> str | None:
        """None to accept (and remember the stamp), else the reason the message is dropped."""
        want = self.frame_ids.get(topic)
        reason = None
        if now_ns > 0 and self.last_now > 0 and now_ns < self.last_now - 1_000_000_000:
            self.last_stamp.clear()  # the clock went back: a new epoch
            self.drops["clock_jumps"] += 1
        self.last_now = max(now_ns, 0) if now_ns > 0 else self.last_now
        if stamp_ns < 0:
            reason = f"{topic}: stamp {stamp_ns / 1e9:.3f} s is negative"
        elif self.max_future_ns > 0 and now_ns > 0 and stamp_ns - now_ns > self.max_future_ns:
            reason = (
                f"{topic}: stamp {stamp_ns / 1e9:.3f} s is {(stamp_ns - now_ns) / 1e9:.3f} s ahead of the clock "
                f"> max future {self.max_future_ns / 1e9:.3f} s (another epoch? use_sim_time?)"
            )
        elif want is not None and frame_id != want:
            reason = f"{topic}: frame_id {frame_id!r}, expected {want!r}"
        elif topic in self.last_stamp and stamp_ns <= self.last_stamp[topic]:
            reason = (
                f"{topic}: stamp {stamp_ns / 1e9:.3f} s is not after the last accepted "
                f"{self.last_stamp[topic] / 1e9:.3f} s (out of order or repeated)"
            )
        elif self.max_age_ns > 0 and now_ns > 0 and now_ns - stamp_ns > self.max_age_ns:
            reason = (
                f"{topic}: stamp {stamp_ns / 1e9:.3f} s is stale: {(now_ns - stamp_ns) / 1e9:.3f} s old "
                f"> max age {self.max_age_ns / 1e9:.3f} s"
            )
        if reason is not None:
            self.drops[reason_kind(reason)] += 1
            return reason
        self._before[topic] = self.last_stamp.get(topic)
        self.last_stamp[topic] = stamp_ns
        return None

    def reject(self, topic: str) -> None:
        """Undo the last acceptance on ``topic`` (its content turned out malformed, e.g. NaN)."""
        before = self._before.pop(topic, None)
        if before is None:
            self.last_stamp.pop(topic, None)
        else:
            self.last_stamp[topic] = before

    def reset(self) -> None:
        self.last_stamp.clear()


def reason_kind(reason: str) -> str:
    """The short kind of an :class:`InputGate` reason: frame_id, out_of_order, stale, future or other."""
    if "ahead of the clock" in reason:
        return "future"
    if "is negative" in reason:
        return "negative_stamp"
    for kind in ("frame_id", "out of order", "stale"):
        if kind in reason:
            return kind.replace(" ", "_")
    return "other"


class StampSync:
    """Collect one message per topic for each stamp; release complete sets in stamp order.

    ``add(topic, stamp_ns, value)`` returns the list of ``(stamp_ns, {topic: value})`` sets that became
    complete, oldest first. A complete set at stamp ``s`` discards incomplete sets older than ``s`` (they
    can no longer complete in order); :attr:`discarded` counts them. At most ``max_pending`` stamps wait.
    """

    def __init__(self, topics: tuple[str, ...] | list[str], max_pending: int = 500) -> None:
        if not topics:
            raise ConfigError("StampSync needs at least one topic")
        self.topics = tuple(topics)
        self.max_pending = int(max_pending)
        self.pending: dict[int, dict[str, object]] = {}
        self.discarded = 0

    def add(self, topic: str, stamp_ns: int, value: object) -> list[tuple[int, dict[str, object]]]:
        if topic not in self.topics:
            raise ConfigError(f"StampSync: topic {topic!r} is not one of {self.topics}")
        self.pending.setdefault(int(stamp_ns), {})[topic] = value
        ready = []
        for stamp in sorted(self.pending):
            entry = self.pending[stamp]
            if len(entry) == len(self.topics):
                older = [s for s in self.pending if s < stamp]
                for s in older:
                    del self.pending[s]
                self.discarded += len(older)
                ready.append((stamp, self.pending.pop(stamp)))
        while len(self.pending) > self.max_pending:
            del self.pending[min(self.pending)]
            self.discarded += 1
        return ready

    def clear(self) -> None:
        self.pending.clear()


def _steps_per_call(dt: float, control_rate: float) -> Fraction:
    """Plant steps per controller call, ``plant_rate / control_rate`` as an exact fraction (>= 1)."""
    plant_rate = 1.0 / dt
    if not (np.isfinite(control_rate) and 0 < control_rate <= plant_rate * (1 + 1e-12)):
        raise ConfigError(f"control_rate={control_rate!r} Hz must be in (0, {plant_rate:g}] (the plant rate)")
    ratio = (Fraction(plant_rate) / Fraction(control_rate)).limit_denominator(1_000_000)
    return max(ratio, Fraction(1))


def call_steps(steps: int, dt: float, control_rate: float) -> frozenset[int]:
    """Plant steps below ``steps`` at which the controller is called: the first step at or after each
    multiple of ``1 / control_rate`` seconds (20 Hz on 50 Hz: 0, 3, 5, 8, 10, ...), exactly as
    :func:`cert_mppi_ros.plants.simulate.run_closed_loop` calls it (memory grows with ``steps``: for an
    episode's plant; a node tests single stamps with :func:`is_call_step`)."""
    ratio = _steps_per_call(dt, control_rate)
    return frozenset(k for k in range(int(steps)) if _is_call(k, ratio))


def _is_call(k: int, ratio: Fraction) -> bool:
    # k is a call step iff some j has ceil(j r) == k, i.e. an integer j in ((k-1)/r, k/r]
    p, q = ratio.numerator, ratio.denominator
    return (k * q) // p > ((k - 1) * q) // p


def step_index(stamp_ns: int, dt: float) -> int:
    """The plant step nearest to ``stamp_ns`` (integer arithmetic: exact for any stamp magnitude)."""
    dt_ns = int(round(dt * 1e9))
    return (int(stamp_ns) + dt_ns // 2) // dt_ns


def is_call_step(k: int, dt: float, control_rate: float) -> bool:
    """Whether plant step ``k`` is a controller call step (O(1) time and memory for any ``k``)."""
    return _is_call(int(k), _steps_per_call(dt, control_rate))


def calls_between(first: int, last: int, dt: float, control_rate: float) -> int:
    """Number of controller call steps k with ``first < k < last`` (O(1); 0 when ``last <= first + 1``)."""
    if last <= first + 1:
        return 0
    ratio = _steps_per_call(dt, control_rate)
    p, q = ratio.numerator, ratio.denominator
    # call steps k <= n number floor(n q / p) + 1 for n >= 0 (j = 0 .. floor(n / r))
    return max(0, ((last - 1) * q) // p - (first * q) // p)


def is_call_stamp(stamp_ns: int, dt: float, control_rate: float) -> bool:
    """Whether the plant step stamped ``stamp_ns`` (a multiple of ``dt``) is a controller call step."""
    return is_call_step(step_index(stamp_ns, dt), dt, control_rate)
