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
    from ..neural.pipeline import train_neural
    from ..neural.training import load_config

    overrides = parse_overrides(args.overrides)
    overrides |= {k: v for k, v in (("seed", args.seed), ("epochs", args.epochs)) if v is not None}
    config = load_config(args.config, args.model, overrides)
    trained = train_neural(
        args.model,
        args.benchmark,
        args.data,
        args.out,
        config,
        name=args.name,
        test_data=args.test_data,
        checkpoint=not args.no_checkpoint,
        force=args.force,
        command=_command(args),
        progress=not args.quiet,
        on_resume=lambda path: print(f"resuming from {path}"),
    )
    result, metrics, eval_horizon, path = trained.fit, trained.metrics, trained.eval_horizon, trained.path
    print(
        f"{args.model} {args.benchmark}: val rollout loss {result.initial_val_loss:.4g} -> {result.best_val_loss:.4g} "
        f"(epoch {result.best_epoch}/{result.epochs_run}, {result.seconds:.1f} s fit, {trained.seconds:.1f} s total)"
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
