"""``cert-mppi paper``: the paper-scale run in one command (datasets, model fits, the experiments)."""

from __future__ import annotations

import argparse

from .experiment import add_run_options, run_options_argv


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "paper",
        help="the paper-scale run in one command: datasets, model fits, experiments (resumable)",
        description="Generate the paper's datasets (8000 training and 500 test trajectories of 30 s per "
        "benchmark), fit every model the experiments use (Koopman with and without the ISS procedure, NODE, "
        "ICODE residual, latent ICODE with and without the bundle loss) with config/train_paper.yaml into "
        "OUT/models, then run `cert-mppi experiment all --models OUT/models` with 500 episodes. Each stage is "
        "skipped when its artifact exists, so re-running resumes; every stage's command, status and wall "
        "time go to OUT/pipeline.json and its output to OUT/logs/ (follow a stage with tail -f).",
    )
    parser.add_argument("--out", default="out/paper", help="output directory (default out/paper)")
    parser.add_argument("--trajectories", type=int, default=8000, help="training trajectories (8000)")
    parser.add_argument("--test-trajectories", type=int, default=500, help="test trajectories (500)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per trajectory (30)")
    parser.add_argument("--episodes", type=int, default=500, help="episodes per method (500)")
    parser.add_argument(
        "--train-config", default=None, help="training YAML (default config/train_paper.yaml)"
    )
    parser.add_argument(
        "--epochs", type=int, default=None, help="override the training configuration's epochs"
    )
    parser.add_argument(
        "--train-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a training option in every training stage (passed on as `train --set`), e.g. "
        "--train-set steps_per_epoch=10 --train-set compile=false for a quick end-to-end check",
    )
    parser.add_argument("--jobs", type=int, default=2, help="commands of a phase run at once (default 2)")
    parser.add_argument(
        "--phases",
        nargs="+",
        default=None,
        help="run only these of data, fit, certify, experiment (default all)",
    )
    add_run_options(parser)
    parser.add_argument("--dry-run", action="store_true", help="print the stages' commands, run nothing")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import shlex
    from pathlib import Path

    from ..experiments.pipeline import PHASES, PaperScale, build_stages, find_train_config, run_stages
    from ..neural.training import load_config
    from .train_neural import parse_assignments

    train_config = find_train_config(args.train_config)
    # a malformed or unknown training option is refused before any stage runs
    overrides = parse_assignments(args.train_set, "--train-set")
    for kind in ("node", "residual", "icode"):
        load_config(train_config, kind, overrides)

    scale = PaperScale(
        trajectories=args.trajectories,
        test_trajectories=args.test_trajectories,
        duration=args.duration,
        episodes=args.episodes,
        epochs=args.epochs,
        train_overrides=tuple(args.train_set),
        experiment_args=tuple(run_options_argv(args)),
    )
    out = Path(args.out).resolve()
    stages = build_stages(out, scale, train_config)
    if args.dry_run:
        for stage in stages:
            done = stage.artifact is not None and stage.artifact.exists()
            print(f"[{stage.phase}] {'(done) ' if done else ''}{shlex.join(['cert-mppi', *stage.argv])}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    records = run_stages(stages, out, jobs=args.jobs, phases=args.phases or PHASES)
    total = sum(r["seconds"] for r in records)
    print(
        f"paper pipeline: {len(records)} stages, {total:.0f} s of stage wall time; log {out / 'pipeline.json'}"
    )
    if "experiment" in (args.phases or PHASES):
        print(f"report: {out / 'experiments' / 'results.md'}")
    return 0
