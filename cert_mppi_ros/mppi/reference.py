"""Horizon references for :meth:`~cert_mppi_ros.mppi.optimizer.MppiController.command`.

A provider maps ``(time [s], state (n,), times (H+1,))`` to reference states (H+1, n) at ``times``.

* :class:`PathReference` (bicycle): project the vehicle onto the path (arc length ``s_0``) and run ahead
  along it at the reference speed: ``r_k = [x(s_k), y(s_k), heading(s_k), v_ref]`` with
  ``s_k = s_0 + v_ref (t_k - t)``. Path following, not a moving target: a vehicle that falls behind is not
  pulled to catch up, only to hold ``v_ref``. Points beyond the end of the path stay at its end.
* :class:`TimedReference` (Duffing, or any time-parameterized reference): ``scenario.reference(times)``.
"""

from __future__ import annotations

import numpy as np

from ..core.arrays import check_positive
from ..core.errors import ConfigError
from ..core.paths import ReferencePath
from ..plants import get_benchmark
from ..plants.scenario import TrackingScenario


class PathReference:
    """Path-following reference for the bicycle state ``[p_x, p_y, psi, v]`` (see the module docstring)."""

    def __init__(self, path: ReferencePath, speed: float) -> None:
        self.path = path
        self.speed = check_positive("speed", speed)

    def __call__(self, time: float, state: np.ndarray, times: np.ndarray) -> np.ndarray:
        s0, _ = self.path.project(np.asarray(state, dtype=float)[None, :2])
        arc = s0[0] + self.speed * (np.asarray(times, dtype=float) - float(time))
        pose = self.path.sample(arc)
        return np.concatenate([pose, np.full((len(arc), 1), self.speed)], -1)


class TimedReference:
    """``scenario.reference(times)``: the reference as a function of time only."""

    def __init__(self, scenario: TrackingScenario) -> None:
        self.scenario = scenario

    def __call__(self, time: float, state: np.ndarray, times: np.ndarray) -> np.ndarray:
        del time, state
        return self.scenario.reference(np.asarray(times, dtype=float))


def scenario_reference(scenario: TrackingScenario) -> PathReference | TimedReference:
    """The reference provider of ``scenario``: path following for a benchmark that tracks a path (the
    bicycle), timed for the others (Duffing)."""
    if get_benchmark(scenario.benchmark).tracks_path:
        if scenario.path is None:
            raise ConfigError(f"{scenario.benchmark} scenario has no path")
        return PathReference(scenario.path, scenario.speed)
    return TimedReference(scenario)
