"""Scenarios: piecewise-constant extrinsic-input schedules, reference signals and the default episodes.

A scenario is data (frozen dataclasses), so an episode is a pure function of (scenario, controller, seed).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.arrays import check_positive
from ..core.errors import ConfigError
from ..core.paths import ReferencePath, double_lane_change, load_waypoints_csv
from . import get_benchmark, make_plant

DT = 0.02  # 50 Hz, the paper's sample rate


@dataclass(frozen=True)
class Schedule:
    """A piecewise-constant signal: ``values[i]`` (k,) holds from ``times[i]`` [s] until ``times[i+1]``.

    ``times`` is (K,) strictly increasing with ``times[0] == 0``; ``values`` is (K, k).
    """

    times: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=float).reshape(-1)
        values = np.asarray(self.values, dtype=float)
        if values.ndim == 1:
            values = values[:, None]
        if len(times) == 0 or times[0] != 0.0 or np.any(np.diff(times) <= 0):
            raise ConfigError(f"schedule times={times.tolist()} must start at 0 and increase strictly")
        if values.shape[0] != len(times):
            raise ConfigError(f"schedule values: expected {len(times)} rows, got shape {values.shape}")
        if not np.isfinite(values).all():
            raise ConfigError(f"schedule values hold a non-finite entry: {values.tolist()}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "values", values)

    @classmethod
    def constant(cls, value: list[float] | np.ndarray) -> Schedule:
        return cls(np.zeros(1), np.asarray(value, dtype=float)[None])

    @classmethod
    def parse(cls, text: str, width: int) -> Schedule:
        """Parse ``"t0:v0[,v0'...];t1:v1..."``, e.g. ``"0:0.9,2;5:0.3,2"`` for friction and wind."""
        times, values = [], []
        for part in filter(None, (p.strip() for p in text.split(";"))):
            if ":" not in part:
                raise ConfigError(f"schedule entry {part!r} must look like 'time:value[,value...]'")
            t_text, v_text = part.split(":", 1)
            try:
                times.append(float(t_text))
                row = [float(v) for v in v_text.split(",")]
            except ValueError:
                raise ConfigError(f"schedule entry {part!r} holds a non-number") from None
            if len(row) != width:
                raise ConfigError(f"schedule entry {part!r}: expected {width} values, got {len(row)}")
            values.append(row)
        if not times:
            raise ConfigError(f"schedule {text!r} is empty")
        return cls(np.array(times), np.array(values))

    def at(self, time: np.ndarray | float) -> np.ndarray:
        """Values at time(s) ``time`` [s], shape (..., k)."""
        idx = np.searchsorted(self.times, np.asarray(time, dtype=float), side="right") - 1
        return self.values[np.clip(idx, 0, len(self.times) - 1)]


@dataclass(frozen=True)
class TrackingScenario:
    """One closed-loop episode.

    For the bicycle the reference is ``path`` travelled at ``speed`` [m/s]; for the Duffing oscillator it
    is ``q_ref(t) = ref_amplitude sin(ref_omega t)``. ``extrinsic`` schedules xi; ``initial_state`` is (n,).
    """

    benchmark: str
    duration: float
    extrinsic: Schedule
    initial_state: np.ndarray
    path: ReferencePath | None = None
    speed: float = 10.0
    ref_amplitude: float = 1.0
    ref_omega: float = 0.5
    dt: float = DT
    name: str = field(default="custom")

    def __post_init__(self) -> None:
        plant = make_plant(self.benchmark)
        check_positive("duration", self.duration)
        check_positive("dt", self.dt)
        x0 = np.asarray(self.initial_state, dtype=float).reshape(-1)
        if x0.shape != (plant.state_dim,) or not np.isfinite(x0).all():
            raise ConfigError(f"initial_state={x0.tolist()} must be {plant.state_dim} finite numbers")
        object.__setattr__(self, "initial_state", x0)
        if self.extrinsic.values.shape[1] != plant.extrinsic_dim:
            raise ConfigError(
                f"extrinsic schedule width {self.extrinsic.values.shape[1]} != {plant.extrinsic_dim} "
                f"({', '.join(plant.extrinsic_names)})"
            )
        low, high = plant.extrinsic_low, plant.extrinsic_high
        bad = (self.extrinsic.values < low - 1e-12) | (self.extrinsic.values > high + 1e-12)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise ConfigError(
                f"{plant.extrinsic_names[col]}={float(self.extrinsic.values[row, col])!r} at t={float(self.extrinsic.times[row])} "
                f"is outside [{low[col]}, {high[col]}]"
            )
        if get_benchmark(self.benchmark).tracks_path:
            if self.path is None:
                raise ConfigError(f"{self.benchmark} scenario needs a path")
            check_positive("speed", self.speed)

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def reference(self, times: np.ndarray) -> np.ndarray:
        """Reference states at ``times`` [s], shape (len(times), n).

        Bicycle: ``[x, y, heading, speed]`` of the point ``speed * t`` metres along the path; Duffing:
        ``[q_ref, dq_ref/dt]``.
        """
        times = np.asarray(times, dtype=float)
        if self.path is not None:  # a path-tracking vehicle (checked at construction)
            pose = self.path.sample(self.speed * times)
            return np.concatenate([pose, np.full(times.shape + (1,), self.speed)], -1)
        q = self.ref_amplitude * np.sin(self.ref_omega * times)
        dq = self.ref_amplitude * self.ref_omega * np.cos(self.ref_omega * times)
        return np.stack([q, dq], -1)


def double_lane_change_scenario(
    speed: float = 10.0,
    mu_before: float = 0.9,
    mu_after: float = 0.3,
    drop_time: float = 5.0,
    wind: float = 3.0,
    duration: float = 12.0,
) -> TrackingScenario:
    """Benchmark 1's default episode: double lane change at ``speed``, friction ``mu_before`` stepping to
    ``mu_after`` at ``drop_time`` seconds, and a constant lateral wind of ``wind`` m/s."""
    extrinsic = Schedule(np.array([0.0, drop_time]), np.array([[mu_before, wind], [mu_after, wind]]))
    path = double_lane_change(length=speed * duration + 20.0)
    return TrackingScenario(
        benchmark="bicycle",
        duration=duration,
        extrinsic=extrinsic,
        initial_state=np.array([0.0, 0.0, 0.0, speed]),
        path=path,
        speed=speed,
        name="double_lane_change",
    )


def duffing_scenario(amplitude_w: float = 0.5, duration: float = 15.0) -> TrackingScenario:
    """Benchmark 2's default episode: track ``q_ref = sin(0.5 t)`` under ``w = a_w cos(1.2 t)``."""
    return TrackingScenario(
        benchmark="duffing",
        duration=duration,
        extrinsic=Schedule.constant([amplitude_w]),
        initial_state=np.array([0.5, 0.0]),
        name="duffing_harmonic",
    )


