"""``cert-mppi dataset``: generate a seeded trajectory dataset in shards with a manifest, or convert a
vehicle's recorded bags into one (``--from-bag``, :mod:`cert_mppi_ros.data.from_bag`)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset",
        help="simulate a benchmark with exciting inputs and write dataset shards",
        description="Simulate --trajectories trajectories of --duration seconds at 50 Hz with exciting inputs "
        "and randomized piecewise-constant extrinsic schedules (friction/wind, or a_w), written as shards with "
        "a manifest. Memory is bounded by one shard. Paper scale: --trajectories 8000 --duration 30. "
        "With --from-bag BAG [BAG ...] --odom TOPIC --cmd TOPIC: convert recorded bags instead (odometry "
        "interpolated onto the 50 Hz grid, commands held, segments cut at gaps; docs/your_vehicle.md).",
    )
    parser.add_argument("--benchmark", default=None, help="bicycle or duffing (--from-bag: default bicycle)")
    parser.add_argument("--from-bag", nargs="+", metavar="BAG", help="convert these rosbag2 MCAP bags")
    parser.add_argument("--odom", help="--from-bag: nav_msgs/Odometry topic (the vehicle's state)")
    parser.add_argument(
        "--cmd", help="--from-bag: geometry_msgs/Vector3Stamped command topic (x steering, y accel)"
    )
    parser.add_argument("--extrinsic", help="--from-bag: Vector3Stamped xi topic (default: none, nominal xi)")
    parser.add_argument(
        "--window", type=float, default=2.0, help="--from-bag: seconds per trajectory (default 2)"
    )
    parser.add_argument(
        "--max-gap", type=float, default=0.1, help="--from-bag: odometry gap that cuts [s] (0.1)"
    )
    parser.add_argument(
        "--command-timeout", type=float, default=0.5, help="--from-bag: older held command cuts [s] (0.5)"
    )
    parser.add_argument(
        "--command-delay",
        type=float,
        default=0.0,
        help="--from-bag: the vehicle's actuation delay [s]: a command acts this long after its stamp "
        "(deploy with the controller's actuation_delay set alike; default 0)",
    )
    parser.add_argument(
        "--vehicle",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="--from-bag: a vehicle parameter (wheelbase, steer_limit, accel_min, accel_max, drag, ...; "
        "repeat for several), recorded in the manifest for the models trained on it",
    )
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


def parse_vehicle(items: list[str]) -> dict[str, float]:
    """``["wheelbase=2.7", ...]`` -> ``{"wheelbase": 2.7}``; a malformed item is a ConfigError naming it."""
    from ..core.errors import ConfigError
    from .train_neural import parse_assignments

    expected = "NAME=NUMBER, e.g. wheelbase=2.7"
    values = parse_assignments(items, "--vehicle", expected)
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"--vehicle {name}={value!r}: expected {expected}")
    return {name: float(value) for name, value in values.items()}


def run(args: argparse.Namespace) -> int:
    from ..core.errors import ConfigError
    from ..data.dataset import DatasetSpec, generate_dataset

    if args.from_bag:
        from ..data.from_bag import BagConversion, bag_dataset

        missing = [f"--{name}" for name in ("odom", "cmd") if not getattr(args, name)]
        if missing:
            raise ConfigError(f"--from-bag needs {' and '.join(missing)} (the topics to read)")
        config = BagConversion(
            odom=args.odom,
            cmd=args.cmd,
            extrinsic=args.extrinsic,
            benchmark=args.benchmark or "bicycle",
            window=args.window,
            max_gap=args.max_gap,
            command_timeout=args.command_timeout,
            shard_size=args.shard_size,
            plant_parameters=parse_vehicle(args.vehicle),
            command_delay=args.command_delay,
        )
        out = bag_dataset(args.from_bag, config, args.out, overwrite=args.force)
        from ..data.dataset import Dataset

        manifest = Dataset(out).manifest
        used = sum(s["used_s"] for s in manifest["source_bags"])
        total = sum(s["odometry_s"] for s in manifest["source_bags"])
        print(
            f"wrote {manifest['trajectories']} trajectories x {manifest['steps']} steps from "
            f"{len(args.from_bag)} bag(s) to {out}: {used:.1f} of {total:.1f} s of {args.odom} used"
        )
        return 0
    if args.benchmark is None:
        raise ConfigError("--benchmark is required (bicycle or duffing), unless --from-bag is given")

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
