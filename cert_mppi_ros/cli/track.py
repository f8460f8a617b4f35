"""``cert-mppi track``: closed-loop ICODE-MPPI tracking (lockstep, seeded) with metrics and a plot."""

from __future__ import annotations

import argparse

from ..plants.benchmark import BENCHMARKS
from .options import add_mppi_size_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "track",
        help="track the double lane change, a waypoint CSV or the Duffing reference with ICODE-MPPI",
        description="Lockstep closed loop: the plant at 50 Hz, MPPI at --rate Hz (default 20) holding its command "
        "in between; deterministic for a given --seed. Bicycle default: the double lane change at 10 m/s, friction "
        "0.9 dropping to 0.3 at t=5 s, 3 m/s lateral wind. Prints lateral-deviation RMSE and maximum, mean "
        "|steering rate| and per-step compute time (Duffing: position RMSE, control rate and power).",
    )
    parser.add_argument("--benchmark", choices=BENCHMARKS, default="bicycle")
    parser.add_argument("--path", help="waypoint CSV (columns x,y in m) instead of the double lane change")
    parser.add_argument("--speed", type=float, default=10.0, help="reference speed [m/s] (default 10)")
    parser.add_argument(
        "--duration", type=float, help="seconds (default 12 s, 15 s Duffing, path length / speed)"
    )
    parser.add_argument("--friction", help="friction schedule 'time:mu;time:mu', e.g. '0:0.9;5:0.3'")
    parser.add_argument("--wind", help="lateral wind schedule 'time:m/s;...', e.g. '0:3'")
    parser.add_argument("--amplitude", help="Duffing disturbance amplitude schedule 'time:a_w;...'")
    parser.add_argument(
        "--model",
        default="residual",
        help="rollout model (cert_mppi_ros.mppi.models): residual (default: the shipped ICODE residual), "
        "plant (measured xi), nominal (nominal xi), koopman, node, csode, icode, file, untrained-residual; "
        "several comma-separated names are compared (one run each, one plot)",
    )
    parser.add_argument("--model-file", help="artifact for --model (default: its shipped file)")
    add_mppi_size_options(parser)
    parser.add_argument("--temperature", type=float, help="lambda_T (default per benchmark)")
    parser.add_argument(
        "--target-ess",
        type=float,
        default=None,
        help="adapt the weights' temperature each step to this effective-sample fraction of M (default: off)",
    )
    parser.add_argument("--integrator", help="euler, midpoint, split-midpoint, rk4 or discrete")
    parser.add_argument("--rate", type=float, default=20.0, help="controller rate [Hz] (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MPPI perturbations (default 0)")
    parser.add_argument(
        "--no-compile",
        action="store_true",
        help="run the rollouts eagerly (no make_fx + Inductor compilation)",
    )
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: leave torch's setting)")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="rollout worker processes (default 1: in-process; see docs/mppi.md)",
    )
    parser.add_argument("--plot", help="write a PNG of the episode here")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def build_scenario(args: argparse.Namespace):
    """The scenario described by the command-line arguments."""
    import numpy as np

    from ..core.errors import ConfigError
    from ..core.paths import load_waypoints_csv
    from ..plants.benchmark import get_benchmark
    from ..plants.scenario import (
        Schedule,
        TrackingScenario,
        double_lane_change_scenario,
        duffing_scenario,
    )

    if not get_benchmark(args.benchmark).tracks_path:  # Duffing: a time-indexed reference
        if args.path or args.friction or args.wind:
            raise ConfigError("--path, --friction and --wind apply to the bicycle, not Duffing")
        scenario = duffing_scenario(duration=args.duration or 15.0)
        if args.amplitude:
            scenario = TrackingScenario(
                benchmark="duffing",
                duration=scenario.duration,
                extrinsic=Schedule.parse(args.amplitude, 1),
                initial_state=scenario.initial_state,
                name="duffing_custom",
            )
        return scenario
    if args.amplitude:
        raise ConfigError("--amplitude applies to Duffing, not the bicycle")
    if not (np.isfinite(args.speed) and args.speed > 0):
        raise ConfigError(f"--speed {args.speed!r}: must be a finite speed > 0 m/s")
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration {args.duration!r}: must be a finite number of seconds > 0")
    if args.path is None:
        base = double_lane_change_scenario(speed=args.speed, duration=args.duration or 12.0)
        path, duration, name = base.path, base.duration, base.name
        assert path is not None  # the double lane change is a path-tracking scenario
        default_extrinsic = base.extrinsic
    else:
        path = load_waypoints_csv(args.path)
        duration = args.duration or max(path.length / args.speed - 0.5, 0.5)
        name = f"waypoints:{args.path}"
        default_extrinsic = Schedule(np.array([0.0]), np.array([[0.9, 0.0]]))
    friction = Schedule.parse(args.friction, 1) if args.friction else None
    wind = Schedule.parse(args.wind, 1) if args.wind else None
    if friction is None and wind is None:
        extrinsic = default_extrinsic
    else:
        friction = friction or Schedule(default_extrinsic.times, default_extrinsic.values[:, :1])
        wind = wind or Schedule(default_extrinsic.times, default_extrinsic.values[:, 1:])
        times = np.union1d(friction.times, wind.times)
        extrinsic = Schedule(times, np.concatenate([friction.at(times), wind.at(times)], -1))
    heading = float(path.heading[0])
    return TrackingScenario(
        benchmark="bicycle",
        duration=duration,
        extrinsic=extrinsic,
        initial_state=np.array([path.x[0], path.y[0], heading, args.speed]),
        path=path,
        speed=args.speed,
        name=name,
    )


