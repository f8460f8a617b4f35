"""``cert-mppi calibrate monitor``: calibrate the certificate monitor's prediction test (split conformal)."""

from __future__ import annotations

import argparse

from .options import add_mppi_size_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="calibrate the certificate monitor's prediction test on nominal episodes",
        description="Runs nominal bicycle episodes (ICODE-MPPI on the shipped residual, randomized wind, speed "
        "and friction inside the trained box, xi reported truthfully; cert_mppi_ros.experiments.monitor), "
        "fits the test's scales on the first --scale-episodes and its conformal thresholds on the rest, "
        "and writes the calibration beside the rollout model (MODEL.monitor.cert.json: statement, data "
        "sha256, the command that recomputes it). Resumable: finished episodes in OUT are reused.",
    )
    parser.add_argument("what", choices=("monitor",), help="what to calibrate")
    parser.add_argument(
        "--episodes", type=int, default=500, help="nominal calibration episodes (default 500)"
    )
    parser.add_argument(
        "--scale-episodes",
        type=int,
        default=50,
        help="of them, the ones the scales are fitted on (default 50)",
    )
    parser.add_argument("--seed", type=int, default=None, help="first episode seed (default 1000000)")
    parser.add_argument("--alpha", type=float, default=0.01, help="default false-alarm rate per episode")
    parser.add_argument(
        "--confidence",
        type=float,
        default=0.9,
        help="training-conditional thresholds: with this probability over the draw of the calibration "
        "episodes, each threshold's false-alarm rate is <= its alpha (default 0.9; 0: split conformal, <= alpha "
        "on average over draws)",
    )
    parser.add_argument(
        "--bank",
        action="store_true",
        help="add the benchmark's bank of alternative vehicles to the statistic (docs/monitor.md; off by "
        "default: on the development episodes its null tails raised the threshold more than it gained)",
    )
    parser.add_argument("--out", default="out/monitor/calibration", help="episodes and traces directory")
    parser.add_argument("--models", default=None, help="models directory (default: the shipped models)")
    parser.add_argument(
        "--calibration", default=None, help="where to write it (default: beside the rollout model)"
    )
    add_episode_options(parser)
    parser.set_defaults(func=run)


def add_episode_options(parser: argparse.ArgumentParser) -> None:
    """Options of the monitor episodes, shared with ``cert-mppi experiment monitor``."""
    add_mppi_size_options(parser)
    parser.add_argument("--duration", type=float, default=12.0, help="episode length [s] (default 12)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
    from .experiment import add_backend_option

    add_backend_option(parser)
    parser.add_argument(
        "--compile",
        action="store_true",
        help="compile the MPPI rollouts in each worker (about 6x faster here)",
    )


def run(args: argparse.Namespace) -> int:
    import shlex
    from pathlib import Path

    from ..core.errors import ConfigError
    from ..core.files import SHIPPED_MODELS_DIR
    from ..experiments import monitor
    from ..experiments.methods import get_method, method_file

    if args.episodes < 2 or not (1 <= args.scale_episodes < args.episodes):
        raise ConfigError(
            f"episodes={args.episodes} and scale-episodes={args.scale_episodes}: need 1 <= scale-episodes < episodes"
        )
    models = Path(args.models).resolve() if args.models else SHIPPED_MODELS_DIR
    seed0 = monitor.CALIBRATION_SEED0 if args.seed is None else args.seed
    seeds = list(range(seed0, seed0 + args.episodes))
    out = Path(args.out)
    params = monitor.episode_params(
        out, args.samples, args.horizon, args.duration, args.compile, args.models and models
    )
    monitor.run_episodes({"nominal": seeds}, out, params, args.workers, args.backend)
    model_path = method_file(get_method("bicycle", monitor.METHOD), models)
    assert model_path is not None
    calibration = monitor.calibrate(
        out / "traces",
        seeds,
        args.scale_episodes,
        model_path,
        models,
        alpha=args.alpha,
        command=["cert-mppi", *(args.argv or [])],
        scenario={"duration": args.duration, "samples": args.samples, "horizon": args.horizon},
        confidence=args.confidence or None,
        alternatives=None if args.bank else (),
    )
    target = Path(args.calibration) if args.calibration else monitor.calibration_path(model_path)
    from ..core.files import atomic_write

    atomic_write(target, lambda handle: handle.write(calibration.to_json()))
    print(
        f"calibration: {target}\n  h(alpha={args.alpha:g}) = {calibration.threshold():.4g} from "
        f"{len(calibration.maxima)} episodes (scales from {args.scale_episodes}"
        + ("" if not args.confidence else f"; training-conditional, confidence {args.confidence:g}")
        + f"); data sha256 "
        f"{calibration.data_sha256[:16]}\n  recompute: {shlex.join(calibration.command)}"
    )
    return 0
