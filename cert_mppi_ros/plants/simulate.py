"""Batched open-loop simulation and the lockstep closed loop every tracking run uses."""

from __future__ import annotations

import time as wallclock
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..core.arrays import check_finite, check_shape
from ..core.dynamics import rk4_rollout, rk4_step
from ..core.errors import ConfigError
from . import Plant, make_plant
from .faults import PlantFault
from .scenario import TrackingScenario


def simulate_batch(
    plant: Plant,
    initial_state: np.ndarray,
    controls: np.ndarray,
    extrinsic: np.ndarray,
    dt: float,
    t0: float = 0.0,
) -> np.ndarray:
    """Integrate ``B`` trajectories at once with RK4 (zero-order hold on control and xi).

    Parameters
    ----------
    initial_state : (B, n) ; controls : (B, T, m) ; extrinsic : (B, T, k) ; dt : step [s] ; t0 : start [s]

    Returns
    -------
    (B, T + 1, n) states, ``states[:, 0] == initial_state``.
    """
    initial_state = check_finite("initial_state", np.asarray(initial_state, dtype=float))
    batch = initial_state.shape[0]
    check_shape("initial_state", initial_state, (batch, plant.state_dim))
    steps = controls.shape[1]
    check_shape("controls", controls, (batch, steps, plant.control_dim))
    check_shape("extrinsic", extrinsic, (batch, steps, plant.extrinsic_dim))
    check_finite("controls", controls)
    check_finite("extrinsic", extrinsic)
    return rk4_rollout(plant, t0, initial_state, controls, extrinsic, dt)


class Controller(Protocol):
    """What the closed loop asks of a controller (MPPI, pure pursuit, ...)."""

    def reset(self) -> None: ...

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        """Control (m,) to hold from ``time`` [s], given the state (n,) and the measured xi (k,)."""
        ...


@dataclass(frozen=True)
class EpisodeResult:
    """A closed-loop run: ``times`` (T+1,), ``states`` (T+1, n), ``controls`` (T, m), ``extrinsic`` (T, k),
    ``reference`` (T+1, n), ``compute_ms`` per controller call (C,)."""

    times: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    extrinsic: np.ndarray
    reference: np.ndarray
    compute_ms: np.ndarray


def run_closed_loop(
    plant: Plant, scenario: TrackingScenario, controller: Controller, control_rate: float = 20.0
) -> EpisodeResult:
    """Lockstep closed loop: the plant advances at ``1/scenario.dt`` Hz; the controller is called at the
    first plant step at or after each multiple of ``1/control_rate`` seconds (20 Hz on a 50 Hz plant: steps
    0, 3, 5, 8, 10, ...) and its command is held in between. Deterministic: no wall clock enters."""
    plant_rate = 1.0 / scenario.dt
    if not (np.isfinite(control_rate) and 0 < control_rate <= plant_rate):
        raise ConfigError(f"control_rate={control_rate!r} Hz must be in (0, {plant_rate:g}] (the plant rate)")
    steps = scenario.steps
    call_steps = set(
        np.unique(np.ceil(np.arange(0.0, scenario.duration, 1.0 / control_rate) * plant_rate - 1e-9))
        .astype(int)
        .tolist()
    )
    times = np.arange(steps + 1) * scenario.dt
    states = np.empty((steps + 1, plant.state_dim))
    states[0] = scenario.initial_state
    controls = np.empty((steps, plant.control_dim))
    extrinsic = scenario.extrinsic.at(times[:-1])
    compute_ms = []
    controller.reset()
    command = np.zeros(plant.control_dim)
    for k in range(steps):
        if k in call_steps:
            start = wallclock.perf_counter()
            command = np.asarray(controller.command(float(times[k]), states[k].copy(), extrinsic[k].copy()))
            compute_ms.append((wallclock.perf_counter() - start) * 1e3)
        controls[k] = plant.clip_control(command)
        states[k + 1] = rk4_step(
            plant, times[k], states[k][None], controls[k][None], extrinsic[k][None], scenario.dt
        )[0]
    return EpisodeResult(
        times, states, controls, extrinsic, scenario.reference(times), np.asarray(compute_ms)
    )


class PlantSimulation:
    """The plant side of the closed loop, without ROS: state, step, noisy measurement.

    ``step(control)`` applies the (clipped) control over one ``dt`` with RK4 and zero-order hold on
    control and xi, like :func:`~cert_mppi_ros.plants.simulate.run_closed_loop`. ``plant_parameters``: the
    simulated vehicle's (:func:`~cert_mppi_ros.plants.make_plant`), None for the benchmark's default.
    ``fault`` (:class:`~cert_mppi_ros.plants.faults.PlantFault`): what it injects; ``extrinsic`` is then
    the xi its physics uses, ``reported_extrinsic`` the one it publishes, ``applied`` what its actuators
    delivered (after the fault and the limits).
    """

    def __init__(
        self,
        scenario: TrackingScenario,
        dt: float,
        noise_std: np.ndarray,
        seed: int,
        plant_parameters: Mapping[str, float] | None = None,
        fault: PlantFault | None = None,
    ) -> None:
        self.plant = make_plant(scenario.benchmark, plant_parameters)
        self.fault = fault or PlantFault.none(self.plant.control_dim, self.plant.extrinsic_dim)
        if (self.fault.control_dim, self.fault.extrinsic_dim) != (
            self.plant.control_dim,
            self.plant.extrinsic_dim,
        ):
            raise ConfigError(
                f"fault is for {self.fault.control_dim} controls and {self.fault.extrinsic_dim} extrinsic "
                f"inputs; the {scenario.benchmark} plant has {self.plant.control_dim} and "
                f"{self.plant.extrinsic_dim}"
            )
        self.scenario = scenario
        self.dt = float(dt)
        self.noise_std = np.asarray(noise_std, dtype=float)
        if self.noise_std.shape != (self.plant.state_dim,) or np.any(self.noise_std < 0):
            raise ConfigError(
                f"noise_std={self.noise_std.tolist()} must be {self.plant.state_dim} numbers >= 0 "
                f"({', '.join(self.plant.state_names)})"
            )
        self.rng = np.random.default_rng(seed)
        self.steps = int(round(scenario.duration / self.dt))
        self.k = 0
        self.state = scenario.initial_state.copy()
        self.applied = np.zeros(self.plant.control_dim)

    @property
    def time(self) -> float:
        return self.k * self.dt

    @property
    def extrinsic(self) -> np.ndarray:
        """The xi (k,) the physics uses over the current step."""
        return self.fault.true(self.time, self.scenario.extrinsic.at(self.time))

    @property
    def reported_extrinsic(self) -> np.ndarray:
        """The xi (k,) the plant reports for the current step (the truth unless a fault says otherwise)."""
        return self.fault.reported(self.time, self.extrinsic)

    def measure(self) -> np.ndarray:
        return self.state + self.noise_std * self.rng.standard_normal(self.state.shape)

    def step(self, control: np.ndarray) -> None:
        command = np.asarray(control, dtype=float).reshape(-1)
        control = self.plant.clip_control(self.fault.actuate(self.time, command))
        self.state = rk4_step(
            self.plant, self.time, self.state[None], control[None], self.extrinsic[None], self.dt
        )[0]
        self.applied = control
        self.k += 1
