#!/usr/bin/env python3
"""ICODE-MPPI against pure pursuit on the foreign vehicle, live, several runs each: the comparison of
``test/test_ros_foreign_vehicle.py``'s acceptance with its run-to-run spread measured in the same run.

Both controllers follow the estimator's filtered odometry (inputs: held; R from the odometry's
covariance, Q x 3) on ``test/foreign_vehicle.py`` (a dynamic bicycle with tyre slip and a steering servo,
on the wall clock), the double lane change at 10 m/s for ``--seconds``; runs alternate between the two
controllers and use the vehicle seeds 3, 4, ... Prints one row per run, then per controller the mean and
standard deviation of the lateral RMSE and the ratio MPPI / pure pursuit of the means; writes
``OUT/results.json`` (the node logs of each run beside it).

    .venv/bin/python scripts/foreign_vehicle_compare.py --runs 3 --out out/foreign_vehicle_compare
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))  # the foreign vehicle is a test fixture: the plant we did not build

KEYS = (
    "rate_hz",
    "age_ms_median",
    "steps_stop",
    "steps_safe",
    "lateral_rmse_m",
    "lateral_max_m",
    "compute_ms_median",
    "estimator_nis_median",
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per controller (default 3)")
    parser.add_argument("--seconds", type=float, default=12.0, help="driving time per run [s] (default 12)")
    parser.add_argument(
        "--out", default="out/foreign_vehicle_compare", help="node logs and results.json here"
    )
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs {args.runs} must be >= 1")
    from foreign_vehicle import FOREIGN_FILTER, FOREIGN_MPPI, drive

    from cert_mppi_ros.rostools.launch import domain_id_for

    rows = []
    out = Path(args.out)
    for run in range(args.runs):
        for algorithm, params in (("pure_pursuit", None), ("mppi", FOREIGN_MPPI)):
            domain = domain_id_for(offset=(run * 2 + (algorithm == "mppi")) * 7 + 3)
            where = out / f"{algorithm}_{run}"
            result = drive(where, domain, algorithm, args.seconds, params, FOREIGN_FILTER, seed=3 + run)
            row = {"algorithm": algorithm, "seed": 3 + run, **{k: result[k] for k in KEYS}}
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for algorithm in ("pure_pursuit", "mppi"):
        rmse = np.array([r["lateral_rmse_m"] for r in rows if r["algorithm"] == algorithm])
        summary[algorithm] = {
            "lateral_rmse_mean_m": float(rmse.mean()),
            "lateral_rmse_std_m": float(rmse.std(ddof=1)) if rmse.size > 1 else float("nan"),
            "runs": int(rmse.size),
        }
        print(
            f"{algorithm}: lateral RMSE {rmse.mean():.4f} +- {summary[algorithm]['lateral_rmse_std_m']:.4f} m "
            f"over {rmse.size} runs"
        )
    ratio = summary["mppi"]["lateral_rmse_mean_m"] / summary["pure_pursuit"]["lateral_rmse_mean_m"]
    summary["ratio_mppi_to_pure_pursuit"] = ratio
    print(f"MPPI / pure pursuit (means): {ratio:.3f}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=2) + "\n")
    print(f"wrote {out / 'results.json'} (node logs beside it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
