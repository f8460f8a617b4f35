"""Exciting inputs for the training datasets, one function per plant, looked up through its
:class:`~cert_mppi_ros.plants.benchmark.Benchmark` record (``excitation``).

An excitation takes the plant, the shard's generator (already past the extrinsic schedules it drew) and
the extrinsic schedules (S, T, k), and returns the simulated states (S, T+1, n) and the controls (S, T, m)
in float64; the draws are in a fixed order so a seed gives bit-identical shards.
"""

from __future__ import annotations

import numpy as np

from ..core.dynamics import rk4_rollout, rk4_step
from .bicycle import KinematicBicycle
from .duffing import Duffing


def piecewise_constant(
    rng: np.random.Generator,
    batch: int,
    steps: int,
    mean_hold_steps: float,
    low: np.ndarray,
    high: np.ndarray,
) -> np.ndarray:
    """Random piecewise-constant signals (batch, steps, len(low)), holds geometric with the given mean."""
    width = len(low)
    switch = rng.random((batch, steps, width)) < 1.0 / max(mean_hold_steps, 1.0)
    switch[:, 0] = True
    index = np.cumsum(switch, axis=1) - 1
    values = rng.uniform(low, high, size=(batch, steps, width))
    return np.take_along_axis(values, index, axis=1)


def bicycle_excitation(
    plant: KinematicBicycle, rng: np.random.Generator, extrinsic: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Initial poses U(-5, 5) m x U(-5, 5) m x U(-pi, pi), speeds U(2, 14) m/s. Steering: piecewise-constant
    levels in +-0.45 rad (mean hold 0.6 s) through a 0.15 s first-order lag; acceleration: a speed loop
    (gain 1 /s) towards piecewise-constant target speeds U(2, 15) m/s (mean hold 4 s), plus a +-1.5 m/s^2
    dither (mean hold 0.5 s); both clipped to the plant's limits."""
    size, steps = extrinsic.shape[:2]
    states = np.empty((size, steps + 1, plant.state_dim))
    controls = np.empty((size, steps, plant.control_dim))
    states[:, 0] = np.stack(
        [
            rng.uniform(-5, 5, size),
            rng.uniform(-5, 5, size),
            rng.uniform(-np.pi, np.pi, size),
            rng.uniform(2.0, 14.0, size),
        ],
        -1,
    )
    steer_levels = piecewise_constant(rng, size, steps, 0.6 / dt, np.array([-0.45]), np.array([0.45]))[..., 0]
    target_speed = piecewise_constant(rng, size, steps, 4.0 / dt, np.array([2.0]), np.array([15.0]))[..., 0]
    dither = piecewise_constant(rng, size, steps, 0.5 / dt, np.array([-1.5]), np.array([1.5]))[..., 0]
    steer = np.zeros(size)
    alpha = dt / 0.15
    for k in range(steps):
        steer += alpha * (steer_levels[:, k] - steer)
        accel = 1.0 * (target_speed[:, k] - states[:, k, 3]) + dither[:, k]
        controls[:, k] = plant.clip_control(np.stack([steer, accel], -1))
        states[:, k + 1] = rk4_step(plant, k * dt, states[:, k], controls[:, k], extrinsic[:, k], dt)
    return states, controls


def duffing_excitation(
    plant: Duffing, rng: np.random.Generator, extrinsic: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Initial states U(-2, 2)^2; piecewise-constant controls in +-0.7 of the control limit (mean hold 1 s),
    with 15 % of the trajectories unforced (u = 0)."""
    size, steps = extrinsic.shape[:2]
    states = np.empty((size, steps + 1, plant.state_dim))
    controls = np.empty((size, steps, plant.control_dim))
    states[:, 0] = rng.uniform(-2.0, 2.0, size=(size, 2))
    limit = plant.params.control_limit
    levels = piecewise_constant(rng, size, steps, 1.0 / dt, np.array([-0.7 * limit]), np.array([0.7 * limit]))
    off = rng.random((size, 1)) < 0.15  # some unforced trajectories
    controls[:] = np.where(off[..., None], 0.0, levels)
    states[:] = rk4_rollout(plant, 0.0, states[:, 0], controls, extrinsic, dt)
    return states, controls
