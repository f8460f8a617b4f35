"""The four experiments as task lists, and their execution into one resumable ``episodes.csv``.

Tasks of different experiments that describe the same episode share a key, so ``table`` reuses what
``tracking`` already ran (and vice versa).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .methods import ABLATIONS, is_available, methods_of, models_dir_of
from .runner import EpisodeTask, run_sweep

EXPERIMENTS = ("tracking", "duffing", "table", "ablation")
# ablation variant -> the method whose b1 episodes it is
ABLATION_SOURCES = {"full": "csode_icode_mppi", "no_iss": "koopman"}
AMPLITUDES = tuple(round(0.1 * i, 1) for i in range(11))
# Fig. 3 integrates the continuous-time models with the rule they were trained with, and with MPPI's
ESTIMATION_INTEGRATORS = ("rk4", "euler")


def build_tasks(
    experiment: str,
    episodes: int,
    out: Path,
    base: dict[str, Any],
    amplitudes: tuple[float, ...] = AMPLITUDES,
    sweep_episodes: int | None = None,
) -> list[EpisodeTask]:
    """Tasks of ``experiment`` with ``episodes`` seeds (0..episodes-1); for ``duffing`` one estimation task
    per method and amplitude over ``episodes`` held-out trajectories (:mod:`.estimation`), plus the
    closed-loop tracking sweep with ``sweep_episodes`` seeds per amplitude if given; ``base`` holds shared params (samples, horizon, durations);
    ``amplitudes`` are the a_w levels of the Duffing sweep. Seed 0 of
    tracking/ablation also saves a time-series trace. Ablation variants whose artifact is not shipped are
    left out (the report lists them as unavailable)."""
    trace_dir = str(out / "traces")
    models = {"models": base["models"]} if base.get("models") else {}

    def bicycle(method: str, seed: int, family: str = "b1") -> EpisodeTask:
        params = {"benchmark": "bicycle", **base.get("bicycle", {}), **base["mppi"], **models}
        if seed == 0:
            params |= {"trace": True, "trace_dir": trace_dir}
        return EpisodeTask(family, method, seed, params)

    def duffing(method: str, seed: int, amplitude: float | None = None) -> EpisodeTask:
        params = {"benchmark": "duffing", **base.get("duffing", {}), **base["mppi"], **models}
        if amplitude is None:
            return EpisodeTask("b2", method, seed, params)
        return EpisodeTask("b2_sweep", method, seed, params | {"amplitude": amplitude})

    seeds = range(episodes)
    bicycle_methods, duffing_methods = methods_of("bicycle"), methods_of("duffing")
    if experiment == "tracking":
        return [bicycle(m, s) for m in bicycle_methods for s in seeds]
    if experiment == "duffing":
        # Fig. 3: the prediction error on `episodes` held-out trajectories (test seed 1) per amplitude, and
        # the closed-loop tracking sweep only when asked for (sweep_episodes)
        duration = base.get("duffing", {}).get("duration", 15.0)
        estimation = {"benchmark": "duffing", "trajectories": episodes, "duration": duration}
        estimation |= {"window": base["mppi"].get("horizon", 2.0), **models}
        tasks = [
            EpisodeTask("b2_estimation", m, 1, estimation | {"amplitude": a, "integrator": rule})
            for rule in ESTIMATION_INTEGRATORS
            for a in amplitudes
            for m in duffing_methods
        ]
        sweep_seeds = range(sweep_episodes or 0)
        return tasks + [duffing(m, s, a) for a in amplitudes for m in duffing_methods for s in sweep_seeds]
    if experiment == "table":
        return [bicycle(m, s) for m in bicycle_methods for s in seeds] + [
            duffing(m, s) for m in duffing_methods for s in seeds
        ]
    if experiment == "ablation":
        # "full" and "no_iss" are the b1 episodes of csode_icode_mppi and koopman (shared keys), so a
        # tracking run already made them; only the other variants run anew.
        models_dir = models_dir_of(base)
        names = [
            ABLATION_SOURCES.get(n, n) for n, method in ABLATIONS.items() if is_available(method, models_dir)
        ]
        return [bicycle(m, s) for m in [*names, "koopman_iss"] for s in seeds]
    raise ValueError(f"experiment={experiment!r} is unknown; expected one of {EXPERIMENTS}")


def run_experiment(
    experiment: str,
    episodes: int,
    out: Path,
    base: dict[str, Any],
    workers: int | None = None,
    amplitudes: tuple[float, ...] = AMPLITUDES,
    sweep_episodes: int | None = None,
    backend: str = "process",
) -> list[str]:
    """Run (or resume) ``experiment`` into ``out/episodes.csv`` on ``backend`` (:data:`runner.BACKENDS`);
    returns the keys of its tasks (the rows a report of this run should use)."""
    from .episodes import run_episode
    from .estimation import run_estimation

    tasks = build_tasks(experiment, episodes, out, base, amplitudes, sweep_episodes)
    estimation = [t for t in tasks if t.experiment == "b2_estimation"]
    closed_loop = [t for t in tasks if t.experiment != "b2_estimation"]
    if estimation:
        run_sweep(
            estimation,
            run_estimation,
            out / "episodes.csv",
            workers=workers,
            desc=f"{experiment} estimation",
            backend=backend,
        )
    if closed_loop:
        run_sweep(
            closed_loop, run_episode, out / "episodes.csv", workers=workers, desc=experiment, backend=backend
        )
    return [task.key for task in tasks]
