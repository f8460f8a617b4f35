"""Training windows cut from datasets, batched multi-step rollouts, and prediction-error metrics.

A window is ``horizon`` consecutive samples of one trajectory: states (W, H+1, n), controls (W, H, m),
extrinsic (W, H, k) and the start time (W,) [s] (trajectories start at t = 0, so a window starting at
sample ``j`` starts at ``j * dt``; the Duffing disturbance depends on it). Every rollout integrates with
fixed-step RK4 at the data rate and zero-order hold on control and extrinsic input, as the dataset was made.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch

from ..core.dynamics import ContinuousDynamics, open_loop, rk4_rollout, rk4_step
from ..core.errors import ConfigError, DatasetError
from ..data.dataset import Dataset, Shard


class Windows(NamedTuple):
    """A batch of rollout windows (float32 tensors)."""

    time0: torch.Tensor  # (W,)
    states: torch.Tensor  # (W, H+1, n)
    controls: torch.Tensor  # (W, H, m)
    extrinsic: torch.Tensor  # (W, H, k)

    def __len__(self) -> int:
        return int(self.time0.shape[0])

    def select(self, index: torch.Tensor) -> Windows:
        return Windows(*(t[index] for t in self))

    @property
    def horizon(self) -> int:
        return int(self.controls.shape[1])


def cut_windows(shard: Shard, horizon: int, stride: int, dt: float) -> Windows:
    """All windows of ``horizon`` steps starting every ``stride`` samples of every trajectory of ``shard``."""
    if horizon < 1 or stride < 1:
        raise ConfigError(f"horizon={horizon!r} and stride={stride!r} must be integers >= 1")
    steps = shard.controls.shape[1]
    if horizon > steps:
        raise DatasetError(f"horizon={horizon} steps is longer than the trajectories ({steps} steps)")
    starts = np.arange(0, steps - horizon + 1, stride)
    offsets = np.arange(horizon + 1)
    states = shard.states[:, starts[:, None] + offsets]  # (S, J, H+1, n)
    controls = shard.controls[:, starts[:, None] + offsets[:-1]]
    extrinsic = shard.extrinsic[:, starts[:, None] + offsets[:-1]]
    count = states.shape[0] * states.shape[1]
    time0 = np.broadcast_to(starts * dt, states.shape[:2]).reshape(count)
    return Windows(
        torch.as_tensor(time0, dtype=torch.float32),
        torch.as_tensor(states.reshape(count, horizon + 1, -1), dtype=torch.float32),
        torch.as_tensor(controls.reshape(count, horizon, -1), dtype=torch.float32),
        torch.as_tensor(extrinsic.reshape(count, horizon, -1), dtype=torch.float32),
    )


def split_trajectories(shard: Shard, val_fraction: float, seed: int) -> tuple[Shard, Shard]:
    """Split ``shard`` by trajectory (never inside one) into (train, validation), seeded."""
    count = shard.states.shape[0]
    if not 0.0 < val_fraction < 1.0:
        raise ConfigError(f"val_fraction={val_fraction!r} must be in (0, 1)")
    n_val = int(round(val_fraction * count))
    if n_val < 1 or n_val >= count:
        raise DatasetError(
            f"cannot split {count} trajectories with val_fraction={val_fraction}: need >= 1 on each side"
        )
    order = np.random.default_rng(seed).permutation(count)
    val, train = np.sort(order[:n_val]), np.sort(order[n_val:])
    return Shard(*(a[train] for a in shard)), Shard(*(a[val] for a in shard))


def load_shard(dataset: Dataset, benchmark: str, max_trajectories: int | None = None) -> Shard:
    """Load a dataset's trajectories after checking it holds ``benchmark``."""
    if dataset.benchmark != benchmark:
        raise DatasetError(f"{dataset.path}: holds {dataset.benchmark!r} data, expected {benchmark!r}")
    return dataset.load(max_trajectories)


