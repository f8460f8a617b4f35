"""``cert-mppi experiment {tracking,duffing,table,ablation}``: the paper's experiments, honestly re-run."""

from __future__ import annotations

import argparse

from .options import add_mppi_size_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "experiment",
        help="run the paper's experiments (Table I, Figs. 2-4, ablation, variance ratio) and write a report",
        description="Runs the four methods (Vanilla NODE, Koopman uncertified, Koopman+ISS, CSODE-ICODE-MPPI) "
        "with the same MPPI budget over seeded episodes, in parallel over the CPU cores, with resumable "
        "per-episode results in OUT/episodes.csv, then writes PNG figures and OUT/results.md (our numbers "
        "beside the paper's claims). Re-running skips finished episodes.",
    )
    parser.add_argument(
        "names",
        nargs="+",
        choices=("tracking", "duffing", "table", "ablation", "all", "monitor"),
        metavar="{tracking,duffing,table,ablation,all,monitor}",
        help="one or more experiments, run in the order given into one report (all: the four); monitor (alone): "
        "the certificate monitor's false alarms and detection delays (--episodes nominal episodes, "
        "--fault-episodes per fault)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="seeded episodes per method (paper: 500)")
    parser.add_argument("--out", default="out/experiments", help="output directory (default out/experiments)")
    parser.add_argument(
        "--models",
        default=None,
        help="models directory with the shipped layout (default: the shipped models; `cert-mppi paper` "
        "trains one at paper scale)",
    )
    add_run_options(parser)
    parser.add_argument(
        "--fault-episodes", type=int, default=None, help="monitor: episodes per fault (default: --episodes)"
    )
    parser.add_argument(
        "--calibration",
        default=None,
        help="monitor: calibration file (default: the one beside the rollout model)",
    )
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="monitor: seed of the first episode of each kind (default 0; episodes run seeds first-seed to "
        "first-seed + episodes - 1, disjoint from the calibration's from 1000000)",
    )
    parser.add_argument("--json", action="store_true", help="monitor: print the summary as JSON")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the report from the episodes of these tasks already in OUT/episodes.csv "
        "(e.g. while or after a long run; the report says how many of its tasks are done); monitor: "
        "evaluate the recorded traces (e.g. with another --calibration), refused while any is missing",
    )
    parser.set_defaults(func=run)


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options of an experiment run (MPPI budget, durations, sweep, processes), shared with
    ``cert-mppi paper``, which passes them on (:func:`run_options_argv`)."""
    parser.add_argument(
        "--sweep-episodes",
        type=int,
        default=None,
        help="closed-loop episodes per method and amplitude of the Duffing tracking sweep (Fig. 3b; "
        "default: none; Fig. 3 itself is the prediction error on --episodes held-out trajectories)",
    )
    add_mppi_size_options(parser)
    parser.add_argument("--bicycle-duration", type=float, default=12.0, help="seconds (default 12)")
    parser.add_argument("--duffing-duration", type=float, default=15.0, help="seconds (default 15)")
    parser.add_argument(
        "--amplitudes",
        type=float,
        nargs="+",
        default=None,
        help="a_w levels of the Duffing sweep (default 0, 0.1, ..., 1)",
    )
    parser.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
    add_backend_option(parser)
    parser.add_argument(
        "--compile", action="store_true", help="compile the rollouts (make_fx + Inductor) in each worker"
    )


def add_backend_option(parser: argparse.ArgumentParser) -> None:
    """``--backend``: where a sweep's episodes run (shared by the experiments and the monitor calibration)."""
    parser.add_argument(
        "--backend",
        choices=("process", "ray"),
        default="process",
        help="process: a local process pool (default); ray: Ray tasks, on a local cluster of --workers CPUs or "
        "on the cluster RAY_ADDRESS names (optional dependency ray); the rows are the same",
    )


def run_options_argv(args: argparse.Namespace) -> list[str]:
    """The command-line flags that reproduce ``args``' run options (those :func:`add_run_options` adds)."""
    argv = ["--samples", str(args.samples), "--horizon", f"{args.horizon:g}"]
    argv += [
        "--bicycle-duration",
        f"{args.bicycle_duration:g}",
        "--duffing-duration",
        f"{args.duffing_duration:g}",
    ]
    if args.sweep_episodes is not None:
        argv += ["--sweep-episodes", str(args.sweep_episodes)]
    if args.amplitudes:
        argv += ["--amplitudes", *(f"{a:g}" for a in args.amplitudes)]
    if args.workers is not None:
        argv += ["--workers", str(args.workers)]
    if args.backend != "process":
        argv += ["--backend", args.backend]
    return [*argv, "--compile"] if args.compile else argv


def run(args: argparse.Namespace) -> int:
    import shlex
    import time
    from pathlib import Path

    from ..core.errors import ConfigError
    from ..experiments.report import read_rows, write_report
    from ..experiments.suite import AMPLITUDES, EXPERIMENTS, build_tasks, run_experiment

    if args.episodes < 1:
        raise ConfigError(f"episodes={args.episodes!r} must be >= 1")
    if "monitor" in args.names:
        if len(args.names) > 1:
            raise ConfigError("experiment monitor runs alone (not with the Table I experiments)")
        from ..experiments.monitor_report import run_monitor_experiment

        return run_monitor_experiment(args)
    if args.sweep_episodes is not None and args.sweep_episodes < 1:
        raise ConfigError(f"sweep-episodes={args.sweep_episodes!r} must be >= 1")
    if args.samples < 1:
        raise ConfigError(f"samples={args.samples!r} must be >= 1")
    out = Path(args.out)
    models = None
    if args.models is not None:
        models = Path(args.models).resolve()
        if not models.is_dir():
            raise ConfigError(f"models={args.models!r} is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    base = {
        "models": None if models is None else str(models),
        "mppi": {"samples": args.samples, "horizon": args.horizon, "compile": args.compile},
        "bicycle": {"duration": args.bicycle_duration},
        "duffing": {"duration": args.duffing_duration},
    }
    names = EXPERIMENTS if "all" in args.names else tuple(dict.fromkeys(args.names))
    timings: dict[str, float] = {}
    keys: set[str] = set()
    amplitudes = tuple(args.amplitudes) if args.amplitudes else AMPLITUDES
    for a in amplitudes:
        if not 0.0 <= a <= 1.0:
            raise ConfigError(f"amplitude a_w={a!r} is outside [0, 1]")
    command = shlex.join(["cert-mppi", *(args.argv or [])])
    if args.report_only:
        for name in names:
            tasks = build_tasks(name, args.episodes, out, base, amplitudes, args.sweep_episodes)
            keys |= {task.key for task in tasks}
        done = sum(row.get("key") in keys for row in read_rows(out / "episodes.csv"))
        note = (
            f"Report only: {done} of the {len(keys)} tasks of this command are done (the rest not run yet)."
        )
        report = write_report(out, names, command=command, keys=keys, models_dir=models, note=note)
        print(f"{note}\nreport: {report}")
        return 0
    for name in names:
        start = time.perf_counter()
        keys |= set(
            run_experiment(
                name,
                args.episodes,
                out,
                base,
                workers=args.workers,
                amplitudes=amplitudes,
                sweep_episodes=args.sweep_episodes,
                backend=args.backend,
            )
        )
        timings[name] = time.perf_counter() - start
        print(f"experiment {name}: {timings[name]:.1f} s wall")
    report = write_report(out, names, command=command, timings=timings, keys=keys, models_dir=models)
    print(f"report: {report}")
    return 0
