"""``cert-mppi evaluate``: the held-out prediction error of a trained neural model on a dataset."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="held-out prediction error of a neural model artifact on a dataset",
        description="Rolls the model out open loop over windows of --horizon steps of the dataset's "
        "trajectories (every horizon / 2 steps, as training's own evaluation does) and prints the RMSE per "
        "state: one step, mean over the window and at its end (and the nominal model's, for a residual). "
        "Models trained on different data or configurations are compared on the same windows.",
    )
    parser.add_argument("model", help="the artifact (MODEL.json or its stem)")
    parser.add_argument("--data", required=True, help="dataset directory (cert-mppi dataset)")
    parser.add_argument("--horizon", type=int, default=100, help="window length [steps] (default 100: 2 s)")
    parser.add_argument(
        "--stride", type=int, default=None, help="window spacing [steps] (default horizon / 2)"
    )
    parser.add_argument("--json", action="store_true", help="print the whole record as JSON")
    parser.set_defaults(func=run)


def _row(values: list[float]) -> str:
    return " ".join(f"{v:.4g}" for v in values)


def run(args: argparse.Namespace) -> int:
    from ..neural.pipeline import evaluate_artifact

    model = args.model if args.model.endswith(".json") else f"{args.model}.json"
    metrics = evaluate_artifact(model, args.data, args.horizon, args.stride)
    if args.json:
        print(json.dumps(metrics, indent=2))
        return 0
    artifact = metrics["artifact"]
    print(
        f"{artifact['model']} {artifact['benchmark']} on {args.data}: {metrics['windows']} windows of "
        f"{metrics['horizon_steps']} steps"
    )
    for label, key in (("model", "prediction"), ("nominal", "nominal_prediction")):
        if key in metrics:
            errors = metrics[key]
            print(
                f"  {label:8s} RMSE one-step {_row(errors['one_step'])} | mean {_row(errors['mean'])} | "
                f"final {_row(errors['final'])}"
            )
    return 0
