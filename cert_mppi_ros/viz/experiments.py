"""Figures of the experiment report (Figs. 2-4); the report module prepares the numbers."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _save(fig: plt.Figure, ax: plt.Axes, file: Path) -> Path:
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(file, dpi=120)
    plt.close(fig)
    return file


def plot_lateral_deviation(
    traces: dict[str, tuple[np.ndarray, np.ndarray]], drop_time: float, file: Path
) -> Path:
    """Fig. 2: ``{label: (times (T,), lateral deviation (T,) [m])}`` with the friction drop marked."""
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    for label, (times, lateral) in traces.items():
        ax.plot(times, lateral, label=label, lw=1.2)
    ax.axvline(drop_time, color="0.5", ls="--", lw=0.8)
    ax.text(drop_time + 0.1, ax.get_ylim()[1] * 0.9, "μ drop", color="0.4", fontsize=8)
    ax.set(
        xlabel="time (s)",
        ylabel="lateral deviation (m)",
        title=f"Double lane change, friction drop at t = {drop_time:g} s",
    )
    ax.legend(fontsize=8)
    return _save(fig, ax, file)


def plot_amplitude_sweep(
    curves: dict[str, tuple[list[float], list[float]]],
    gamma: float,
    file: Path,
    title: str = "Duffing q estimation vs disturbance",
) -> Path:
    """Fig. 3: ``{label: (a_w values, mean RMSE [m])}`` and the line ``gamma * a_w`` where it fits."""
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    amps: list[float] | np.ndarray
    for label, (amps, rmse) in curves.items():
        ax.plot(amps, rmse, marker="o", ms=3, label=label)
    top = ax.get_ylim()[1]
    if np.isfinite(gamma):
        amps = np.linspace(0, 1, 50)
        keep = gamma * amps <= top
        if keep.sum() > 1:  # a line only where it fits the axes (γ* a_w can be far above every curve)
            ax.plot(amps[keep], gamma * amps[keep], "k--", lw=0.8, label=f"γ* a_w (γ* = {gamma:.3g})")
        ax.set_ylim(0, top)
    ax.set(
        xlabel="disturbance amplitude a_w",
        ylabel="position RMSE (m)",
        title=title,
    )
    ax.legend(fontsize=8)
    return _save(fig, ax, file)


def plot_ablation_bars(labels: list[str], means: list[float], stds: list[float], file: Path) -> Path:
    """Fig. 4: mean (and std) tracking RMSE [m] per ablation variant."""
    fig, ax = plt.subplots(figsize=(6.5, 3.0))
    ax.barh(labels, means, xerr=stds, color="C3", alpha=0.8)
    for i, m in enumerate(means):
        ax.text(m, i + 0.3, f"{m:.3f}", va="center", fontsize=8)
    ax.set(xlabel="tracking RMSE, benchmark 1 (m)", title="Ablation")
    return _save(fig, ax, file)
