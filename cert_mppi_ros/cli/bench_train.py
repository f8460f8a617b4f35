"""``cert-mppi bench train``: where a neural training epoch's time goes, per batch size (issue 19, item 1).

Trains ``--kind`` on a seeded dataset of ``--trajectories`` x ``--duration`` s (generated into a temporary
directory, or ``--data``) with the paper configuration (``config/train_paper.yaml``: horizon, stride,
model) for ``--epochs`` epochs at each of ``--batch-sizes``, and prints per epoch the seconds of each phase
of :data:`~cert_mppi_ros.neural.training.PHASES`, the windows per second, the time to load the data and cut
its windows, and a linear extrapolation to the paper-scale dataset (8000 x 30 s: windows scale with
trajectories x duration). It measures; it changes no default.
"""

from __future__ import annotations

import argparse
from typing import Any

PAPER_TRAJECTORIES, PAPER_DURATION = 8000, 30.0
# the learning rate at batch size B, from the configuration's rate at its batch size B0 (ratio = B / B0)
LR_SCALING = {"constant": lambda ratio: 1.0, "sqrt": lambda ratio: ratio**0.5, "linear": lambda ratio: ratio}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="seconds per training epoch by phase (batching, forward, backward, optimizer, validation)",
        description=__doc__.split("\n\n")[1],
    )
    parser.add_argument("--kind", default="residual", choices=("node", "csode", "icode", "residual"))
    parser.add_argument("--benchmark", default="bicycle")
    parser.add_argument("--data", help="dataset to train on (default: generate one, see --trajectories)")
    parser.add_argument("--trajectories", type=int, default=200, help="generated trajectories (200)")
    parser.add_argument("--duration", type=float, default=30.0, help="generated trajectory length [s] (30)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1024, 4096, 16384])
    parser.add_argument("--epochs", type=int, default=1, help="epochs per batch size (1)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: the config's)")
    parser.add_argument(
        "--lr-scaling",
        choices=tuple(LR_SCALING),
        default="constant",
        help="learning rate at batch size B: the config's (constant), x sqrt(B / B_config) or x B / B_config",
    )
    parser.add_argument("--train-config", help="training configuration (default config/train_paper.yaml)")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="compile the model's RK4 training step (TrainConfig.compile; the first epoch includes the compilation)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    import tempfile
    from pathlib import Path

    from ..core.errors import ConfigError
    from ..data.dataset import Dataset, DatasetSpec, generate_dataset
    from ..experiments.pipeline import find_train_config
    from ..neural.pipeline import train_neural
    from ..neural.training import PHASES, load_config

    if args.epochs < 1 or any(b < 1 for b in args.batch_sizes):
        raise ConfigError(f"--epochs={args.epochs} and --batch-sizes={args.batch_sizes} must be >= 1")
    config_path = find_train_config(args.train_config)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench_train_") as scratch:
        data = Path(args.data) if args.data else Path(scratch) / "data"
        if not args.data:
            spec = DatasetSpec(args.benchmark, args.trajectories, args.duration, seed=args.seed)
            generate_dataset(spec, data, progress=not args.quiet)
        manifest = Dataset(data).manifest["spec"]
        trajectories, duration = int(manifest["trajectories"]), float(manifest["duration"])
        scale = PAPER_TRAJECTORIES * PAPER_DURATION / (trajectories * duration)
        for batch_size in args.batch_sizes:
            overrides = {"epochs": args.epochs, "batch_size": batch_size, "seed": args.seed}
            # an epoch here is one pass over every window, validated on all held-out ones, compiled only
            # with --compile: a configured step budget or validation subset would change what is timed
            overrides |= {"compile": args.compile, "steps_per_epoch": None, "val_max_windows": None}
            if args.threads is not None:
                overrides["threads"] = args.threads
            base = load_config(config_path, args.kind, overrides | {"batch_size": None})
            factor = LR_SCALING[args.lr_scaling](batch_size / base.batch_size)
            config = load_config(
                config_path, args.kind, overrides | {"learning_rate": base.learning_rate * factor}
            )
            trained = train_neural(
                args.kind,
                args.benchmark,
                data,
                Path(scratch) / f"out_{batch_size}",
                config,
                checkpoint=False,
                force=True,
                progress=not args.quiet,
            )
            fit = trained.fit
            meta = json.loads(trained.path.read_text())["training"]
            epochs = max(fit.epochs_run, 1)
            phases = {k: (fit.phase_seconds or {}).get(k, 0.0) / epochs for k in PHASES}
            epoch_s = sum(phases.values())
            windows = int(meta["data"]["train_windows"])
            rows.append(
                {
                    "batch_size": batch_size,
                    "train_windows": windows,
                    "batches_per_epoch": fit.batches_per_epoch,
                    "epoch_s": round(epoch_s, 3),
                    "phases_s": {k: round(v, 3) for k, v in phases.items()},
                    "windows_per_s": round(windows / epoch_s, 1) if epoch_s > 0 else None,
                    "prepare_s": meta.get("prepare_seconds"),
                    "learning_rate": config.learning_rate,
                    "best_val_loss": fit.best_val_loss,
                    # held-out open-loop prediction error, mean over the eval horizon, per state
                    "prediction_rmse_mean": trained.metrics["prediction"]["mean"],
                    "paper_epoch_s_extrapolated": round(epoch_s * scale, 1),
                }
            )
    report = {
        "kind": args.kind,
        "benchmark": args.benchmark,
        "trajectories": trajectories,
        "duration_s": duration,
        "epochs": args.epochs,
        "lr_scaling": args.lr_scaling,
        "compile": args.compile,
        "train_config": str(config_path),
        "paper_scale_factor": round(scale, 2),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"{args.kind} {args.benchmark}: {trajectories} x {duration:g} s, {args.epochs} epoch(s) per batch size, "
        f"config {config_path.name} (paper scale = x {scale:.1f} windows)"
    )
    head = ["batch", "lr", "windows", "epoch s", *PHASES, "windows/s", "paper epoch s", "val loss"]
    print("  ".join(f"{h:>10}" for h in head))
    for r in rows:
        cells = [r["batch_size"], f"{r['learning_rate']:.3g}", r["train_windows"], r["epoch_s"]]
        cells += list(r["phases_s"].values())
        cells += [r["windows_per_s"], r["paper_epoch_s_extrapolated"], f"{r['best_val_loss']:.4g}"]
        print("  ".join(f"{c:>10}" for c in cells))
    print(f"load + cut windows: {rows[0]['prepare_s']} s (once per training)")
    for r in rows:
        rmse = ", ".join(f"{v:.4g}" for v in r["prediction_rmse_mean"])
        print(f"batch {r['batch_size']}: held-out prediction RMSE (mean over the horizon, per state) {rmse}")
    return 0
