"""ICODE-MPPI (paper Section IV): sampling-based path tracking over any dynamics model.

One concern per module, after Nav2's MPPI controller: :mod:`.config` (settings), :mod:`.noise`
(perturbations), :mod:`.predictors` (motion models), :mod:`.critics` (cost terms), :mod:`.rollouts` (the
fused rollout step and a block of rollouts), :mod:`.compile` (its compiled form), :mod:`.workers` (blocks
in worker processes), :mod:`.optimizer` (the MPPI step and the controller), :mod:`.reference` (horizon
references), :mod:`.models` (named rollout models for the command line), :mod:`.metrics` (tracking
metrics). Pure torch/numpy, no rclpy.
"""

from __future__ import annotations

from .config import CostConfig, MppiConfig, default_config, default_cost
from .optimizer import (
    STATUS_DIVERGED,
    STATUS_NONFINITE_INPUT,
    STATUS_OK,
    STATUS_WORKER_FAILED,
    MppiController,
    MppiResult,
    mppi_update,
    mppi_weights,
)
from .predictors import ContinuousPredictor, DiscretePredictor, FixedExtrinsic, make_predictor, rollout
from .reference import PathReference, TimedReference, scenario_reference

__all__ = [
    "STATUS_DIVERGED",
    "STATUS_NONFINITE_INPUT",
    "STATUS_OK",
    "STATUS_WORKER_FAILED",
    "ContinuousPredictor",
    "CostConfig",
    "DiscretePredictor",
    "FixedExtrinsic",
    "MppiConfig",
    "MppiController",
    "MppiResult",
    "PathReference",
    "TimedReference",
    "default_config",
    "default_cost",
    "make_predictor",
    "mppi_update",
    "mppi_weights",
    "rollout",
    "scenario_reference",
]