def rollout_continuous(
    model: ContinuousDynamics,
    time0: torch.Tensor,
    state0: torch.Tensor,
    controls: torch.Tensor,
    extrinsic: torch.Tensor,
    dt: float,
) -> torch.Tensor:
    """RK4 rollout of a continuous-time model: (B,), (B, n), (B, H, m), (B, H, k) -> (B, H+1, n)
    (:func:`cert_mppi_ros.core.dynamics.rk4_rollout` on tensors)."""
    return rk4_rollout(model, time0, state0, controls, extrinsic, dt)


Rollout = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, float], torch.Tensor]


def prediction_errors(
    rollout: Rollout, windows: Windows, dt: float, batch_size: int = 4096
) -> dict[str, list[float]]:
    """Per-state RMSE of a predictor on ``windows``, open loop from each window's first state.

    Returns ``{"one_step": (n,), "final": (n,), "mean": (n,)}``: the RMSE after one step, after the whole
    horizon, and averaged over steps 1..H, in the state's units (m, rad, m/s, ...).
    """
    # the float zeros become (n,) tensors at the first batch
    sq_one: torch.Tensor
    sq_final: torch.Tensor
    sq_mean: torch.Tensor
    sq_one, sq_final, sq_mean, count = 0.0, 0.0, 0.0, 0
    with torch.no_grad():
        for start in range(0, len(windows), batch_size):
            w = windows.select(torch.arange(start, min(start + batch_size, len(windows))))
            pred = rollout(w.time0, w.states[:, 0], w.controls, w.extrinsic, dt)
            err = (pred[:, 1:] - w.states[:, 1:]).double().square()
            if not torch.isfinite(err).all():
                err = torch.nan_to_num(err, nan=float("inf"))
            sq_one = sq_one + err[:, 0].sum(0)
            sq_final = sq_final + err[:, -1].sum(0)
            sq_mean = sq_mean + err.mean(1).sum(0)
            count += len(w)
    return {
        "one_step": (sq_one / count).sqrt().tolist(),
        "final": (sq_final / count).sqrt().tolist(),
        "mean": (sq_mean / count).sqrt().tolist(),
    }


class ContinuousRolloutMixin:
    """``rollout`` and the training hook ``forward_train`` of a model with a batched ``derivative``."""

    def rollout(
        self,
        time0: torch.Tensor,
        state0: torch.Tensor,
        controls: torch.Tensor,
        extrinsic: torch.Tensor,
        dt: float,
    ) -> torch.Tensor:
        """RK4 rollout (B, H+1, n) from state0 (B, n) under controls (B, H, m) and extrinsic (B, H, k)."""
        # the mixin's host class provides derivative and the dimensions of ContinuousDynamics
        return rollout_continuous(self, time0, state0, controls, extrinsic, dt)  # type: ignore[arg-type]

    _training_step: Callable | None = None  # the compiled RK4 step (compile_training_step)
    _training_dt: float | None = None

    def compile_training_step(self, dt: float) -> None:
        """Compile one RK4 step of the model (``torch.compile``, static shapes) for the training rollouts of
        :meth:`forward_train` while gradients are on; evaluation stays eager. Measured on a 2-core VM (bicycle
        residual, horizon 25): 2.35x faster forward + backward at batch 1024 for about 45 s of compilation
        per batch shape (docs/neural.md). Results agree with the eager step to float rounding."""

        def step(time: torch.Tensor, state: torch.Tensor, control: torch.Tensor, xi: torch.Tensor):
            return rk4_step(self, time, state, control, xi, dt)  # type: ignore[arg-type]

        self._training_step = torch.compile(step, dynamic=False)
        self._training_dt = float(dt)

    def forward_train(self, batch: Windows, dt: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training hook of :func:`~cert_mppi_ros.neural.training.fit`: the rollout and no extra terms."""
        if self._training_step is not None and torch.is_grad_enabled():
            if dt != self._training_dt:
                raise ConfigError(f"dt={dt!r}: the training step was compiled for dt={self._training_dt!r}")
            states = open_loop(
                self._training_step, batch.time0, batch.states[:, 0], batch.controls, batch.extrinsic, dt
            )
            return states, {}
        return self.rollout(batch.time0, batch.states[:, 0], batch.controls, batch.extrinsic, dt), {}
