"""``cert-mppi experiment monitor``: run the monitor episodes, evaluate the calibrated test, write the report.

Writes ``OUT/monitor/``: ``episodes.csv`` (one row per episode, resumable), ``traces/`` (each episode's
one-step errors), ``summary.json`` (per alpha and kind: false-alarm rate, detection rate, median delay with
95 % intervals), ``results.md`` and ``delay_vs_false_alarms.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from . import monitor

EFFECT_BINS = (0.0, 0.02, 0.05, math.inf)  # rad/s of yaw-rate change the fault causes (monitor.fault_effect)


def run_monitor_experiment(args: argparse.Namespace) -> int:
    from ..certify.prediction_test import load_calibration
    from ..core.errors import ConfigError
    from ..core.files import SHIPPED_MODELS_DIR
    from .methods import get_method, method_file

    models = Path(args.models).resolve() if args.models else SHIPPED_MODELS_DIR
    model_path = method_file(get_method("bicycle", monitor.METHOD), models)
    assert model_path is not None
    calibration_file = Path(args.calibration) if args.calibration else monitor.calibration_path(model_path)
    if not calibration_file.is_file():
        raise ConfigError(
            f"calibration {calibration_file} does not exist: run `cert-mppi calibrate monitor` first"
        )
    calibration = load_calibration(calibration_file, model_path)
    fault_episodes = args.fault_episodes if args.fault_episodes is not None else args.episodes
    if fault_episodes < 1:
        raise ConfigError(f"fault-episodes={fault_episodes!r} must be >= 1")
    out = Path(args.out) / "monitor"
    params = monitor.episode_params(
        out, args.samples, args.horizon, args.bicycle_duration, args.compile, args.models and models
    )
    first = int(args.first_seed)
    if not (0 <= first and first + max(args.episodes, fault_episodes) <= monitor.CALIBRATION_SEED0):
        raise ConfigError(
            f"first-seed={first!r}: the episodes must stay below the calibration seeds "
            f"({monitor.CALIBRATION_SEED0})"
        )
    episodes = {"nominal": list(range(first, first + args.episodes))}
    episodes |= {kind: list(range(first, first + fault_episodes)) for kind in monitor.FAULTS}
    if getattr(args, "report_only", False):  # evaluate the traces there are (e.g. another calibration)
        missing = [
            f"{kind} seed {seed}"
            for kind, seeds in episodes.items()
            for seed in seeds
            if not monitor.trace_path(out / "traces", kind, seed).is_file()
        ]
        if missing:
            raise ConfigError(
                f"--report-only: {len(missing)} of the {sum(map(len, episodes.values()))} episodes have no "
                f"trace in {out / 'traces'} (first: {missing[0]}); run without --report-only"
            )
    else:
        monitor.run_episodes(episodes, out, params, args.workers, args.backend)
    alphas = sorted(float(a) for a in calibration.thresholds)
    summary: dict[str, Any] = {
        "calibration": os.path.relpath(calibration_file),
        "calibration_data_sha256": calibration.data_sha256,
        "calibration_episodes": len(calibration.maxima),
        "alpha": calibration.alpha,
        "by_alpha": monitor.evaluate(calibration, out / "traces", episodes, alphas),
        "detection_by_effect": detection_by_effect(calibration, out / "traces", episodes),
        "oracle": oracle_detection(calibration, out / "traces", episodes),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json) + "\n")
    figure = plot_delay_vs_false_alarms(summary, out / "delay_vs_false_alarms.png")
    (out / "results.md").write_text(markdown(summary, figure, ["cert-mppi", *(args.argv or [])]))
    headline = summary["by_alpha"][f"{calibration.alpha:g}"]
    if args.json:
        print(json.dumps({"alpha": calibration.alpha, **headline}, indent=1, default=_json))
    else:
        print(markdown_table(headline, calibration.alpha))
        print(f"report: {out / 'results.md'}")
    return 0


def _json(value: Any) -> Any:
    if isinstance(value, tuple | np.ndarray):
        return list(value)
    if isinstance(value, np.floating | np.integer):
        return value.item()
    raise TypeError(type(value).__name__)


def detection_by_effect(calibration: Any, trace_dir: Path, episodes: dict[str, list[int]]) -> dict[str, Any]:
    """Detection rate at the calibration's alpha per fault and per bin of the fault's physical effect
    (:func:`monitor.fault_effect`, rad/s): a fault that barely changes the dynamics cannot be detected, and
    need not be."""
    from ..certify.prediction_test import OneStepPredictor, PredictionTest
    from ..plants import make_plant

    plant = make_plant("bicycle")
    test = PredictionTest(plant, OneStepPredictor(plant), calibration)
    out: dict[str, Any] = {}
    for kind in monitor.FAULTS:
        bins: dict[str, list[int]] = {}
        for seed in episodes.get(kind, []):
            trace = monitor.load_trace(trace_dir, kind, seed)
            onset = float(trace["onset"])
            effect = monitor.fault_effect(trace["times"], trace["effect"], onset)
            s = monitor.statistic_series(test, trace)
            detected = bool(np.any(s[trace["stamps"] >= onset - 1e-9] > test.threshold))
            for lo, hi in pairwise(EFFECT_BINS):
                if lo <= effect < hi:
                    bins.setdefault(f"[{lo:g}, {hi:g})", []).append(int(detected))
        out[kind] = {
            key: {"episodes": len(v), "detection_rate": float(np.mean(v))} for key, v in bins.items()
        }
    return out


def oracle_detection(calibration: Any, trace_dir: Path, episodes: dict[str, list[int]]) -> dict[str, Any]:
    """Per fault with a physical effect (the model's vehicle at the reported xi differs from the true one):
    the oracle's SNR (:func:`monitor.oracle_snr`) and its expected detection rate at the calibration's
    alpha, ``mean Phi(SNR - z_{1-alpha})``: what no test of the heading and speed could beat."""
    from scipy.stats import norm

    z = float(norm.ppf(1.0 - calibration.alpha))
    std, alpha = calibration.measurement_std, calibration.alpha
    out: dict[str, Any] = {}
    for kind in monitor.FAULTS:
        traces = [monitor.load_trace(trace_dir, kind, seed) for seed in episodes.get(kind, [])]
        snrs = [monitor.oracle_snr(trace, std) for trace in traces]
        if snrs and max(snrs) > 0:
            delays = np.array([monitor.oracle_delay(trace, std, alpha) for trace in traces])
            out[kind] = {
                "episodes": len(snrs),
                "median_snr": float(np.median(snrs)),
                "detection_rate": float(np.mean(norm.cdf(np.asarray(snrs) - z))),
                # inf (never reached) sorts last; JSON gets null for it
                "median_delay_s": _finite_or_none(float(np.median(delays))),
                "delay_le_1s_rate": float(np.mean(delays <= 1.0)),
            }
    return out


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def markdown_table(row: dict[str, Any], alpha: float) -> str:
    lines = [
        f"alpha = {alpha:g} per episode (threshold h = {row['threshold']:.4g})",
        "",
        "| kind | episodes | false-alarm rate [95 % CI] | detection rate [95 % CI] | median delay s [95 % CI] | "
        "median WARN delay s |",
        "|---|---|---|---|---|---|",
    ]
    for kind in monitor.KINDS:
        if kind not in row:
            continue
        r = row[kind]
        fa = f"{r['false_alarm_rate']:.3f} [{r['false_alarm_rate_ci95'][0]:.3f}, {r['false_alarm_rate_ci95'][1]:.3f}]"
        if kind == "nominal":
            lines.append(f"| {kind} | {r['episodes']} | {fa} | - | - | WARN rate {r['warn_rate']:.3f} |")
            continue
        det = f"{r['detection_rate']:.3f} [{r['detection_rate_ci95'][0]:.3f}, {r['detection_rate_ci95'][1]:.3f}]"
        lo, hi = r["median_delay_s_ci95"]
        delay = f"{r['median_delay_s']:.2f} [{lo:.2f}, {hi:.2f}]"
        lines.append(
            f"| {kind} | {r['episodes']} | {fa} | {det} | {delay} | {r['median_warn_delay_s']:.2f} |"
        )
    return "\n".join(lines)


def plot_delay_vs_false_alarms(summary: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_alpha = summary["by_alpha"]
    alphas = sorted(by_alpha, key=float)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for kind in monitor.FAULTS:
        fa = [by_alpha[a]["nominal"]["false_alarm_rate"] for a in alphas]
        delay = [by_alpha[a][kind]["median_delay_s"] for a in alphas]
        ax.plot(fa, delay, marker="o", label=kind)
    ax.plot([float(a) for a in alphas], [0] * len(alphas), "k|", markersize=10, label="alpha (target)")
    ax.set_xscale("symlog", linthresh=1e-3)
    ax.set_xlabel("measured false-alarm rate per nominal episode")
    ax.set_ylabel("median detection delay [s]")
    ax.set_title("Certificate monitor: delay against false alarms (alpha sweep)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def markdown(summary: dict[str, Any], figure: Path, command: list[str]) -> str:
    import shlex

    alpha = summary["alpha"]
    parts = [
        "# Certificate monitor: false alarms and detection delays",
        "",
        f"Command: `{shlex.join(command)}`; calibration `{summary['calibration']}` "
        f"({summary['calibration_episodes']} threshold episodes, data sha256 "
        f"{summary['calibration_data_sha256'][:16]}).",
        "",
        markdown_table(summary["by_alpha"][f"{alpha:g}"], alpha),
        "",
        "Detection rate by the fault's physical effect (largest 1 s mean yaw-rate change, rad/s):",
        "",
        "| fault | " + " | ".join(f"effect {b}" for b in _bins()) + " |",
        "|---|" + "---|" * len(_bins()),
    ]
    for kind, bins in summary["detection_by_effect"].items():
        cells = [
            f"{bins[b]['detection_rate']:.2f} ({bins[b]['episodes']})" if b in bins else "-" for b in _bins()
        ]
        parts.append(f"| {kind} | " + " | ".join(cells) + " |")
    if summary.get("oracle"):
        parts += [
            "",
            "An oracle that knows each fault's onset and exact effect, sees heading and speed with white odometry "
            "noise and no model error (`monitor.oracle_snr`; faults reported truthfully have no effect at the "
            "reported xi and are left out):",
            "",
            "| fault | episodes | oracle median SNR | oracle expected detection rate | "
            "oracle median delay s | oracle within 1 s |",
            "|---|---|---|---|---|---|",
        ]
        for kind, row in summary["oracle"].items():
            delay = row.get("median_delay_s")
            delay_text = "never" if delay is None else f"{delay:.2f}"
            parts.append(
                f"| {kind} | {row['episodes']} | {row['median_snr']:.1f} | {row['detection_rate']:.3f} | "
                f"{delay_text} | {row.get('delay_le_1s_rate', float('nan')):.2f} |"
            )
        parts += [
            "",
            "The oracle's delay: the earliest time after the onset at which its SNR on the measurements so far "
            "reaches z_{1-alpha}, where it detects with probability 1/2 knowing the onset "
            "(`monitor.oracle_delay`); no monitor that must also find the onset does better.",
        ]
    parts += ["", f"![delay against false alarms]({figure.name})", ""]
    return "\n".join(parts)


def _bins() -> list[str]:
    return [f"[{lo:g}, {hi:g})" for lo, hi in pairwise(EFFECT_BINS)]
