"""The controller node's nominal controller: :class:`cert_mppi_ros.mppi.MppiController` on a rollout model.

The node's ``model`` parameter names an entry of :data:`cert_mppi_ros.mppi.models.ROLLOUT_MODELS` (the
CLI's ``--model`` and the experiments' methods name the same entries): ``residual`` (ICODE-MPPI, the
default), ``plant`` (the node's vehicle at the measured xi), ``nominal`` (the vehicle at the nominal xi),
``koopman``, ``node``, ``csode``, ``icode``, ``file``; ``model_path`` empty = the shipped default.

A missing or corrupt model file raises :class:`~cert_mppi_ros.core.errors.ArtifactError` at
construction, a model for another vehicle :class:`~cert_mppi_ros.core.errors.ConfigError`; the node then
runs its safe mode and reports ERROR.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.plants.benchmark import get_benchmark
from cert_mppi_ros.plants.scenario import TrackingScenario


def check_command_delay(model: Any, actuation_delay: float, source: str) -> None:
    """Raise :class:`ConfigError` when ``model`` was trained on bags converted with a ``command_delay``
    (its inputs are the commands as they reach the vehicle) and the controller's ``actuation_delay``,
    which plans from the state its command meets, is not that delay."""
    spec = ((getattr(model, "metadata", None) or {}).get("training") or {}).get("data", {}).get("spec") or {}
    delay = float((spec.get("conversion") or {}).get("command_delay") or 0.0)
    if delay > 0.0 and abs(delay - actuation_delay) > 1e-9:
        raise ConfigError(
            f"model {source or 'the shipped model'} was trained with command_delay={delay:g} s (its inputs act "
            f"that long after their stamp): set the controller's actuation_delay:={delay:g} (it is "
            f"{actuation_delay:g})"
        )


def rollout_step(values: dict, integrator: str) -> float:
    """The MPPI rollout step [s] for the node's parameters: ``rollout_dt`` if set; else, in timer mode,
    the command period ``1 / control_rate`` (the vehicle holds a command until the next one, so a rollout
    that changes its control every plant step plans moves the vehicle never makes); else the plant step.
    A discrete-time model (``integrator='discrete'``) is always stepped at the plant step it was
    identified at."""
    plant_step = 1.0 / float(values["plant_rate"])
    if integrator == "discrete":
        if values["rollout_dt"] > 0 and abs(values["rollout_dt"] - plant_step) > 1e-9:
            raise ConfigError(
                f"parameter rollout_dt={values['rollout_dt']!r} s: the discrete-time model "
                f"{values['model']!r} steps at the plant step {plant_step:g} s only"
            )
        return plant_step
    if values["rollout_dt"] > 0:
        return float(values["rollout_dt"])
    if values["mode"] == "timer":
        return 1.0 / float(values["control_rate"])
    return plant_step


class NodeMppi:
    """ICODE-MPPI tracking ``scenario`` for the controller node (a ``Controller``).

    After each :meth:`command`: ``last_flag`` ('' or the MPPI status when it fell back), ``last_rollouts``
    (K, H+1, n) sampled state trajectories, :meth:`optimal_trajectory` (H+1, n), ``cost_variance``,
    ``effective_samples`` and ``temperature``.
    """

    def __init__(self, values: dict, plant: Any, scenario: TrackingScenario) -> None:
        from cert_mppi_ros.mppi import MppiController, default_config, default_cost, scenario_reference
        from cert_mppi_ros.mppi.models import load_rollout_model

        benchmark = values["benchmark"]
        loaded = load_rollout_model(values["model"], benchmark, values["model_path"], plant)
        model, integrator, self.model_hash = loaded.model, loaded.integrator, loaded.sha256
        check_command_delay(model, float(values.get("actuation_delay", 0.0)), values["model_path"])
        dt = rollout_step(values, integrator)
        overrides: dict[str, Any] = dict(
            samples=int(values["samples"]),
            dt=dt,
            horizon=max(1, round(float(values["horizon"]) / dt)) * dt,
            seed=int(values["seed"]),
            keep_samples=min(int(values["rollouts_shown"]), int(values["samples"])),
            threads=int(values["threads"]) if values["threads"] > 0 else None,
            compile=bool(values["compile"]),
            workers=int(values["workers"]),
            prefetch_noise=bool(values.get("prefetch_noise", True)),
            target_ess=float(values.get("target_ess", 0.0)),
            # the vehicle's own limits (the controller's plant; a model for other ones was refused)
            control_low=tuple(float(v) for v in plant.control_low),
            control_high=tuple(float(v) for v in plant.control_high),
        )
        if integrator == "discrete":
            overrides["integrator"] = "discrete"
        accel = get_benchmark(benchmark).accel_control
        if accel is not None:  # a vehicle's safe command brakes (and steers straight)
            safe = [0.0] * plant.control_dim
            safe[accel] = float(values["brake_accel"])
            overrides["safe_command"] = tuple(safe)
        self.config = default_config(benchmark, **overrides)
        self.mppi = MppiController(model, default_cost(benchmark), self.config, scenario_reference(scenario))
        self.last_flag = ""
        self.last_rollouts: np.ndarray | None = None
        self.cost_variance = float("nan")
        self.effective_samples = float("nan")  # 1 / sum w^2 of the last step
        self.temperature = float("nan")  # the weights' lambda_T of the last step
        self.label = f"{values['model']}:{self.model_hash[:12]}" if self.model_hash else values["model"]

    def set_scenario(self, scenario: TrackingScenario) -> None:
        """Track ``scenario`` from now on, keeping the built (and possibly compiled) rollouts."""
        from cert_mppi_ros.mppi import scenario_reference

        self.mppi.reference = scenario_reference(scenario)
        self.mppi.reset()

    def reset(self) -> None:
        self.mppi.reset()

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        command = self.mppi.command(time, state, extrinsic)
        result = self.mppi.last_result
        self.last_flag = "" if result is None or result.ok else result.status
        if result is not None:
            self.cost_variance = result.cost_variance
            self.effective_samples, self.temperature = result.effective_samples, result.temperature
            keep = result.sampled_states.shape[0]
            self.last_rollouts = result.sampled_states.numpy().copy() if keep else None
        return command

    def optimal_trajectory(self) -> np.ndarray | None:
        """The predicted states (H+1, n) under the optimal sequence (one extra rollout; not timed)."""
        if self.mppi.last_result is None or not self.mppi.last_result.ok:
            return None
        return self.mppi.predict().double().numpy()


def build_mppi(values: dict, plant: Any, scenario: TrackingScenario) -> NodeMppi:
    return NodeMppi(values, plant, scenario)
