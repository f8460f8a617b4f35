"""Plot of one recorded closed-loop episode (``cert-mppi demo``): trajectory, tracking and estimation error."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..plants.benchmark import get_benchmark


def plot_episode(arrays: dict[str, Any], file: str | Path) -> Path:
    """``arrays`` from :func:`cert_mppi_ros.rostools.episode.summarize_bag`; writes and returns the PNG."""
    file = Path(file)
    times, states = arrays["times"], arrays["states"]
    record = get_benchmark(arrays["benchmark"])
    plant = record.plant_type
    names = tuple(f"{n} ({u})" for n, u in zip(plant.state_names, plant.state_units, strict=True))
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    if record.tracks_path:  # a vehicle: its path in the plane and its lateral deviation
        x, y = record.position_states
        if "path" in arrays:
            axes[0].plot(arrays["path"][:, 0], arrays["path"][:, 1], "k--", lw=1, label="reference")
        axes[0].plot(states[:, x], states[:, y], "C3", lw=1.4, label="vehicle (true)")
        axes[0].set(xlabel=names[x], ylabel=names[y], title=f"{record.name}: path")
        if "lateral" in arrays:
            axes[1].plot(times, arrays["lateral"], "C3")
        axes[1].set(xlabel="time (s)", ylabel="lateral deviation (m)", title="tracking")
    else:  # a time-indexed reference: the first state over time and its tracking error
        axes[0].plot(times, states[:, 0], "C0", lw=1.4, label=f"{plant.state_names[0]} (true)")
        axes[0].set(xlabel="time (s)", ylabel=names[0], title=record.name)
        if "q_error" in arrays:
            axes[1].plot(times, arrays["q_error"], "C0")
        axes[1].set(xlabel="time (s)", ylabel=f"{plant.state_names[0]} - reference", title="tracking")
    if "estimate_error" in arrays:
        err = np.asarray(arrays["estimate_error"])
        for j in range(err.shape[1]):
            axes[2].plot(arrays["estimate_times"], err[:, j], lw=1, label=names[j])
        axes[2].legend(fontsize=8)
    axes[2].set(xlabel="time (s)", ylabel="estimate - true", title="estimator error")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(file, dpi=110)
    plt.close(fig)
    return file
