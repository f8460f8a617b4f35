"""``cert-mppi train {node,csode,icode,residual}``: train a neural model from a dataset, write its artifact.

The artifact ``OUT/{model}_{benchmark}.safetensors`` + ``.json`` holds the weights and the metadata: the
exact command, the configuration, the data manifest hash, the fit history, validation/test metrics and the
certificate fields (sector check and Omega for CSODE, contraction LMIs for ICODE).
"""

from __future__ import annotations

import argparse

KINDS = {
    "node": "vanilla neural ODE (MLP vector field, RK4, no structure)",
    "csode": "ControlSynth neural ODE, eq. (3), sector penalty, Omega LMI (eq. 4), bundle lifting",
    "icode": "ICODE, eq. (5), bilinear xi coupling, contraction LMIs over the xi box, bundle lifting",
    "residual": "ICODE residual on the nominal plant for MPPI (xi as an explicit input)",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the four trainers (idempotent: cli/train.py calls this once per TRAINERS entry)."""
    for kind, text in KINDS.items():
        if kind in subparsers.choices:
            continue
        parser = subparsers.add_parser(
            kind,
            help=text,
            description=f"Train a {text}. Multi-step RK4 rollout loss at the data rate, seeded, early stopping "
            "on the validation rollout loss. Writes OUT/{model}_{benchmark}.safetensors and .json.",
        )
        parser.add_argument("--benchmark", required=True, help="bicycle or duffing")
        parser.add_argument("--data", required=True, help="dataset directory made by `cert-mppi dataset`")
        parser.add_argument("--out", required=True, help="output directory of the artifact")
        parser.add_argument(
            "--config", default=None, help="YAML training configuration (config/train_quick.yaml)"
        )
        parser.add_argument(
            "--test-data", default=None, help="held-out dataset for the metrics (default: val split)"
        )
        parser.add_argument("--seed", type=int, default=None, help="override the configuration's seed")
        parser.add_argument("--epochs", type=int, default=None, help="override the configuration's epochs")
        parser.add_argument(
            "--set",
            action="append",
            default=[],
            dest="overrides",
            metavar="KEY=VALUE",
            help="override one training option after the configuration file (YAML value; repeatable), "
            "e.g. --set bundle_weight=0",
        )
        parser.add_argument("--name", default=None, help="artifact stem (default {model}_{benchmark})")
        parser.add_argument("--force", action="store_true", help="replace an existing artifact")
        parser.add_argument(
            "--no-checkpoint",
            action="store_true",
            help="do not write OUT/.{name}.checkpoint.pt after every epoch (it lets an interrupted run resume)",
        )
        parser.add_argument("--quiet", action="store_true", help="no progress bar")
        parser.set_defaults(func=run, model=kind)


def _command(args: argparse.Namespace) -> list[str]:
    argv = ["cert-mppi", "train", args.model, "--benchmark", args.benchmark, "--data", str(args.data)]
    argv += ["--out", str(args.out)]
    for flag, value in (
        ("--config", args.config),
        ("--test-data", args.test_data),
        ("--seed", args.seed),
        ("--epochs", args.epochs),
        ("--name", args.name),
    ):
        if value is not None:
            argv += [flag, str(value)]
    for item in args.overrides:
        argv += ["--set", item]
    return argv


def parse_overrides(items: list[str]) -> dict:
    """``--set`` items ``["key=value", ...]`` -> ``{key: YAML-parsed value}`` (ConfigError naming a
    malformed item)."""
    return parse_assignments(items, "--set")


def parse_assignments(items: list[str], option: str, expected: str = "KEY=VALUE") -> dict:
    """``["key=value", ...]`` given with ``option`` -> ``{key: YAML-parsed value}``; a malformed item is a
    ConfigError naming the option, the item and ``expected``."""
    import yaml

    from ..core.errors import ConfigError

    values = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} {item!r}: expected {expected}")
        try:
            values[key.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{option} {item!r}: the value is not valid YAML ({exc})") from None
    return values


def run(args: argparse.Namespace) -> int:
    import platform
    import time
    from pathlib import Path

    import torch

    from ..core.errors import ArtifactError
    from ..data.dataset import Dataset, dataset_command
    from ..neural.evaluation import evaluate_model
    from ..neural.io import artifact_paths
    from ..neural.models import build_model, save_model
    from ..neural.rollout import cut_windows, load_shard, split_trajectories
    from ..neural.training import fit, load_config
    from ..plants import make_plant

    make_plant(args.benchmark)  # validates the name
    overrides = parse_overrides(args.overrides)
    overrides |= {k: v for k, v in (("seed", args.seed), ("epochs", args.epochs)) if v is not None}
    config = load_config(args.config, args.model, overrides)
    stem = args.name or f"{args.model}_{args.benchmark}"
    meta_path, _ = artifact_paths(Path(args.out) / stem)
    if meta_path.exists() and not args.force:
        raise ArtifactError(f"{meta_path} already exists (pass --force to replace it)")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    started = time.perf_counter()
    dataset = Dataset(args.data)
    shard = load_shard(dataset, args.benchmark, config.max_trajectories)
    train_shard, val_shard = split_trajectories(shard, config.val_fraction, config.seed)
    dt = dataset.dt
    train = cut_windows(train_shard, config.horizon, config.stride, dt)
    val = cut_windows(val_shard, config.horizon, config.stride, dt)
    # the vehicle the data came from (a bag dataset's manifest; None: the benchmark's default plant)
    model = build_model(args.model, args.benchmark, config, dataset.plant_parameters)
    module = model.net if args.model == "residual" else model
    checkpoint = None if args.no_checkpoint else Path(args.out) / f".{stem}.checkpoint.pt"
    resumed = checkpoint is not None and checkpoint.is_file()
    if resumed:
        print(f"resuming from {checkpoint}")
    elif checkpoint is not None:
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
    result = fit(
        model,
        train,
        val,
        config,
        dt,
        module=module,
        progress=not args.quiet,
        description=f"{args.model} {args.benchmark}",
        checkpoint=checkpoint,
        fingerprint={
            "model": args.model,
            "benchmark": args.benchmark,
            "config": config.to_dict(),
            "data": dataset.content_hash,
        },
    )
    if args.test_data is not None:
        test_set = Dataset(args.test_data)
        eval_shard, eval_source = (
            load_shard(test_set, args.benchmark),
            {
                "path": str(args.test_data),
                "manifest_hash": test_set.manifest_hash,
                "content_hash": test_set.content_hash,
                "spec": test_set.manifest["spec"],
                "command": dataset_command(test_set.manifest, str(args.test_data)),
            },
        )
    else:
        eval_shard, eval_source = val_shard, {"split": "validation trajectories of --data"}
    eval_horizon = min(config.eval_horizon, eval_shard.controls.shape[1])
    eval_windows = cut_windows(eval_shard, eval_horizon, max(1, eval_horizon // 2), dt)
    metrics = evaluate_model(model, args.benchmark, eval_windows, dt, seed=config.seed)
    metrics["source"] = eval_source
    seconds = time.perf_counter() - started
    extra = {
        "config": config.to_dict(),
        "training": {
            "command": _command(args),
            "seed": config.seed,
            "data": {
                "path": str(args.data),
                "manifest_hash": dataset.manifest_hash,
                "content_hash": dataset.content_hash,
                "spec": dataset.manifest["spec"],
                "command": dataset_command(dataset.manifest, str(args.data)),
                "train_trajectories": int(train_shard.states.shape[0]),
                "val_trajectories": int(val_shard.states.shape[0]),
                "train_windows": len(train),
                "val_windows": len(val),
            },
            "fit": result.to_dict(),
            "total_seconds": seconds,
            "resumed_from_checkpoint": resumed,
            "threads": config.threads,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "validation": {"initial_loss": result.initial_val_loss, "best_loss": result.best_val_loss},
        "metrics": metrics,
    }
    path = save_model(Path(args.out) / stem, model, extra)
    if checkpoint is not None:
        checkpoint.unlink(missing_ok=True)
    print(
        f"{args.model} {args.benchmark}: val rollout loss {result.initial_val_loss:.4g} -> {result.best_val_loss:.4g} "
        f"(epoch {result.best_epoch}/{result.epochs_run}, {result.seconds:.1f} s fit, {seconds:.1f} s total)"
    )
    pred = metrics["prediction"]
    print(f"  RMSE one-step {_fmt(pred['one_step'])}  after {eval_horizon} steps {_fmt(pred['final'])}")
    if "nominal_prediction" in metrics:
        nom = metrics["nominal_prediction"]
        print(f"  nominal       {_fmt(nom['one_step'])}                {_fmt(nom['final'])}")
    if "certificate" in metrics:
        cert = metrics["certificate"]
        if cert["type"] == "csode_omega_eq4":
            omega, sector = cert["omega"], cert["sector"]
            print(
                f"  sector: worst margin held-out {sector['heldout_worst_margin']:.3g}, box {sector['box_worst_margin']:.3g};"
                f" Omega feasible={omega['feasible']} overshoot sqrt(cond P)={_opt(omega['overshoot_sqrt_cond_p'])}"
                f" ({omega['message']})"
            )
            print(
                f"  L2 gain (S-procedure, sector kappa {omega['kappa']:g}, output z): gamma_NN (w -> z)"
                f" {_opt(cert['gamma_l2'])}, control u~ -> z {_opt(cert['gamma_l2_control'])}"
            )
        else:
            print(
                f"  contraction: {cert['message']} (max rate {cert['max_rate']:.4g} 1/s, L_g {cert['lipschitz']:.3g})"
            )
    if "bundle_loss" in metrics:
        print(f"  bundle loss {metrics['bundle_loss']:.3g} (delta_b {metrics['delta_b']:.3g})")
    print(f"wrote {path}")
    return 0


def _opt(value: float | None) -> str:
    return "none (infeasible)" if value is None else f"{value:.4g}"


def _fmt(values: list[float]) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"