DEFAULT_SCENARIOS: dict[str, Callable[[], TrackingScenario]] = {
    "bicycle": double_lane_change_scenario,
    "duffing": duffing_scenario,
}


def default_scenario(benchmark: str) -> TrackingScenario:
    """The benchmark's default episode (:data:`DEFAULT_SCENARIOS`); ConfigError naming an unknown one."""
    get_benchmark(benchmark)  # raises the standard unknown-benchmark error
    return DEFAULT_SCENARIOS[benchmark]()


def scenario_from_parameters(values: dict) -> TrackingScenario:
    """The episode a plant's parameters describe (the ``plant`` node's: benchmark, speed, mu_before,
    mu_after, drop_time, wind, duration, waypoints_csv, extrinsic_schedule, initial_state, amplitude_w):
    the default episodes of this module with those settings."""
    benchmark = values["benchmark"]
    vehicle = get_benchmark(benchmark).tracks_path
    if vehicle:
        base = double_lane_change_scenario(
            speed=values["speed"],
            mu_before=values["mu_before"],
            mu_after=values["mu_after"],
            drop_time=values["drop_time"],
            wind=values["wind"],
            duration=values["duration"],
        )
        path = base.path
        if values["waypoints_csv"]:
            path = load_waypoints_csv(Path(values["waypoints_csv"]))
    else:
        base = duffing_scenario(amplitude_w=values["amplitude_w"], duration=values["duration"])
        path = None
    width = base.extrinsic.values.shape[1]
    extrinsic = (
        Schedule.parse(values["extrinsic_schedule"], width)
        if values["extrinsic_schedule"]
        else base.extrinsic
    )
    initial = (
        np.asarray(values["initial_state"], dtype=float) if values["initial_state"] else base.initial_state
    )
    if vehicle and values["waypoints_csv"] and not values["initial_state"]:
        assert path is not None
        initial = np.array([path.x[0], path.y[0], path.heading[0], values["speed"]])
    return TrackingScenario(
        benchmark=benchmark,
        duration=values["duration"],
        extrinsic=extrinsic,
        initial_state=initial,
        path=path,
        speed=values["speed"] if vehicle else base.speed,
        ref_amplitude=base.ref_amplitude,
        ref_omega=base.ref_omega,
        name=base.name,
    )
