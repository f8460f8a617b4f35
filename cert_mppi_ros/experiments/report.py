"""Tables, figures and ``results.md`` from ``episodes.csv`` (our measurements beside the paper's claims).

The paper's numbers are quoted in :data:`PAPER_CLAIMS` only to print them beside ours; nothing is tuned
to them and no result is taken from them.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..core.files import SHIPPED_MODELS_DIR
from .methods import ABLATIONS, METHOD_ORDER, get_method, is_available, methods_of

# Table I and the text of the paper (claims, quoted verbatim for comparison).
PAPER_CLAIMS: dict[str, dict[str, str]] = {
    "vanilla_node": {"b1": "0.198 ± 0.031", "b2": "0.214 ± 0.038", "lmi": "---", "ms": "2.1"},
    "koopman": {"b1": "0.185 ± 0.028", "b2": "0.241 ± 0.040", "lmi": "N/A", "ms": "1.4"},
    "koopman_iss": {"b1": "0.114 ± 0.019", "b2": "0.148 ± 0.026", "lmi": "100%", "ms": "1.6"},
    "koopman_pose": {"b1": "—", "b2": "—", "lmi": "—", "ms": "—"},  # ours: not a method of the paper
    "csode_icode_mppi": {"b1": "0.077 ± 0.013", "b2": "0.098 ± 0.017", "lmi": "100%", "ms": "8.3"},
}
PAPER_ABLATION = {"full": 0.077, "no_bundle": 0.091, "no_icode": 0.100, "no_iss": 0.131}
PAPER_VARIANCE_RATIO = 3.1


def read_rows(csv_file: Path) -> list[dict[str, str]]:
    if not csv_file.is_file():
        return []
    with open(csv_file, newline="") as handle:
        return list(csv.DictReader(handle))


def _float(row: dict[str, str], key: str) -> float:
    try:
        return float(row.get(key, "nan"))
    except ValueError:
        return math.nan


def _group(rows: list[dict[str, str]], family: str) -> dict[str, list[dict[str, str]]]:
    groups: dict[str, list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        if row["experiment"] == family:
            groups[row["method"]].append(row)
    return groups


def _mean_std(values: list[float]) -> str:
    arr = np.asarray([v for v in values if np.isfinite(v)])
    if arr.size == 0:
        return "n/a"
    return f"{arr.mean():.3f} ± {arr.std(ddof=1) if arr.size > 1 else 0.0:.3f} (n={arr.size})"


def _certificate_cell(b1: list[dict[str, str]], b2: list[dict[str, str]]) -> str:
    """The certificate column: the share of episodes whose certificate re-verified, what kind it is, and on
    which benchmarks (e.g. "100% ISS LMI", "100% rollout tube (B1 only)")."""
    certified = [
        (b, r) for b, group in (("B1", b1), ("B2", b2)) for r in group if r.get("cert_lmi", "none") != "none"
    ]
    share = 100.0 * np.mean([r.get("cert_lmi") == "feasible" for _, r in certified])
    kinds = sorted({r.get("cert_kind") or "ISS LMI" for _, r in certified})  # rows of older runs: ISS LMI
    text = f"{share:.0f}% {'/'.join('rollout tube' if k == 'rollout' else k for k in kinds)}"
    covered = sorted({b for b, _ in certified})
    if len(covered) == 1 and b1 and b2:
        text += f" ({covered[0]} only)"
    return text


def table_one(rows: list[dict[str, str]]) -> list[dict[str, Any]]:
    """Table I rows: B1 lateral RMSE, B2 position RMSE, LMI feasibility rate, median ms per control step."""
    b1, b2 = _group(rows, "b1"), _group(rows, "b2")
    table = []
    for name in METHOD_ORDER:
        episodes = b1.get(name, []) + b2.get(name, [])
        certs = [r.get("cert_lmi", "none") for r in episodes]
        if not episodes:
            lmi = "n/a"
        elif all(c == "none" for c in certs):
            lmi = "N/A (no certificate)"
        else:
            lmi = _certificate_cell(b1.get(name, []), b2.get(name, []))
        ms = [_float(r, "compute_ms_median") for r in episodes]
        table.append(
            {
                "method": name,
                "label": get_method("bicycle", name).label,
                "b1": _mean_std([_float(r, "lateral_rmse_m") for r in b1.get(name, [])]),
                "b2": _mean_std([_float(r, "position_rmse_m") for r in b2.get(name, [])])
                if name in methods_of("duffing")
                else "— (bicycle only)",
                "lmi": lmi,
                "ms": f"{np.nanmedian(ms):.1f}" if ms else "n/a",
            }
        )
    return table


def plot_tracking(out: Path) -> Path | None:
    """Fig. 2: lateral deviation against time (episode seed 0) per method."""
    from ..viz.experiments import plot_lateral_deviation

    traces = {}
    for name in METHOD_ORDER:
        path = out / "traces" / f"b1_{name}_bicycle_seed0.npz"
        if path.is_file():
            with np.load(path) as data:
                traces[get_method("bicycle", name).label] = (data["times"], data["lateral"])
    if not traces:
        return None
    return plot_lateral_deviation(traces, 5.0, out / "fig2_tracking.png")


# Fig. 3 (the paper's: prediction error on held-out trajectories) and Fig. 3b (closed-loop tracking)
DUFFING_SWEEPS = {
    "b2_estimation": (
        "estimation_rmse_mean",
        "fig3_duffing.png",
        "Duffing q estimation (open-loop prediction)",
    ),
    "b2_sweep": ("position_rmse_m", "fig3b_duffing_tracking.png", "Duffing closed-loop tracking"),
}


def duffing_sweep(
    rows: list[dict[str, str]], family: str = "b2_estimation", integrator: str = "rk4"
) -> dict[str, dict[float, list[float]]]:
    """``{method: {a_w: [values]}}`` of a Duffing sweep family (one value per estimation task of the given
    ``integrator``, i.e. the mean over its held-out trajectories; or one per closed-loop episode)."""
    metric = DUFFING_SWEEPS[family][0]
    sweep: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        if row["experiment"] == family and row.get("param_integrator") in (None, "", integrator):
            sweep[row["method"]][_float(row, "param_amplitude")].append(_float(row, metric))
    return sweep


def plot_duffing(
    out: Path, rows: list[dict[str, str]], family: str = "b2_estimation"
) -> tuple[Path | None, float]:
    """Fig. 3 (or 3b): Duffing position RMSE against a_w, with the certified Koopman model's gamma* a_w line."""
    from ..viz.experiments import plot_amplitude_sweep

    sweep = duffing_sweep(rows, family)
    if not sweep:
        return None, math.nan
    gammas = [
        _float(r, "cert_gamma") for r in rows if r["experiment"] == family and r["method"] == "koopman_iss"
    ]
    gamma = float(np.nanmedian(gammas)) if gammas else math.nan
    curves = {}
    for name in methods_of("duffing"):
        if name in sweep:
            amps = sorted(sweep[name])
            curves[get_method("duffing", name).label] = (amps, [float(np.mean(sweep[name][a])) for a in amps])
    _, file, title = DUFFING_SWEEPS[family]
    return plot_amplitude_sweep(curves, gamma, out / file, title), gamma


