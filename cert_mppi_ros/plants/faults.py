"""Faults a simulated plant can inject, as data: the simulator node, the offline episodes and the tests
share one definition.

A :class:`PlantFault` acts from simulated time ``start`` [s] on:

* ``reported_extrinsic``: what the plant *reports* as xi (``/plant/extrinsic``), per entry; NaN entries
  report the truth. ``(0.9, nan)`` is a stuck friction estimate: 0.9 is reported while the true mu drops.
* ``true_extrinsic``: what the plant's physics *uses* as xi, per entry (NaN: the scenario's value), e.g.
  ``(0.15, nan)`` (friction below the trained range [0.3, 0.9]) or ``(nan, 10.0)`` (wind beyond 6 m/s).
* ``control_gain`` / ``control_offset``: an actuator fault, per control entry: the plant applies
  ``gain * u + offset`` (then its own limits) instead of the command ``u`` (bicycle: a steering servo with
  gain 0.6, or a 0.05 rad steering offset).

Everything is checked at construction: a wrong length or a non-finite value is a
:class:`~cert_mppi_ros.core.errors.ConfigError` naming the field and value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import ConfigError


def _entries(name: str, values: Sequence[float] | None, size: int, allow_nan: bool) -> np.ndarray | None:
    if values is None or len(values) == 0:
        return None
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.shape != (size,):
        raise ConfigError(f"{name}={list(values)!r} must have {size} entries (or none)")
    bad = ~np.isfinite(array) if not allow_nan else np.isinf(array)
    if bad.any():
        what = "finite numbers" if not allow_nan else "finite numbers or NaN (NaN: unchanged)"
        raise ConfigError(f"{name}={list(values)!r} must be {what}")
    return array


@dataclass(frozen=True)
class PlantFault:
    """A fault of a plant with ``control_dim`` controls and ``extrinsic_dim`` extrinsic inputs (see the
    module docstring). ``PlantFault.none(m, k)`` injects nothing."""

    control_dim: int
    extrinsic_dim: int
    start: float = 0.0
    reported_extrinsic: tuple[float, ...] = ()
    true_extrinsic: tuple[float, ...] = ()
    control_gain: tuple[float, ...] = ()
    control_offset: tuple[float, ...] = ()
    _reported: np.ndarray | None = field(init=False, repr=False, compare=False)
    _true: np.ndarray | None = field(init=False, repr=False, compare=False)
    _gain: np.ndarray | None = field(init=False, repr=False, compare=False)
    _offset: np.ndarray | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.start, int | float) and math.isfinite(self.start) and self.start >= 0):
            raise ConfigError(f"fault start={self.start!r} must be a finite time >= 0 [s]")
        k, m = self.extrinsic_dim, self.control_dim
        object.__setattr__(
            self, "_reported", _entries("reported_extrinsic", self.reported_extrinsic, k, True)
        )
        object.__setattr__(self, "_true", _entries("true_extrinsic", self.true_extrinsic, k, True))
        object.__setattr__(self, "_gain", _entries("control_gain", self.control_gain, m, False))
        object.__setattr__(self, "_offset", _entries("control_offset", self.control_offset, m, False))

    @classmethod
    def none(cls, control_dim: int, extrinsic_dim: int) -> PlantFault:
        return cls(control_dim, extrinsic_dim)

    @property
    def active_fields(self) -> tuple[str, ...]:
        """The names of the fields that inject something (empty for no fault)."""
        names = ("reported_extrinsic", "true_extrinsic", "control_gain", "control_offset")
        arrays = (self._reported, self._true, self._gain, self._offset)
        return tuple(n for n, a in zip(names, arrays, strict=True) if a is not None)

    def describe(self) -> str:
        """One line for logs and diagnostics, e.g. ``"from 5 s: reported_extrinsic=[0.9, nan]"``."""
        if not self.active_fields:
            return "none"
        parts = [f"{n}={np.round(getattr(self, '_' + _SHORT[n]), 4).tolist()}" for n in self.active_fields]
        return f"from {self.start:g} s: " + ", ".join(parts)

    def _on(self, time: float) -> bool:
        return time >= self.start - 1e-9

    @staticmethod
    def _merge(values: np.ndarray, override: np.ndarray | None) -> np.ndarray:
        if override is None:
            return values
        return np.where(np.isnan(override), values, override)

    def true(self, time: float, extrinsic: np.ndarray) -> np.ndarray:
        """The xi (k,) the physics uses at ``time`` given the scenario's ``extrinsic`` (k,)."""
        return self._merge(extrinsic, self._true) if self._on(time) else extrinsic

    def reported(self, time: float, true_extrinsic: np.ndarray) -> np.ndarray:
        """The xi (k,) the plant publishes at ``time`` given the true one (k,)."""
        return self._merge(true_extrinsic, self._reported) if self._on(time) else true_extrinsic

    def actuate(self, time: float, control: np.ndarray) -> np.ndarray:
        """The control (m,) the actuators deliver at ``time`` for the command ``control`` (m,), before the
        plant's own limits."""
        if not self._on(time):
            return control
        gain, offset = self._gain, self._offset
        out = control if gain is None else gain * control
        return out if offset is None else out + offset


_SHORT = {
    "reported_extrinsic": "reported",
    "true_extrinsic": "true",
    "control_gain": "gain",
    "control_offset": "offset",
}
