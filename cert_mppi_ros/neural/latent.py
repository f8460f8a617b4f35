r"""Shared machinery of the latent neural ODEs (CSODE, eq. 3, and ICODE, eq. 5).

A latent model predicts by lifting the initial state, integrating the latent ODE with RK4 at the data rate
and decoding every sample::

    y_0 = coordinates(x_0; reference = x_0)        (features.Frame.coordinates)
    z_0 = Phi(y_0, e_0)                             (bundle.BundleLift.encode)
    z_{k+1} = RK4[ dz/dt = F(z, u~(Psi(z), u_k), s(t, xi_k)) ](z_k)
    x_k = from_coordinates(Psi(z_k); x_0)

``u~`` are the frame's control features (for the bicycle the known input transformation that needs the
speed, read from the decoded state) and ``s`` the extrinsic features. A subclass supplies the vector field
``F`` and its structural penalty (the sector condition for CSODE, contraction for ICODE).

These models are predictors, not ``ContinuousDynamics`` on ``x``: they implement ``DiscreteDynamics.step``
(lift, one RK4 step, decode) and :meth:`LatentODE.rollout` (stay in the latent space over the horizon).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ..core.dynamics import rk4_step
from ..core.errors import ConfigError
from ..plants import Plant, make_plant
from .bundle import BundleLift
from .features import Frame, make_frame
from .rollout import Windows, rollout_continuous


class _LatentField:
    """Adapter so :func:`~cert_mppi_ros.core.dynamics.rk4_step` integrates the latent ODE."""

    def __init__(self, model: LatentODE) -> None:
        self.model = model

    def derivative(self, time, state, control, extrinsic):
        return self.model.latent_derivative(time, state, control, extrinsic)


class LatentODE(nn.Module):
    """Base class of CSODE and ICODE: lifting, latent RK4 rollout, bundle and reconstruction losses.

    Parameters
    ----------
    benchmark : 'bicycle' or 'duffing'
    latent_dim : r, the latent dimension (>= the state dimension)
    lift_hidden : hidden widths of the encoder and decoder MLPs
    seed : seed of every weight initialization
    """

    kind = "latent"

    def __init__(self, benchmark: str, latent_dim: int, lift_hidden: Sequence[int], seed: int) -> None:
        super().__init__()
        self.benchmark = benchmark
        self.plant: Plant = make_plant(benchmark)
        self.frame: Frame = make_frame(self.plant)
        if int(latent_dim) < self.frame.state_dim:
            raise ConfigError(
                f"latent_dim={latent_dim!r} must be >= the state dimension {self.frame.state_dim}"
            )
        self.latent_dim = int(latent_dim)
        self.lift_hidden = tuple(int(h) for h in lift_hidden)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.state_dim = self.plant.state_dim
        self.control_dim = self.plant.control_dim
        self.extrinsic_dim = self.plant.extrinsic_dim
        self.lift = BundleLift(
            self.frame.state_dim, self.plant.extrinsic_dim, self.latent_dim, self.lift_hidden, self.generator
        )
        r, c = self.latent_dim, self.frame.control_feature_dim
        self.B = nn.Parameter(0.1 * torch.randn(r, c, generator=self.generator))
        self._field = _LatentField(self)

    # -- to be provided by subclasses -------------------------------------------------------------------
    def vector_field(self, latent: torch.Tensor, ufeat: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``dz/dt`` (B, r) from latent (B, r), control features (B, c), extrinsic features (B, q)."""
        raise NotImplementedError  # pragma: no cover

    def structure_terms(self, latent: torch.Tensor, s: torch.Tensor) -> dict[str, torch.Tensor]:
        """Unweighted structural penalties evaluated on latent points (P, r) with features (P, q)."""
        raise NotImplementedError  # pragma: no cover

    # -- shared ---------------------------------------------------------------------------------------
    def latent_derivative(
        self, time: torch.Tensor | float, latent: torch.Tensor, control: torch.Tensor, extrinsic: torch.Tensor
    ) -> torch.Tensor:
        coords = self.lift.decode(latent)
        ufeat = self.frame.control_features(coords, control)
        s = self.frame.extrinsic_features(time, extrinsic)
        return self.vector_field(latent, ufeat, s)

    def encode(self, state: torch.Tensor, reference: torch.Tensor, extrinsic: torch.Tensor) -> torch.Tensor:
        """Latent state (B, r) of state (B, n) in the frame of ``reference`` (B, n) under xi (B, k)."""
        return self.lift.encode(self.frame.coordinates(state, reference), self.frame.environment(extrinsic))

    def decode(self, latent: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """State (..., n) of latent (..., r) in the frame of ``reference`` (broadcastable, (..., n))."""
        return self.frame.from_coordinates(self.lift.decode(latent), reference)

    def latent_rollout(
        self,
        time0: torch.Tensor,
        state0: torch.Tensor,
        controls: torch.Tensor,
        extrinsic: torch.Tensor,
        dt: float,
    ) -> torch.Tensor:
        """Latent trajectory (B, H+1, r) from state0 (B, n), controls (B, H, m), extrinsic (B, H, k)."""
        z = self.encode(state0, state0, extrinsic[:, 0])
        # _LatentField has only the derivative rollout_continuous calls, not ContinuousDynamics' dimensions
        return rollout_continuous(self._field, time0, z, controls, extrinsic, dt)  # type: ignore[arg-type]

    def rollout(
        self,
        time0: torch.Tensor,
        state0: torch.Tensor,
        controls: torch.Tensor,
        extrinsic: torch.Tensor,
        dt: float,
    ) -> torch.Tensor:
        """Predicted states (B, H+1, n), open loop from state0 (B, n)."""
        latent = self.latent_rollout(time0, state0, controls, extrinsic, dt)
        return self.decode(latent, state0.unsqueeze(1))

    def step(
        self,
        time: torch.Tensor | float,
        state: torch.Tensor,
        control: torch.Tensor,
        extrinsic: torch.Tensor,
        dt: float,
    ) -> torch.Tensor:
        """``DiscreteDynamics.step``: lift ``state`` (B, n), one latent RK4 step of ``dt``, decode (B, n)."""
        z = self.encode(state, state, extrinsic)
        # _LatentField has only the derivative rk4_step calls, not ContinuousDynamics' dimensions
        z = rk4_step(self._field, time, z, control, extrinsic, dt)  # type: ignore[arg-type]
        return self.decode(z, state)

    def box_samples(
        self, count: int, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Uniform samples of the coordinate box and the extrinsic box: (coords (P, n), env (P, k), s (P, q)).

        ``s`` are the extrinsic features at a uniformly random time in [0, 2 pi / 1.2) s (the Duffing
        forcing phase; irrelevant to the bicycle).
        """
        low = torch.tensor(self.frame.coordinate_low)
        high = torch.tensor(self.frame.coordinate_high)
        coords = low + (high - low) * torch.rand(count, len(low), generator=generator)
        xlow = torch.as_tensor(self.plant.extrinsic_low, dtype=torch.float32)
        xhigh = torch.as_tensor(self.plant.extrinsic_high, dtype=torch.float32)
        xi = xlow + (xhigh - xlow) * torch.rand(count, len(xlow), generator=generator)
        time = torch.rand(count, generator=generator) * (2 * np.pi / 1.2)
        return coords, self.frame.environment(xi), self.frame.extrinsic_features(time, xi)

    def forward_train(self, batch: Windows, dt: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Predicted states (B, H+1, n) and the unweighted extra losses: ``reconstruction`` (data states),
        ``bundle`` (predicted latent states vs their fibers) and the subclass's structural terms."""
        latent = self.latent_rollout(batch.time0, batch.states[:, 0], batch.controls, batch.extrinsic, dt)
        reference = batch.states[:, :1]
        prediction = self.decode(latent, reference)
        horizon = batch.controls.shape[1]
        env = self.frame.environment(batch.extrinsic)  # (B, H, k); z_k is paired with xi_{k-1} for k >= 1
        coords = self.frame.coordinates(batch.states[:, 1:], reference)
        reconstruction = self.lift.reconstruction_error(coords, env).mean()
        bundle = self.lift.fiber_distance(latent[:, 1:], env).square().mean()
        times = batch.time0.unsqueeze(1) + dt * torch.arange(1, horizon + 1, dtype=batch.time0.dtype)
        s = self.frame.extrinsic_features(times, batch.extrinsic)
        points = latent[:, 1:].reshape(-1, self.latent_dim)
        box_coords, box_env, box_s = self.box_samples(min(len(points), 1024), self.generator)
        box_latent = self.lift.encode(box_coords, box_env)
        structure = self.structure_terms(
            torch.cat([points, box_latent]), torch.cat([s.reshape(len(points), -1), box_s])
        )
        return prediction, {"reconstruction": reconstruction, "bundle": bundle, **structure}

    @torch.no_grad()
    def bundle_loss(self, windows: Windows, dt: float, batch_size: int = 4096) -> float:
        """Mean squared fiber distance of the predicted latent states over ``windows`` (Theorem 1's delta_b^2)."""
        total, count = 0.0, 0
        for start in range(0, len(windows), batch_size):
            w = windows.select(torch.arange(start, min(start + batch_size, len(windows))))
            latent = self.latent_rollout(w.time0, w.states[:, 0], w.controls, w.extrinsic, dt)
            env = self.frame.environment(w.extrinsic)
            total += float(self.lift.fiber_distance(latent[:, 1:], env).square().sum())
            count += latent[:, 1:].shape[0] * latent[:, 1:].shape[1]
        return total / max(count, 1)