def _track_one(args: argparse.Namespace, name: str, scenario):
    """Run the closed loop with rollout model ``name``; returns (EpisodeResult, metrics)."""
    import math

    import torch
    from tqdm import tqdm

    from ..mppi import MppiController, default_config, default_cost, scenario_reference
    from ..mppi.metrics import StepRecorder, ess_summary, tracking_metrics
    from ..mppi.models import load_rollout_model
    from ..plants import make_plant
    from ..plants.simulate import run_closed_loop

    plant = make_plant(args.benchmark)
    model = load_rollout_model(name, args.benchmark, args.model_file).model
    overrides: dict[str, object] = dict(
        samples=args.samples,
        horizon=args.horizon,
        seed=args.seed,
        compile=not args.no_compile,
        threads=args.threads,
        workers=args.workers,
        keep_samples=0,  # the sampled trajectories are not plotted here
    )
    if args.temperature is not None:
        overrides["temperature"] = args.temperature
    if args.target_ess is not None:
        overrides["target_ess"] = args.target_ess
    if args.integrator is not None:
        overrides["integrator"] = args.integrator
    config = default_config(args.benchmark, **overrides)
    controller = MppiController(
        model, default_cost(args.benchmark), config, reference=scenario_reference(scenario)
    )
    calls = math.ceil(scenario.duration * args.rate)
    bar = tqdm(
        total=calls, desc=f"track {scenario.name} [{name}]", unit="step", disable=args.quiet, leave=False
    )
    with controller, bar:
        recorder = StepRecorder(controller, on_step=lambda: bar.update(1))
        result = run_closed_loop(plant, scenario, recorder, control_rate=args.rate)
    metrics = tracking_metrics(scenario, result)
    metrics.update(
        benchmark=args.benchmark,
        scenario=scenario.name,
        model=name,
        samples=config.samples,
        horizon_s=config.horizon,
        control_rate_hz=args.rate,
        seed=args.seed,
        compiled=config.compile,
        integrator=config.integrator,
        workers=config.workers,
        statuses=recorder.statuses,
        threads=torch.get_num_threads(),
        target_ess=config.target_ess,
        **ess_summary(recorder.effective_samples, config.samples),
    )
    return result, metrics


def _print_metrics(benchmark: str, metrics: dict) -> None:
    from ..plants.benchmark import get_benchmark

    name, scenario = metrics["model"], metrics["scenario"]
    if get_benchmark(benchmark).tracks_path:
        print(
            f"{scenario}, model {name}: lateral RMSE {metrics['lateral_rmse_m']:.3f} m, "
            f"max {metrics['lateral_max_m']:.3f} m, mean |steering rate| {metrics['steering_rate_mean_rad_s']:.3f} rad/s"
        )
    else:
        print(
            f"{scenario}, model {name}: position RMSE {metrics['position_rmse_m']:.3f} m, "
            f"max {metrics['position_max_m']:.3f} m, mean |du/dt| {metrics['control_rate_mean']:.3f}, "
            f"control power {metrics['control_power']:.3f}"
        )
    print(
        f"  compute per control step: median {metrics['compute_ms_median']:.2f} ms, "
        f"p95 {metrics['compute_ms_p95']:.2f} ms, max {metrics['compute_ms_max']:.2f} ms over "
        f"{metrics['controller_calls']} calls (M={metrics['samples']}, T={metrics['horizon_s']:g} s, "
        f"{metrics['threads']} threads, {metrics['workers']} rollout process(es), "
        f"{'compiled' if metrics['compiled'] else 'eager'}, {metrics['integrator']})"
    )
    flagged = {k: v for k, v in metrics["statuses"].items() if k != "ok"}
    if flagged:
        print(f"  flagged steps (safe command applied): {flagged}")


def run(args: argparse.Namespace) -> int:
    import json

    from ..core.errors import ConfigError

    names = [n.strip() for n in args.model.split(",") if n.strip()]
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"--model {args.model!r}: give one or more distinct comma-separated names")
    scenario = build_scenario(args)
    episodes, reports = {}, {}
    for name in names:
        result, metrics = _track_one(args, name, scenario)
        episodes[name], reports[name] = (scenario, result), metrics
    if args.plot:
        from ..viz.tracking import plot_tracking

        plot_tracking(episodes, args.plot, title=f"ICODE-MPPI, {scenario.name}")
        for metrics in reports.values():
            metrics["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(reports[names[0]] if len(names) == 1 else reports, indent=2))
        return 0
    for metrics in reports.values():
        _print_metrics(args.benchmark, metrics)
    if args.plot:
        print(f"plot: {args.plot}")
    return 0
