"""Plots of episodes for the CLI and the experiment reports."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def plot_episodes(episodes: dict, file: str | Path) -> Path:
    """Plot ``{benchmark: (scenario, EpisodeResult)}``: path and lateral error for the bicycle, q and the
    reference for Duffing. Returns the PNG path."""
    file = Path(file)
    fig, axes = plt.subplots(len(episodes), 2, figsize=(11, 3.6 * len(episodes)), squeeze=False)
    for row, (scenario, result) in zip(axes, episodes.values(), strict=True):
        if scenario.path is not None:  # a path-tracking vehicle
            path = scenario.path
            _, lateral = path.project(result.states[:, :2])
            row[0].plot(path.x, path.y, "k--", lw=1, label="reference")
            row[0].plot(result.states[:, 0], result.states[:, 1], "C3", lw=1.4, label="vehicle")
            row[0].set(xlabel="x (m)", ylabel="y (m)", title="double lane change")
            row[1].plot(result.times, lateral, "C3")
            row[1].set(xlabel="time (s)", ylabel="lateral deviation (m)", title="lateral deviation")
            drops = scenario.extrinsic.times[1:]
            for t in drops:
                row[1].axvline(t, color="0.5", ls="--", lw=0.8)
        else:
            row[0].plot(result.times, result.reference[:, 0], "k--", lw=1, label="reference")
            row[0].plot(result.times, result.states[:, 0], "C0", lw=1.4, label="q")
            row[0].set(xlabel="time (s)", ylabel="q (m)", title="Duffing position")
            row[1].plot(result.times, result.states[:, 0] - result.reference[:, 0], "C0")
            row[1].set(xlabel="time (s)", ylabel="q - q_ref (m)", title="tracking error")
        for ax in row:
            ax.grid(alpha=0.3)
        row[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(file, dpi=110)
    plt.close(fig)
    return file
