#!/usr/bin/env python3
"""Issue 15, measured: the world-frame Koopman models against the pose-frame bilinear one.

Prints and writes (``--out``, default ``docs/results/koopman_pose``) ``results.md``, ``results.json`` and
``koopman_pose.png``:

1. **2 s prediction RMSE on held-out data** (``--test``, e.g. ``cert-mppi dataset --benchmark bicycle
   --trajectories 500 --duration 30 --seed 1``): position and speed after 100 steps, by the lifted
   recursion (lift once: what a certificate of the predictor is about) and re-lifting every step (what
   MPPI's ``step`` does), for the shipped world-frame model, its ridge-until-ISS-feasible variant, the
   shipped pose-frame model (graded: its invariant block certified) and the same dictionary fitted without
   the structure (``--data``: the training set, refitted here; uncertified). Each also with the test set
   shifted by +200 m in x (the world moved; nothing about the vehicle changed).
2. **The estimator in the wind**: the double lane change (10 m/s, friction 0.9 -> 0.3 at 5 s) with 0 and
   3 m/s of wind, pure pursuit on the true state, odometry noise of the plant node (0.1 m, 0.1 m, 0.02 rad,
   0.1 m/s); p_y RMSE of the shipped lifted filter and of the pose model's state EKF, ``--seeds`` seeds.

    .venv/bin/python scripts/koopman_pose_report.py --data DIR --test DIR

About 3 minutes on 2 cores with the paper-scale sets (8000 + 500 trajectories of 30 s).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "cert_mppi_ros" / "models"
NOISE = np.array([0.1, 0.1, 0.02, 0.1])


def prediction_table(args: argparse.Namespace) -> list[dict]:
    from cert_mppi_ros.koopman import KoopmanModel
    from cert_mppi_ros.koopman.training import KoopmanConfig, KoopmanFitter, multistep_rmse

    pose = KoopmanModel.load(MODELS / "koopman_bicycle_pose.npz")
    refit = KoopmanFitter(
        args.data,
        KoopmanConfig(frame="pose", bilinear=True, eval_trajectories=args.eval_trajectories),
        test=args.test,
        progress=True,
    )
    free = refit.fit(structured=False)
    models = {
        "world frame, linear (shipped koopman_bicycle)": KoopmanModel.load(MODELS / "koopman_bicycle.npz"),
        "world frame, ridge until ISS-feasible (koopman_bicycle_iss)": KoopmanModel.load(
            MODELS / "koopman_bicycle_iss.npz"
        ),
        "pose frame, bilinear, unstructured (uncertified)": free,
        "pose frame, bilinear, graded (shipped, invariant block certified)": pose,
    }
    from cert_mppi_ros.data.dataset import Dataset

    first = next(iter(Dataset(args.test).shards()))
    rows = []
    for shift in (0.0, 200.0):
        states = first.states[: args.eval_trajectories].astype(np.float64)
        states[..., 0] += shift  # the world moved by +shift m in x; the vehicle's motion is the same
        shard = type(first)(
            states, first.controls[: args.eval_trajectories], first.extrinsic[: args.eval_trajectories]
        )
        for label, model in models.items():
            for kind in ("lifted", "relifted"):
                result = multistep_rmse(model, shard, model.dt, 100, 50, kind == "relifted")
                at = result["rmse_at_step"]["100"]
                rows.append(
                    {
                        "model": label,
                        "shift_m": shift,
                        "rollout": kind,
                        "position_2s_m": at["position"],
                        "speed_2s_m_s": at["v"],
                        "heading_2s_rad": at["psi"],
                    }
                )
                print(
                    f"  {label:70s} +{shift:>5.0f} m {kind:8s} position {at['position']:.3f} m speed {at['v']:.3f}"
                )
    return rows


def estimator_table(seeds: int) -> list[dict]:
    from cert_mppi_ros.experiments.estimation import filter_errors
    from cert_mppi_ros.koopman import KoopmanModel
    from cert_mppi_ros.koopman.estimator import LiftedKalmanFilter
    from cert_mppi_ros.koopman.state_filter import StateKalmanFilter
    from cert_mppi_ros.plants.scenario import double_lane_change_scenario

    lifted = KoopmanModel.load(MODELS / "koopman_bicycle.npz")
    pose = KoopmanModel.load(MODELS / "koopman_bicycle_pose.npz")
    rows = []
    for wind in (0.0, 3.0):
        for seed in range(seeds):
            filters = {
                "lifted filter, world-frame model (shipped)": LiftedKalmanFilter(lifted),
                "state EKF, pose-frame model (shipped)": StateKalmanFilter(
                    pose, measurement_cov=np.diag(NOISE**2)
                ),
            }
            errors = filter_errors(filters, double_lane_change_scenario(wind=wind), NOISE, seed)
            for name, e in errors.items():
                rows.append(
                    {
                        "filter": name,
                        "wind_m_s": wind,
                        "seed": seed,
                        "p_y_rmse_m": float(np.sqrt(np.mean(e[:, 1] ** 2))),
                        "p_y_bias_m": float(np.mean(e[:, 1])),
                        "rmse": np.sqrt(np.mean(e**2, axis=0)).tolist(),
                    }
                )
    return rows


def report(out: Path, predictions: list[dict], estimates: list[dict]) -> None:
    lines = [
        "# Issue 15: world-frame vs pose-frame Koopman models, measured",
        "",
        "2 s (100-step) prediction RMSE on held-out trajectories (`scripts/koopman_pose_report.py`); "
        "'+200 m': the same trajectories with p_x shifted by 200 m:",
        "",
        "| model | rollout | position [m] | position, +200 m [m] | speed [m/s] | heading [rad] |",
        "|---|---|---|---|---|---|",
    ]
    for row in (r for r in predictions if r["shift_m"] == 0.0):
        moved = next(
            r
            for r in predictions
            if r["shift_m"] != 0.0 and r["model"] == row["model"] and r["rollout"] == row["rollout"]
        )
        lines.append(
            f"| {row['model']} | {row['rollout']} | {row['position_2s_m']:.3f} | {moved['position_2s_m']:.3f} | "
            f"{row['speed_2s_m_s']:.3f} | {row['heading_2s_rad']:.4f} |"
        )
    lines += [
        "",
        "Estimator on the double lane change (pure pursuit, friction drop at 5 s), odometry noise 0.1 m / 0.1 m / "
        "0.02 rad / 0.1 m/s; p_y RMSE [m] (mean over seeds, bias in brackets):",
        "",
        "| filter | no wind | 3 m/s wind |",
        "|---|---|---|",
    ]
    for name in dict.fromkeys(r["filter"] for r in estimates):
        cells = []
        for wind in (0.0, 3.0):
            sel = [r for r in estimates if r["filter"] == name and r["wind_m_s"] == wind]
            cells.append(
                f"{np.mean([r['p_y_rmse_m'] for r in sel]):.4f} ({np.mean([r['p_y_bias_m'] for r in sel]):+.4f})"
            )
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(
        json.dumps({"prediction": predictions, "estimator": estimates}, indent=1)
    )
    print("\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    labels = list(dict.fromkeys(r["model"] for r in predictions))
    x = np.arange(len(labels))
    for j, (shift, kind) in enumerate(
        [(0.0, "lifted"), (200.0, "lifted"), (0.0, "relifted"), (200.0, "relifted")]
    ):
        values = [
            next(
                r["position_2s_m"]
                for r in predictions
                if r["model"] == m and r["shift_m"] == shift and r["rollout"] == kind
            )
            for m in labels
        ]
        axes[0].bar(x + (j - 1.5) * 0.2, values, 0.2, label=f"{kind}, +{shift:.0f} m")
    axes[0].set_xticks(x, [m.split(" (")[0].replace(", ", "\n") for m in labels], fontsize=6)
    axes[0].set_ylabel("2 s position RMSE [m]")
    axes[0].set_yscale("log")
    axes[0].legend(fontsize=7)
    names = list(dict.fromkeys(r["filter"] for r in estimates))
    for j, name in enumerate(names):
        values = [
            np.mean([r["p_y_rmse_m"] for r in estimates if r["filter"] == name and r["wind_m_s"] == w])
            for w in (0.0, 3.0)
        ]
        axes[1].bar(np.arange(2) + (j - 0.5) * 0.35, values, 0.35, label=name)
    axes[1].axhline(0.03, color="k", lw=0.8, ls="--", label="issue 15's target 0.03 m")
    axes[1].set_xticks([0, 1], ["no wind", "3 m/s wind"])
    axes[1].set_ylabel("estimate p_y RMSE [m]")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "koopman_pose.png", dpi=120)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="training dataset (refit without structure)")
    parser.add_argument("--test", type=Path, required=True, help="held-out dataset")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "koopman_pose")
    parser.add_argument(
        "--eval-trajectories", type=int, default=64, help="held-out trajectories rolled out (64)"
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds of the estimator runs (3)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    predictions = prediction_table(args)
    estimates = estimator_table(args.seeds)
    report(args.out, predictions, estimates)
    return 0


if __name__ == "__main__":
    sys.exit(main())
