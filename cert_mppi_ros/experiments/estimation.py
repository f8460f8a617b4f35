"""Fig. 3 as the paper defines it: the RMSE of each method's prediction of q against the forcing amplitude.

The paper's Fig. 3 is a *state estimation* error over 500 held-out Duffing trajectories of 15 s, not a
closed-loop tracking error. Each method's estimate here is what its MPPI rollout model predicts: from the
measured state at t = 0, T, 2T, ... (T = the MPPI horizon, 2 s) the model is rolled out open loop over the
next T seconds with the trajectory's recorded inputs and the known extrinsic input xi = a_w (the forcing
w = a_w cos(1.2 t) at the true time), at the data rate; the RMSE of q over every predicted sample of a
trajectory is that trajectory's error. Continuous-time models are integrated with ``integrator``: ``rk4``
(the rule they were trained with: the error of the model) or ``euler`` (what MPPI rolls out,
:func:`~..mppi.default_config`: the model's error plus the discretization's); discrete-time models (Koopman)
step themselves either way. The held-out
trajectories are ``cert-mppi dataset --benchmark duffing --seed 1 --amplitude-range a_w a_w`` (exciting
piecewise-constant forces, initial states in [-2, 2]^2), simulated in memory.
"""

from __future__ import annotations

import time as wallclock
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import ConfigError
from ..core.files import SHIPPED_MODELS_DIR
from ..data.dataset import DatasetSpec, simulate_trajectories
from .methods import certificate_status, get_method, load_method_model, models_dir_of
from .runner import EpisodeTask


def prediction_rmse(
    benchmark: str,
    method: str,
    amplitude: float,
    trajectories: int,
    duration: float = 15.0,
    window: float = 2.0,
    seed: int = 1,
    models_dir: Path = SHIPPED_MODELS_DIR,
    integrator: str = "rk4",
) -> np.ndarray:
    """Per held-out trajectory, the RMSE of ``method``'s prediction of state 0 (Duffing: q [m]) over
    windows of ``window`` seconds restarted from the measured state (see the module docstring).

    Returns an array (trajectories,); a model whose prediction leaves the finite numbers gives ``inf``.
    """
    import torch

    from ..mppi.predictors import make_predictor, rollout

    if benchmark != "duffing":
        raise ConfigError(f"benchmark={benchmark!r}: the estimation sweep is defined for 'duffing'")
    spec = DatasetSpec(
        benchmark=benchmark,
        trajectories=int(trajectories),
        duration=float(duration),
        seed=int(seed),
        amplitude_range=(float(amplitude), float(amplitude)),
    )
    data = simulate_trajectories(spec)
    steps = int(round(window / spec.dt))
    if not 1 <= steps <= spec.steps:
        raise ConfigError(f"window={window!r} s must be between one step and duration={duration!r} s")
    model = load_method_model(benchmark, get_method(benchmark, method), models_dir)
    predictor = make_predictor(model, spec.dt, integrator)
    states = torch.as_tensor(data.states)
    controls = torch.as_tensor(data.controls)
    extrinsic = torch.as_tensor(data.extrinsic)
    squared = torch.zeros(states.shape[0], dtype=torch.float64)
    count = 0
    with torch.inference_mode():
        for start in range(0, spec.steps - steps + 1, steps):
            span = slice(start, start + steps)
            predicted = rollout(
                predictor, start * spec.dt, states[:, start], controls[:, span], extrinsic[:, span]
            )
            error = predicted[:, 1:, 0].double() - states[:, start + 1 : start + steps + 1, 0].double()
            squared += torch.nan_to_num(error.square(), nan=np.inf).sum(dim=1)
            count += steps
    return torch.sqrt(squared / count).numpy()


def run_estimation(task: EpisodeTask) -> dict[str, Any]:
    """The estimation task of one method and amplitude (``params``: ``benchmark``, ``amplitude``,
    ``trajectories``, ``duration``, ``window``, ``integrator``, optional ``models``): summary of
    :func:`prediction_rmse`."""
    params = task.params
    models_dir = models_dir_of(params)
    start = wallclock.perf_counter()
    errors = prediction_rmse(
        params["benchmark"],
        task.method,
        float(params["amplitude"]),
        int(params["trajectories"]),
        float(params.get("duration", 15.0)),
        float(params.get("window", 2.0)),
        int(task.seed),
        models_dir,
        str(params.get("integrator", "rk4")),
    )
    finite = errors[np.isfinite(errors)]
    metrics: dict[str, Any] = {
        "estimation_rmse_mean": float(finite.mean()) if finite.size else float("nan"),
        "estimation_rmse_std": float(finite.std(ddof=1)) if finite.size > 1 else 0.0,
        "estimation_rmse_median": float(np.median(finite)) if finite.size else float("nan"),
        "trajectories": int(errors.size),
        "diverged": int(errors.size - finite.size),
        "wall_s": wallclock.perf_counter() - start,
    }
    method = get_method(params["benchmark"], task.method)
    return metrics | {
        f"cert_{k}": v for k, v in certificate_status(params["benchmark"], method, models_dir).items()
    }


def filter_errors(
    filters: dict[str, Any], scenario: Any, noise_std: np.ndarray, seed: int, dt: float = 0.02
) -> dict[str, np.ndarray]:
    """Each filter's estimation error (T, n) along one episode of ``scenario``: pure pursuit on the true
    state (the same trajectory for every filter), measurements ``x + noise_std * N(0, 1)`` drawn from
    ``seed``; each filter (``reset``/``predict(u, w)``/``update(y)``, e.g. the lifted or the state Kalman
    filter) is reset at the first measurement, then predicts with the applied command and the model's
    ``w(t, xi)`` and updates with the next measurement."""
    from ..control.baseline import PurePursuit
    from ..plants import KinematicBicycle
    from ..plants.simulate import PlantSimulation

    sim = PlantSimulation(scenario, dt, noise_std, seed)
    assert isinstance(sim.plant, KinematicBicycle)  # pure pursuit: a path-tracking (bicycle) scenario
    controller = PurePursuit(sim.plant, scenario)
    y = sim.measure()
    for f in filters.values():
        f.reset(y)
    errors: dict[str, list[np.ndarray]] = {name: [] for name in filters}
    while sim.k < sim.steps:
        t, xi = sim.time, sim.extrinsic
        command = controller.command(t, sim.state, xi)
        sim.step(command)
        y = sim.measure()
        for name, f in filters.items():
            f.predict(command, f.model.disturbance(t, xi[None])[0])
            errors[name].append(f.update(y).state - sim.state)
    return {name: np.array(e) for name, e in errors.items()}
