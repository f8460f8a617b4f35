"""MPPI's effective sample size and the target-ESS temperature, in Table I's B1 setting (issue 17, item 1).

Runs the bicycle Table I episodes (double lane change, friction drop, wind; ``experiments.episodes``) of the
full pipeline (nominal bicycle + ICODE residual, M = 1500, T = 2 s) for the fixed temperature
(lambda_T = 0.05) and for several ``target_ess`` fractions, same seeds and noise, and writes a table
(lateral RMSE, steering rate, ESS, compute) and a PNG to ``--out`` (default docs/results/mppi_ess).

    .venv/bin/python scripts/mppi_ess_report.py --seeds 10 --targets 0 0.01 0.05 0.2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cert_mppi_ros.experiments.episodes import run_episode
from cert_mppi_ros.experiments.methods import get_method
from cert_mppi_ros.experiments.runner import EpisodeTask, run_sweep

METRICS = ("lateral_rmse_m", "steering_rate_mean_rad_s", "ess_median", "ess_p10", "compute_ms_median")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="episodes per setting (seeds 0..N-1)")
    parser.add_argument("--targets", type=float, nargs="+", default=[0.0, 0.01, 0.05, 0.2])
    parser.add_argument("--out", default="docs/results/mppi_ess")
    parser.add_argument("--work", default="out/mppi_ess", help="episodes CSV (resumable)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--methods",
        nargs="+",
        default=["csode_icode_mppi"],
        help="Table I methods (default: the full pipeline; koopman_iss: the predictor whose weights collapse)",
    )
    args = parser.parse_args()
    tasks = [
        EpisodeTask(
            "ess",
            method,
            seed,
            {"benchmark": "bicycle", "samples": 1500, "horizon": 2.0, "compile": True, "target_ess": target},
        )
        for method in args.methods
        for target in args.targets
        for seed in range(args.seeds)
    ]
    rows = run_sweep(tasks, run_episode, Path(args.work) / "episodes.csv", workers=args.workers, desc="ess")
    keys = {task.key for task in tasks}
    table: dict[str, dict[str, tuple[float, float]]] = {}
    for method, target in [(m, t) for m in args.methods for t in args.targets]:
        mine = [
            r
            for r in rows
            if r["key"] in keys
            and r["method"] == method
            and float(json.loads(r["key"])[3].get("target_ess", 0)) == target
        ]
        label = "fixed lambda_T = 0.05" if target == 0 else f"target ESS {target:g} M"
        label = f"{get_method('bicycle', method).label}: {label}" if len(args.methods) > 1 else label
        table[label] = {
            m: (float(np.mean([float(r[m]) for r in mine])), float(np.std([float(r[m]) for r in mine])))
            for m in METRICS
        }
        table[label]["episodes"] = (len(mine), 0.0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "| weights | episodes | lateral RMSE m | mean abs steering rate rad/s | ESS median (of 1500) | ESS p10 | "
        "compute ms median |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, values in table.items():
        cells = [f"{values[m][0]:.4g} ± {values[m][1]:.2g}" for m in METRICS]
        lines.append(f"| {label} | {int(values['episodes'][0])} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    (out / "results.md").write_text(
        "# MPPI effective sample size (Table I B1 setting)\n\nCommand: `python scripts/mppi_ess_report.py "
        f"--seeds {args.seeds} --targets {' '.join(f'{t:g}' for t in args.targets)} --methods "
        f"{' '.join(args.methods)} --out {args.out}`; mean ± std over the "
        "episodes' values (each an episode's median or RMSE).\n\n" + text + "\n![ESS](mppi_ess.png)\n"
    )
    (out / "results.json").write_text(json.dumps(table, indent=1) + "\n")
    _plot(table, out / "mppi_ess.png")
    print(text)
    return 0


def _plot(table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(table)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    for ax, metric, title in zip(
        axes,
        ("lateral_rmse_m", "steering_rate_mean_rad_s", "ess_median"),
        ("lateral RMSE [m]", "mean |steering rate| [rad/s]", "ESS median (of 1500)"),
        strict=True,
    ):
        means = [table[k][metric][0] for k in labels]
        stds = [table[k][metric][1] for k in labels]
        ax.bar(range(len(labels)), means, yerr=stds, color="tab:blue", alpha=0.8)
        ax.set_xticks(
            range(len(labels)), [k.replace("target ESS ", "ESS ") for k in labels], rotation=20, fontsize=8
        )
        ax.set_title(title, fontsize=9)
        if metric == "ess_median":
            ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
