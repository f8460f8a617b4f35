"""Plot of one recorded closed-loop episode (``cert-mppi demo``): trajectory, tracking and estimation error."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_episode(arrays: dict[str, Any], file: str | Path) -> Path:
    """``arrays`` from :func:`cert_mppi_ros.rostools.episode.summarize_bag`; writes and returns the PNG."""
    file = Path(file)
    times, states = arrays["times"], arrays["states"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    if arrays["benchmark"] == "bicycle":
        if "path" in arrays:
            axes[0].plot(arrays["path"][:, 0], arrays["path"][:, 1], "k--", lw=1, label="reference")
        axes[0].plot(states[:, 0], states[:, 1], "C3", lw=1.4, label="vehicle (true)")
        axes[0].set(xlabel="x (m)", ylabel="y (m)", title="double lane change")
        if "lateral" in arrays:
            axes[1].plot(times, arrays["lateral"], "C3")
        axes[1].set(xlabel="time (s)", ylabel="lateral deviation (m)", title="tracking")
        names = ("p_x (m)", "p_y (m)", "psi (rad)", "v (m/s)")
    else:
        axes[0].plot(times, states[:, 0], "C0", lw=1.4, label="q (true)")
        axes[0].set(xlabel="time (s)", ylabel="q (m)", title="Duffing")
        if "q_error" in arrays:
            axes[1].plot(times, arrays["q_error"], "C0")
        axes[1].set(xlabel="time (s)", ylabel="q - q_ref (m)", title="tracking")
        names = ("q (m)", "q_dot (m/s)")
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
