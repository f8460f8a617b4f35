"""``cert-mppi simulate``: run both benchmarks' default scenarios under the baseline controllers and plot."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="simulate the default scenarios (baseline controllers) and write a plot",
        description="Closed-loop simulation of the double lane change (friction drop at t=5 s, lateral wind) "
        "under pure pursuit and of the Duffing oscillator under PD + feed-forward; writes a PNG and prints "
        "tracking errors.",
    )
    parser.add_argument("--benchmark", choices=("bicycle", "duffing", "both"), default="both")
    parser.add_argument("--out", default="out/simulate", help="output directory (default out/simulate)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from ..control.baseline import baseline_controller
    from ..plants import BENCHMARKS, make_plant
    from ..plants.scenario import default_scenario
    from ..plants.simulate import run_closed_loop
    from ..viz.plots import plot_episodes

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    benchmarks = BENCHMARKS if args.benchmark == "both" else (args.benchmark,)
    episodes = {}
    for name in benchmarks:
        plant, scenario = make_plant(name), default_scenario(name)
        result = run_closed_loop(plant, scenario, baseline_controller(plant, scenario))
        episodes[name] = (scenario, result)
        if scenario.path is not None:  # a path-tracking vehicle
            _, lateral = scenario.path.project(result.states[:, :2])
            print(
                f"bicycle  double lane change, pure pursuit: lateral RMSE {np.sqrt(np.mean(lateral**2)):.3f} m, "
                f"max {np.abs(lateral).max():.3f} m"
            )
        else:
            err = result.states[:, 0] - result.reference[:, 0]
            print(f"duffing  harmonic reference, PD+FF: position RMSE {np.sqrt(np.mean(err**2)):.3f} m")
    figure = plot_episodes(episodes, out / "simulate.png")
    print(f"plot: {figure}")
    return 0
