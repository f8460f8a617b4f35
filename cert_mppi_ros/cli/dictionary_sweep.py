"""``cert-mppi dictionary-sweep``: Proposition 1 checked on data (EDMD residual and gamma* vs dictionary size).

Writes ``sweep.csv``, ``sweep.json``, ``sweep.md`` (table and the monotonicity verdict) and ``sweep.png``.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dictionary-sweep",
        help="Proposition 1: fit nested dictionaries of growing size, tabulate EDMD residual and gamma*",
        description="Fits nested polynomial dictionaries (--degrees) and degree-3 polynomial + RBF dictionaries "
        "(--rbf-counts) from one pass over the data, and reports for every pair N < M whose training residual "
        "satisfies eps_N >= eps_M whether gamma*_N >= gamma*_M (the paper's Proposition 1).",
    )
    parser.add_argument("--data", required=True, help="training dataset directory")
    parser.add_argument("--test", help="test dataset directory (default: hold out 10%%)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--degrees", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    parser.add_argument("--rbf-counts", type=int, nargs="*", default=[0, 5, 10, 20, 40, 80])
    parser.add_argument("--rbf-degree", type=int, default=3, help="polynomial degree under the RBFs (3)")
    parser.add_argument("--regularization", type=float, default=1e-8)
    parser.add_argument(
        "--subject", choices=("model", "estimator"), help="default: duffing model, bicycle estimator"
    )
    parser.add_argument("--max-trajectories", type=int)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import csv
    import json
    from pathlib import Path

    from ..experiments.sweep import dictionary_sweep, monotonicity

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, setup = dictionary_sweep(
        args.data,
        test=args.test,
        degrees=tuple(args.degrees),
        rbf_counts=tuple(args.rbf_counts),
        rbf_degree=args.rbf_degree,
        regularization=args.regularization,
        subject=args.subject,
        max_trajectories=args.max_trajectories,
        seed=args.seed,
        progress=not args.quiet,
    )
    verdict = {
        "train": monotonicity(rows, "train_state_residual"),
        "test": monotonicity(rows, "test_state_residual"),
    }
    records = [r.to_dict() for r in rows]
    with open(out / "sweep.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    (out / "sweep.json").write_text(
        json.dumps({"setup": setup, "rows": records, "monotonicity": verdict}, indent=1)
    )
    lines = [
        f"# Proposition 1 sweep: {setup['benchmark']}, subject {setup['subject']}",
        "",
        f"{setup['train_pairs']} training / {setup['test_pairs']} test snapshot pairs, regularization "
        f"{setup['regularization']:g}; residual = RMS of the scaled one-step state residual.",
        "",
        "| family | dictionary | N | train residual | test residual | test rel. lifted residual | rho | gamma* |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        g = f"{r.gamma:.5g}" if r.stable else "inf (unstable)"
        lines.append(
            f"| {r.family} | {r.label} | {r.size} | {r.train_state_residual:.4e} | {r.test_state_residual:.4e} "
            f"| {r.test_relative_residual:.4f} | {r.spectral_radius:.6f} | {g} |"
        )
    lines.append("")
    for which, result in verdict.items():
        for family, res in result["families"].items():
            lines.append(
                f"- {family}, premise on the {which} residual: {res['premise_holds']} of {res['pairs']} pairs satisfy "
                f"eps_N >= eps_M; gamma*_N >= gamma*_M holds for {res['conclusion_holds']} of them, "
                f"{res['vacuous']} vacuous (both unstable), {len(res['violations'])} violations"
                f" -> {'monotone' if res['monotone'] else 'NOT monotone'}"
            )
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    _plot(rows, out / "sweep.png", setup)
    print("\n".join(lines))
    print(f"wrote {out / 'sweep.md'}, {out / 'sweep.csv'}, {out / 'sweep.json'}, {out / 'sweep.png'}")
    return 0


def _plot(rows: list, file: Path, setup: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for family, marker in (("polynomial", "o-"), ("poly+rbf", "s-")):
        fam = sorted((r for r in rows if r.family == family), key=lambda r: r.size)
        if not fam:
            continue
        sizes = [r.size for r in fam]
        axes[0].semilogy(sizes, [r.train_state_residual for r in fam], marker, label=f"{family} train")
        axes[0].semilogy(
            sizes, [r.test_state_residual for r in fam], marker, alpha=0.5, label=f"{family} test"
        )
        gam = [r.gamma if r.stable else np.nan for r in fam]
        axes[1].semilogy(sizes, gam, marker, label=family)
    axes[0].set(
        xlabel="dictionary size N", ylabel="one-step state residual (scaled RMS)", title="EDMD residual"
    )
    axes[1].set(
        xlabel="dictionary size N", ylabel="gamma* (exact)", title=f"optimal ISS gain ({setup['subject']})"
    )
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Proposition 1 check: {setup['benchmark']}")
    fig.tight_layout()
    fig.savefig(file, dpi=110)
    plt.close(fig)