def _sweep_table(rows: list[dict[str, str]], family: str, integrator: str = "rk4") -> list[str]:
    sweep = duffing_sweep(rows, family, integrator)
    names = methods_of("duffing")
    lines = [
        "| a_w | " + " | ".join(get_method("duffing", m).label for m in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for amp in sorted({a for m in sweep.values() for a in m}):
        cells = [f"{np.mean(sweep[m][amp]):.4f}" if sweep.get(m, {}).get(amp) else "n/a" for m in names]
        lines.append(f"| {amp:.1f} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def ablation_numbers(rows: list[dict[str, str]]) -> dict[str, Any]:
    from .suite import ABLATION_SOURCES

    b1 = _group(rows, "b1")
    groups = {name: b1.get(ABLATION_SOURCES.get(name, name), []) for name in (*ABLATIONS, "koopman_iss")}
    rmse = {name: [_float(r, "lateral_rmse_m") for r in groups[name]] for name in groups}
    ratios = []
    by_seed_iss = {r["seed"]: _float(r, "cost_variance_mean") for r in groups.get("koopman_iss", [])}
    for r in groups.get("no_iss", []):
        iss = by_seed_iss.get(r["seed"], math.nan)
        if np.isfinite(iss) and iss > 0:
            ratios.append(_float(r, "cost_variance_mean") / iss)
    return {"rmse": rmse, "variance_ratios": ratios}


def plot_ablation(out: Path, numbers: dict[str, Any]) -> Path | None:
    """Fig. 4: mean tracking RMSE per ablation variant that has episodes."""
    from ..viz.experiments import plot_ablation_bars

    names = [n for n in ABLATIONS if numbers["rmse"].get(n)]
    if not names:
        return None
    means = [float(np.nanmean(numbers["rmse"][n])) for n in names]
    stds = [float(np.nanstd(numbers["rmse"][n])) for n in names]
    return plot_ablation_bars([ABLATIONS[n].label for n in names], means, stds, out / "fig4_ablation.png")


def write_report(
    out: Path,
    experiments: tuple[str, ...] | list[str],
    command: str = "",
    timings: dict[str, float] | None = None,
    keys: set[str] | None = None,
    models_dir: Path | None = None,
    note: str = "",
) -> Path:
    """Write ``out/results.md`` (and the figures) from ``out/episodes.csv``; returns its path.

    ``timings`` maps experiment name to the wall time [s] of this invocation (0 when fully resumed);
    ``keys``, if given, restricts the report to those tasks' rows (what the invocation asked for: other
    seeds or settings run earlier into the same CSV are left out); ``models_dir`` is the models directory the
    episodes used (default: the shipped models); ``note`` a line printed under the header."""
    out = Path(out)
    rows = [row for row in read_rows(out / "episodes.csv") if keys is None or row.get("key") in keys]
    lines = [
        "# Results",
        "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} from `{out / 'episodes.csv'}` "
        f"({len(rows)} episodes). Command: `{command}`.",
        "",
    ]
    if note:
        lines += [note, ""]
    if timings:
        lines += [
            "Wall time of this invocation: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()) + ".",
            "",
        ]
    lines += [
        "## Table I",
        "",
        "| method | B1 lateral RMSE (m) | B2 position RMSE (m) | LMI feas. | ms / step (median) | paper B1 | paper B2 | paper LMI | paper ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in table_one(rows):
        claim = PAPER_CLAIMS[row["method"]]
        lines.append(
            f"| {row['label']} | {row['b1']} | {row['b2']} | {row['lmi']} | {row['ms']} | {claim['b1']} | {claim['b2']} | {claim['lmi']} | {claim['ms']} |"
        )
    lines.append("")
    fig2 = plot_tracking(out)
    if fig2:
        lines += [
            "## Fig. 2: lateral deviation, double lane change (episode 0)",
            "",
            f"![fig2]({fig2.name})",
            "",
        ]
    fig3, gamma = plot_duffing(out, rows, "b2_estimation")
    if fig3:
        counts = sorted({r.get("trajectories", "?") for r in rows if r["experiment"] == "b2_estimation"})
        lines += [
            "## Fig. 3: Duffing position (q) estimation RMSE against a_w",
            "",
            f"![fig3]({fig3.name})",
            "",
            "Each method's MPPI rollout model predicts q open loop over windows of the MPPI horizon "
            f"restarted from the measured state, on {', '.join(counts)} held-out trajectories per level (the "
            "forcing amplitude known to every model); mean over trajectories of each trajectory's RMSE (m). "
            "Continuous-time models integrated with RK4, the rule they were trained with (the figure and "
            "this table); the second table integrates them with MPPI's Euler rule. "
            f"The certified Koopman model's gain is γ* = {gamma:.4g} (from w to the lifted state z); the "
            "line γ* a_w is drawn only where it fits the axes.",
            "",
            *_sweep_table(rows, "b2_estimation", "rk4"),
            "As MPPI rolls them out (Euler at the control step):",
            "",
            *_sweep_table(rows, "b2_estimation", "euler"),
        ]
    fig3b, _ = plot_duffing(out, rows, "b2_sweep")
    if fig3b:
        lines += [
            "## Fig. 3b: Duffing closed-loop tracking RMSE against a_w",
            "",
            f"![fig3b]({fig3b.name})",
            "",
            "MPPI with each method tracking q_ref = sin(0.5 t) for 15 s at fixed a_w; mean over episodes (m).",
            "",
            *_sweep_table(rows, "b2_sweep"),
        ]
    numbers = ablation_numbers(rows)
    fig4 = plot_ablation(out, numbers)
    if fig4 or any(numbers["rmse"].values()):
        lines += ["## Fig. 4: ablation (benchmark 1)", ""]
        if fig4:
            lines += [f"![fig4]({fig4.name})", ""]
        lines += ["| variant | RMSE (m) | paper |", "|---|---|---|"]
        for name, method in ABLATIONS.items():
            value = _mean_std(numbers["rmse"].get(name, []))
            if not is_available(method, models_dir or SHIPPED_MODELS_DIR):
                value = f"unavailable: `{method.file}` is not in the models directory"
            paper = f"{PAPER_ABLATION[name]:.3f}" if name in PAPER_ABLATION else "—"
            lines.append(f"| {method.label} | {value} | {paper} |")
        ratios = numbers["variance_ratios"]
        lines += [
            "",
            "## Proposition 2: cost-sample variance with and without the ISS certificate",
            "",
            "Ratio of the mean MPPI cost-sample variance σ_J² with the uncertified Koopman model to that with "
            f"the certified one, per episode (paper: {PAPER_VARIANCE_RATIO}):",
            "",
            f"median {np.median(ratios):.3g}, mean {np.mean(ratios):.3g}, n = {len(ratios)}"
            if ratios
            else "n/a",
            "",
        ]
    file = out / "results.md"
    file.write_text("\n".join(lines) + "\n")
    return file
