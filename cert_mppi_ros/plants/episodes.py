"""The randomized closed-loop episodes of the experiments (Table I, Fig. 3), one function per benchmark,
looked up through its :class:`~cert_mppi_ros.plants.benchmark.Benchmark` record (``episode``).

An episode function takes the episode's generator (``numpy.random.default_rng([seed, 17])``), its seed
(for the name) and the task's parameters (``duration`` [s]; Duffing: ``amplitude``) and returns a
:class:`~cert_mppi_ros.plants.scenario.TrackingScenario`. (The scenario module builds on the benchmark
registry, so it is imported on call.)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .scenario import TrackingScenario


def double_lane_change_episode(
    rng: np.random.Generator, seed: int, params: Mapping[str, Any]
) -> TrackingScenario:
    """Friction ``mu`` U(0.8, 0.9) dropping at t = 5 s to U(0.3, 0.4), lateral wind U(0, 6) m/s, initial
    lateral offset U(-0.2, 0.2) m; the double lane change at 10 m/s (12 s unless ``duration``)."""
    from .scenario import TrackingScenario, double_lane_change_scenario

    mu_before, mu_after = rng.uniform(0.8, 0.9), rng.uniform(0.3, 0.4)
    wind = rng.uniform(0.0, 6.0)
    offset = rng.uniform(-0.2, 0.2)
    base = double_lane_change_scenario(
        mu_before=mu_before, mu_after=mu_after, wind=wind, duration=float(params.get("duration", 12.0))
    )
    return TrackingScenario(
        benchmark="bicycle",
        duration=base.duration,
        extrinsic=base.extrinsic,
        initial_state=base.initial_state + np.array([0.0, offset, 0.0, 0.0]),
        path=base.path,
        speed=base.speed,
        name=f"double_lane_change_seed{seed}",
    )


def duffing_episode(rng: np.random.Generator, seed: int, params: Mapping[str, Any]) -> TrackingScenario:
    """Forcing ``a_w`` U(0, 1) unless ``amplitude`` is given, initial ``q`` U(-0.5, 0.5); reference
    ``sin(0.5 t)`` (15 s unless ``duration``)."""
    from .scenario import Schedule, TrackingScenario, duffing_scenario

    amplitude = float(params["amplitude"]) if "amplitude" in params else float(rng.uniform(0.0, 1.0))
    q0 = rng.uniform(-0.5, 0.5)
    base = duffing_scenario(amplitude_w=amplitude, duration=float(params.get("duration", 15.0)))
    return TrackingScenario(
        benchmark="duffing",
        duration=base.duration,
        extrinsic=Schedule.constant([amplitude]),
        initial_state=np.array([q0, 0.0]),
        name=f"duffing_seed{seed}",
    )
