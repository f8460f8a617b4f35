"""Tracking metrics of a closed-loop episode (numbers only; plots live in :mod:`cert_mppi_ros.viz`).

Bicycle: lateral deviation ``e_lat`` is the signed distance to the path (closest-point projection), over
every plant sample; ``steering_rate_mean`` is ``sum |delta_{i+1} - delta_i| / duration`` [rad/s], the mean
absolute steering rate of the applied (held) commands. Duffing: ``e = q - q_ref``; ``control_rate_mean``
likewise for ``u``; ``control_power`` is ``mean(u^2)``. Both: the controller's compute time per call.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..plants.scenario import TrackingScenario
from ..plants.simulate import EpisodeResult


def compute_stats(compute_ms: np.ndarray) -> dict[str, float]:
    """Median, 95th percentile, mean and maximum of per-call compute times [ms]."""
    ms = np.asarray(compute_ms, dtype=float)
    if ms.size == 0:
        return {
            "compute_ms_median": float("nan"),
            "compute_ms_p95": float("nan"),
            "compute_ms_max": float("nan"),
        }
    return {
        "compute_ms_median": float(np.median(ms)),
        "compute_ms_p95": float(np.percentile(ms, 95)),
        "compute_ms_mean": float(ms.mean()),
        "compute_ms_max": float(ms.max()),
    }


def lateral_deviation(scenario: TrackingScenario, result: EpisodeResult) -> np.ndarray:
    """Signed lateral deviation (T+1,) [m] of the bicycle from ``scenario.path`` (left positive)."""
    if scenario.path is None:
        raise ValueError("lateral_deviation needs a bicycle scenario with a path")
    _, lateral = scenario.path.project(result.states[:, :2])
    return lateral


def ess_summary(effective_samples: list[float] | np.ndarray, samples: int) -> dict[str, float]:
    """Median, 10th percentile and minimum of the per-step effective sample size ``1 / sum w^2``, and the
    median as a fraction of M (``samples``); NaN without steps."""
    ess = np.asarray(effective_samples, dtype=float)
    if ess.size == 0:
        return {"ess_median": math.nan, "ess_p10": math.nan, "ess_min": math.nan, "ess_fraction": math.nan}
    median = float(np.median(ess))
    return {
        "ess_median": median,
        "ess_p10": float(np.percentile(ess, 10)),
        "ess_min": float(ess.min()),
        "ess_fraction": median / samples,
    }


def tracking_metrics(scenario: TrackingScenario, result: EpisodeResult) -> dict[str, Any]:
    """The metrics of the module docstring as a flat dict of floats."""
    duration = float(result.times[-1] - result.times[0])
    if scenario.path is not None:  # a path-tracking vehicle
        lateral = lateral_deviation(scenario, result)
        metrics: dict[str, Any] = {
            "lateral_rmse_m": float(np.sqrt(np.mean(lateral**2))),
            "lateral_max_m": float(np.abs(lateral).max()),
            "steering_rate_mean_rad_s": float(np.abs(np.diff(result.controls[:, 0])).sum() / duration),
            "speed_rmse_m_s": float(np.sqrt(np.mean((result.states[:, 3] - scenario.speed) ** 2))),
        }
    else:
        error = result.states[:, 0] - result.reference[:, 0]
        metrics = {
            "position_rmse_m": float(np.sqrt(np.mean(error**2))),
            "position_max_m": float(np.abs(error).max()),
            "control_rate_mean": float(np.abs(np.diff(result.controls[:, 0])).sum() / duration),
            "control_power": float(np.mean(result.controls[:, 0] ** 2)),
        }
    metrics.update(compute_stats(result.compute_ms))
    metrics["controller_calls"] = int(len(result.compute_ms))
    return metrics


class StepRecorder:
    """A closed-loop controller (:class:`~cert_mppi_ros.plants.simulate.Controller`) that forwards to an
    :class:`~cert_mppi_ros.mppi.MppiController` and records every step's ``statuses`` (status -> count),
    finite ``cost_variances`` and ``effective_samples`` (1 / sum w^2); ``on_step`` is called after each
    step (a progress bar's update, say). What ``cert-mppi track`` and the experiments' episodes report."""

    def __init__(self, controller: Any, on_step: Any = None) -> None:
        self.controller, self.on_step = controller, on_step
        self.statuses: dict[str, int] = {}
        self.cost_variances: list[float] = []
        self.effective_samples: list[float] = []

    def reset(self) -> None:
        self.controller.reset()

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        out = self.controller.command(time, state, extrinsic)
        result = self.controller.last_result
        self.statuses[result.status] = self.statuses.get(result.status, 0) + 1
        if math.isfinite(result.cost_variance):
            self.cost_variances.append(float(result.cost_variance))
        self.effective_samples.append(float(result.effective_samples))
        if self.on_step is not None:
            self.on_step()
        return out

    def summary(self) -> dict[str, Any]:
        """The cost variance's mean and median over the recorded steps, :func:`ess_summary` of them and the
        fraction of steps that were ok (the experiments' episode columns, in their order)."""
        variances = self.cost_variances
        return {
            "cost_variance_mean": float(np.mean(variances)) if variances else float("nan"),
            "cost_variance_median": float(np.median(variances)) if variances else float("nan"),
            **ess_summary(self.effective_samples, self.controller.config.samples),
            "steps_ok_fraction": self.statuses.get("ok", 0) / max(sum(self.statuses.values()), 1),
        }
