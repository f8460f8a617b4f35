"""Plots of MPPI tracking episodes (``cert-mppi track --plot``) and of the controller speed benchmark."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_tracking(episodes: dict[str, tuple[Any, Any]], file: str | Path, title: str = "") -> Path:
    """Plot ``{label: (TrackingScenario, EpisodeResult)}`` of one benchmark; returns the PNG path.

    Bicycle: path and trajectories, lateral deviation, steering command and compute time per controller
    call. Duffing: q against the reference, tracking error, control and compute time. Vertical dashed
    lines mark the extrinsic-schedule switches (the friction drop).
    """
    file = Path(file)
    first_scenario = next(iter(episodes.values()))[0]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5))
    (ax_xy, ax_err), (ax_u, ax_ms) = axes
    switches = first_scenario.extrinsic.times[1:]
    for index, (label, (scenario, result)) in enumerate(episodes.items()):
        color = f"C{index}"
        if scenario.path is not None:  # a path-tracking vehicle
            _, lateral = scenario.path.project(result.states[:, :2])
            if index == 0:
                ax_xy.plot(scenario.path.x, scenario.path.y, "k--", lw=1, label="reference")
            ax_xy.plot(result.states[:, 0], result.states[:, 1], color, lw=1.3, label=label)
            ax_err.plot(result.times, lateral, color, lw=1.2, label=label)
            ax_u.plot(result.times[:-1], result.controls[:, 0], color, lw=1.0, label=label)
        else:
            if index == 0:
                ax_xy.plot(result.times, result.reference[:, 0], "k--", lw=1, label="reference")
            ax_xy.plot(result.times, result.states[:, 0], color, lw=1.3, label=label)
            ax_err.plot(
                result.times, result.states[:, 0] - result.reference[:, 0], color, lw=1.2, label=label
            )
            ax_u.plot(result.times[:-1], result.controls[:, 0], color, lw=1.0, label=label)
        if len(result.compute_ms):
            ax_ms.plot(
                result.compute_ms,
                color,
                lw=0.8,
                label=f"{label} (median {np.median(result.compute_ms):.1f} ms)",
            )
    if first_scenario.path is not None:
        ax_xy.set(xlabel="x (m)", ylabel="y (m)", title="path")
        ax_err.set(xlabel="time (s)", ylabel="lateral deviation (m)", title="lateral deviation")
        ax_u.set(xlabel="time (s)", ylabel="steering angle (rad)", title="steering command")
    else:
        ax_xy.set(xlabel="time (s)", ylabel="q (m)", title="position")
        ax_err.set(xlabel="time (s)", ylabel="q - q_ref (m)", title="tracking error")
        ax_u.set(xlabel="time (s)", ylabel="u", title="control")
    ax_ms.set(
        xlabel="controller call",
        ylabel="compute time (ms)",
        title="compute time per control step",
        yscale="log",
    )
    for ax in (ax_err, ax_u):
        for t in switches:
            ax.axvline(t, color="0.5", ls="--", lw=0.8)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(file, dpi=110)
    plt.close(fig)
    return file


def plot_bench(samples_ms: dict[str, np.ndarray], file: str | Path, title: str = "") -> Path:
    """Histogram-like sorted plot of per-step times ``{label: (N,) ms}``; returns the PNG path."""
    file = Path(file)
    fig, ax = plt.subplots(figsize=(7, 4))
    for index, (label, ms) in enumerate(samples_ms.items()):
        ms = np.sort(np.asarray(ms, dtype=float))
        ax.plot(
            np.linspace(0, 100, len(ms)),
            ms,
            f"C{index}",
            lw=1.4,
            label=f"{label} (median {np.median(ms):.1f} ms)",
        )
    ax.axhline(8.3, color="0.4", ls="--", lw=0.8, label="8.3 ms goal")
    ax.axhline(20.0, color="C3", ls=":", lw=0.8, label="20 ms (50 Hz)")
    ax.set(
        xlabel="percentile", ylabel="ms per control step", yscale="log", title=title or "MPPI control step"
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(file, dpi=110)
    plt.close(fig)
    return file
