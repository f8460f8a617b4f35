r"""ControlSynth neural ODE (CSODE), paper eq. (3), with the sector condition of Assumption 1.

.. math::

    \dot z = A_\theta z + \Phi_\theta(z, \xi) + B_\theta \tilde u, \qquad
    \Phi_\theta(z, \xi) = m_\theta(z, s) - m_\theta(0, s)

on the latent state ``z = Phi(x, xi)`` of :class:`~cert_mppi_ros.neural.bundle.BundleLift`, with ``m_theta``
a ``tanh`` MLP and ``s`` the extrinsic features (xi enters the sub-network directly). Subtracting
``m_theta(0, s)`` makes ``Phi_theta(0, xi) = 0``, which the sector condition needs at ``z = 0``.

Assumption 1 (sector): ``Phi_theta(z, xi)^T [z - Phi_theta(z, xi) / kappa] >= 0`` for all (z, xi). Training adds
the scale-free hinge penalty ``mean(relu(-sigma / (||z||^2 + 1e-3)))`` of the sector margin
``sigma = Phi^T (z - Phi / kappa)`` over the predicted latent states and uniform samples of the state/xi box
(sigma is quadratic in z, so a squared hinge on sigma itself is too weak to remove small violations); after
training, :func:`sector_check` reports the worst violation on held-out data and on a dense box sample. The LMI Omega of eq. (4) is solved by
:func:`~cert_mppi_ros.certify.neural_lmi.solve_omega` from ``A_theta`` and ``kappa``.

An optional ``omega`` penalty (weight 0 in the shipped configurations unless stated) pushes ``A_theta``
towards feasibility of eq. (4) with ``P = I``: ``relu(lambda_max(Omega(I, lambda)) + margin)^2`` with a
trainable ``lambda > 0``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ..core.errors import ConfigError
from .bundle import mlp
from .latent import LatentODE
from .rollout import Windows

SECTOR_EPS = 1e-3  # [latent units^2] regularizes the relative sector margin near z = 0


class CSODE(LatentODE):
    """CSODE of eq. (3) on a bundle lifting; see the module docstring.

    Parameters
    ----------
    benchmark : 'bicycle' or 'duffing'
    latent_dim : r
    hidden : hidden widths of ``m_theta``
    lift_hidden : hidden widths of the encoder/decoder
    kappa : sector bound kappa > 0 of Assumption 1
    seed : initialization seed
    omega_margin : eigenvalue margin of the optional omega penalty
    """

    kind = "csode"

    def __init__(
        self,
        benchmark: str,
        latent_dim: int = 8,
        hidden: Sequence[int] = (32, 32),
        lift_hidden: Sequence[int] = (32,),
        kappa: float = 1.0,
        seed: int = 0,
        omega_margin: float = 0.05,
    ) -> None:
        super().__init__(benchmark, latent_dim, lift_hidden, seed)
        if not (np.isfinite(kappa) and kappa > 0):
            raise ConfigError(f"kappa={kappa!r} must be a finite number > 0")
        self.kappa = float(kappa)
        self.hidden = tuple(int(h) for h in hidden)
        self.omega_margin = float(omega_margin)
        r, q = self.latent_dim, self.frame.extrinsic_feature_dim
        self.A = nn.Parameter(0.05 * torch.randn(r, r, generator=self.generator))
        self.phi_net = mlp((r + q, *self.hidden, r), self.generator, out_scale=0.1)
        self.log_lambda = nn.Parameter(torch.zeros(()))

    def nonlinearity(self, latent: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``Phi_theta(z, xi)`` (B, r), zero at z = 0."""
        zero = torch.zeros_like(latent)
        both = self.phi_net(torch.cat([torch.cat([latent, s], -1), torch.cat([zero, s], -1)], 0))
        return both[: len(latent)] - both[len(latent) :]

    def sector_margin(self, latent: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``sigma = Phi^T (z - Phi / kappa)`` (B,): Assumption 1 holds at a point iff sigma >= 0."""
        phi = self.nonlinearity(latent, s)
        return (phi * (latent - phi / self.kappa)).sum(-1)

    def vector_field(self, latent: torch.Tensor, ufeat: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return latent @ self.A.T + self.nonlinearity(latent, s) + ufeat @ self.B.T

    def omega_identity(self) -> torch.Tensor:
        """Omega of eq. (4) at P = I and the trainable lambda (2r, 2r), differentiable."""
        from ..certify.neural_lmi import omega_matrix

        return omega_matrix(self.A, torch.eye(self.latent_dim), torch.exp(self.log_lambda), self.kappa)

    def structure_terms(self, latent: torch.Tensor, s: torch.Tensor) -> dict[str, torch.Tensor]:
        relative = self.sector_margin(latent, s) / (latent.square().sum(-1) + SECTOR_EPS)
        sector = torch.relu(-relative).mean()
        omega = torch.relu(torch.linalg.eigvalsh(self.omega_identity())[-1] + self.omega_margin).square()
        return {"sector": sector, "omega": omega}

    def architecture(self) -> dict[str, Any]:
        return {
            "latent_dim": self.latent_dim,
            "hidden": list(self.hidden),
            "lift_hidden": list(self.lift_hidden),
            "kappa": self.kappa,
            "seed": self.seed,
            "omega_margin": self.omega_margin,
        }


def sector_check(
    model: CSODE, windows: Windows, dt: float, box_samples: int = 100_000, seed: int = 0
) -> dict[str, float]:
    """Check Assumption 1 after training on held-out rollouts and on a dense sample of the state/xi box.

    Returns the worst (most negative) sector margin ``sigma``, the fraction of points with ``sigma < 0`` and
    the worst violation normalized by ``||z||^2`` (scale-free), for both point sets.
    """
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        latent = model.latent_rollout(
            windows.time0, windows.states[:, 0], windows.controls, windows.extrinsic, dt
        )
        horizon = windows.controls.shape[1]
        times = windows.time0.unsqueeze(1) + dt * torch.arange(1, horizon + 1, dtype=windows.time0.dtype)
        s = model.frame.extrinsic_features(times, windows.extrinsic).reshape(
            -1, model.frame.extrinsic_feature_dim
        )
        data_z = latent[:, 1:].reshape(-1, model.latent_dim)
        coords, env, box_s = model.box_samples(box_samples, generator)
        box_z = model.lift.encode(coords, env)
        out: dict[str, float] = {}
        for name, z, feats in (("heldout", data_z, s), ("box", box_z, box_s)):
            sigma = model.sector_margin(z, feats)
            ratio = sigma / z.square().sum(-1).clamp_min(1e-12)
            out[f"{name}_points"] = int(len(z))
            out[f"{name}_worst_margin"] = float(sigma.min())
            out[f"{name}_worst_relative_margin"] = float(ratio.min())
            out[f"{name}_violation_fraction"] = float((sigma < 0).double().mean())
        return out
