"""``cert-mppi dataset``: generate a seeded trajectory dataset in shards with a manifest."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset",
        help="simulate a benchmark with exciting inputs and write dataset shards",
        description="Simulate --trajectories trajectories of --duration seconds at 50 Hz with exciting inputs "
        "and randomized piecewise-constant extrinsic schedules (friction/wind, or a_w), written as shards with "
        "a manifest. Memory is bounded by one shard. Paper scale: --trajectories 8000 --duration 30.",
    )
    parser.add_argument("--benchmark", required=True, help="bicycle or duffing")
    parser.add_argument("--trajectories", type=int, default=64, help="number of trajectories (default 64)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per trajectory (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--shard-size", type=int, default=250, help="trajectories per shard (default 250)")
    parser.add_argument("--mu-range", type=float, nargs=2, metavar=("LOW", "HIGH"), default=(0.3, 0.9))
    parser.add_argument("--wind-max", type=float, default=6.0, help="max |lateral wind| [m/s] (default 6)")
    parser.add_argument(
        "--amplitude-range",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        default=(0.0, 1.0),
        help="Duffing disturbance amplitude a_w range (default 0 1)",
    )
    parser.add_argument("--out", required=True, help="output directory (must not exist unless --force)")
    parser.add_argument("--force", action="store_true", help="replace an existing output directory")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..data.dataset import DatasetSpec, generate_dataset

    spec = DatasetSpec(
        benchmark=args.benchmark,
        trajectories=args.trajectories,
        duration=args.duration,
        seed=args.seed,
        shard_size=args.shard_size,
        mu_range=tuple(args.mu_range),
        wind_max=args.wind_max,
        amplitude_range=tuple(args.amplitude_range),
    )
    out = generate_dataset(spec, args.out, overwrite=args.force, progress=not args.quiet)
    print(f"wrote {spec.trajectories} trajectories x {spec.steps} steps of {spec.benchmark} to {out}")
    return 0
