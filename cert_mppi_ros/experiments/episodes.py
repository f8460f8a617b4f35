"""One seeded closed-loop episode per :class:`~.runner.EpisodeTask`, as a pure function of the task.

``task.params`` (all JSON): ``benchmark``; ``samples`` (M) and ``horizon`` (T [s]) of MPPI; ``duration``
[s]; for Duffing ``amplitude`` (a_w, or omitted to draw it); ``models`` (a models directory, default the
shipped models); ``target_ess`` (MPPI's effective-sample target, 0: the fixed temperature); ``trace`` (bool: also save the time series
under ``trace_dir``). The episode's randomization (the benchmark record's ``episode``,
:mod:`cert_mppi_ros.plants.episodes`) is drawn from ``numpy.random.default_rng([seed, 17])``:

* bicycle: friction ``mu`` U(0.8, 0.9) dropping at t = 5 s to U(0.3, 0.4), lateral wind U(0, 6) m/s,
  initial lateral offset U(-0.2, 0.2) m; the double lane change at 10 m/s;
* Duffing: ``a_w`` U(0, 1) unless given, initial ``q`` U(-0.5, 0.5); reference ``sin(0.5 t)``.

The MPPI sampling seed is the episode seed, so methods see the same noise stream. Each process builds (and
with ``compile`` compiles) one controller per benchmark, method and MPPI budget and reuses it for its later
episodes through :meth:`~cert_mppi_ros.mppi.MppiController.reseed` and a new reference, which leaves the
episode a pure function of its task (tested against a freshly built controller).
"""

from __future__ import annotations

import time as wallclock
from pathlib import Path
from typing import Any

import numpy as np

from ..plants.benchmark import DEFAULT_HORIZON, DEFAULT_SAMPLES, get_benchmark
from ..plants.scenario import TrackingScenario
from .methods import certificate_status, get_method, load_method_model, models_dir_of
from .runner import EpisodeTask


def episode_scenario(benchmark: str, seed: int, params: dict[str, Any]) -> TrackingScenario:
    """The randomized scenario of episode ``seed``: the benchmark record's ``episode`` (see the module
    docstring) drawn from ``numpy.random.default_rng([seed, 17])``."""
    episode = get_benchmark(benchmark).require("episode")
    return episode(np.random.default_rng([seed, 17]), seed, params)


_CONTROLLERS: dict[tuple[Any, ...], Any] = {}  # this process's built controllers (see the module docstring)


def controller_for(task: EpisodeTask) -> Any:
    """The controller of ``task``'s benchmark, method and MPPI budget, reseeded with the task's seed."""
    from ..mppi import MppiController, default_config, default_cost

    params = task.params
    benchmark = params["benchmark"]
    samples, horizon = (
        int(params.get("samples", DEFAULT_SAMPLES)),
        float(params.get("horizon", DEFAULT_HORIZON)),
    )
    compiled = bool(params.get("compile", False))
    target_ess = float(params.get("target_ess", 0.0))  # 0: the fixed temperature
    models_dir = models_dir_of(params)
    key = (benchmark, task.method, samples, horizon, compiled, str(models_dir), target_ess)
    if key not in _CONTROLLERS:
        model = load_method_model(benchmark, get_method(benchmark, task.method), models_dir)
        config = default_config(
            benchmark,
            samples=samples,
            horizon=horizon,
            seed=int(task.seed),
            compile=compiled,
            threads=1,
            target_ess=target_ess,
        )
        _CONTROLLERS[key] = MppiController(model, default_cost(benchmark), config)
    controller = _CONTROLLERS[key]
    controller.reseed(int(task.seed))
    return controller


def run_episode(task: EpisodeTask) -> dict[str, Any]:
    """Run ``task`` and return its metrics (flat dict of numbers and short strings)."""
    import torch

    from ..mppi import scenario_reference
    from ..mppi.metrics import StepRecorder, tracking_metrics
    from ..plants import make_plant
    from ..plants.simulate import run_closed_loop

    params = task.params
    benchmark = params["benchmark"]
    method = get_method(benchmark, task.method)
    scenario = episode_scenario(benchmark, task.seed, params)
    plant = make_plant(benchmark)
    controller = controller_for(task)
    controller.reference = scenario_reference(scenario)
    recorder = StepRecorder(controller)
    start = wallclock.perf_counter()
    with torch.inference_mode():
        result = run_closed_loop(plant, scenario, recorder, control_rate=float(params.get("rate", 20.0)))
    metrics = tracking_metrics(scenario, result)
    metrics["wall_s"] = wallclock.perf_counter() - start
    metrics |= recorder.summary()
    metrics["diverged"] = bool(not np.isfinite(result.states).all() or np.abs(result.states).max() > 1e6)
    metrics |= {
        f"cert_{k}": v for k, v in certificate_status(benchmark, method, models_dir_of(params)).items()
    }
    metrics["extrinsic_final"] = ";".join(f"{v:.3f}" for v in scenario.extrinsic.values[-1])
    if params.get("trace"):
        trace_dir = Path(params["trace_dir"])
        trace_dir.mkdir(parents=True, exist_ok=True)
        extra: dict[str, np.ndarray] = {}
        if scenario.path is not None:  # a path-tracking vehicle
            from ..mppi.metrics import lateral_deviation

            extra["lateral"] = lateral_deviation(scenario, result)
        np.savez(
            trace_dir / f"{task.experiment}_{task.method}_{benchmark}_seed{task.seed}.npz",
            times=result.times,
            states=result.states,
            controls=result.controls,
            reference=result.reference,
            # numpy's stub lets mypy match **extra against savez's allow_pickle: bool (no key is named so)
            **extra,  # type: ignore[arg-type]
        )
    return metrics
