r"""Bundle confinement (paper Section III-A): an environment-conditioned lifting and its fibers.

The lifting is an encoder/decoder pair on the modelled coordinates ``y`` (B, n) of
:meth:`~cert_mppi_ros.neural.features.Frame.coordinates` and the environment ``e`` (B, k) (the extrinsic
input scaled to [-1, 1]^k, :meth:`~cert_mppi_ros.neural.features.Frame.environment`)::

    encoder  z = Phi(y, e) = L y + E_theta(y, e)        (B, r), r >= n
    decoder  y = Psi(z)    = M z + D_theta(z)           (B, n)

with ``E_theta``, ``D_theta`` small ``tanh`` MLPs and ``L``, ``M`` linear skips. At initialization
``L = [I; 0]``, ``M = [I, 0]`` and the MLPs' output layers are zero, so an untrained lifting is the exact
embedding ``z = [y; 0]`` (reconstruction error zero); training then shapes the extra latent coordinates.

**The fiber.** The bundle is ``pi: Z -> E`` over the environment box ``E = [-1, 1]^k``; the fiber over ``e``
is the image of the encoder at that environment,

.. math:: \mathcal Z_e = \pi^{-1}(e) = \{\,\Phi(y, e) : y \in \mathbb R^n\,\} \subset \mathbb R^r,

an n-dimensional submanifold of the r-dimensional latent space (when Psi o Phi = id). The retraction
``rho_e(z) = Phi(Psi(z), e)`` maps any latent point onto ``Z_e``, and it fixes the fiber exactly when the
reconstruction ``Psi(Phi(y, e)) = y`` holds. We use the retraction residual

.. math:: d(z, \mathcal Z_e) \le \|z - \rho_e(z)\|

as the distance (an upper bound on the Euclidean distance to the fiber, zero exactly on it), so the
bundle loss of the paper is

.. math:: \mathcal L_{\mathrm{bundle}} = \frac1K\sum_k \|\hat z_k - \Phi(\Psi(\hat z_k), e_k)\|^2

over the predicted latent states ``z_k`` of a rollout (a mean rather than the paper's sum, so it does not
grow with the horizon; Theorem 1's ``delta_b^2`` is this mean at convergence). The reconstruction loss
``mean ||Psi(Phi(y, e)) - y||^2`` over the data makes the lifting invertible on its range.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import nn

from ..core.errors import ConfigError


def mlp(widths: Sequence[int], generator: torch.Generator, out_scale: float = 1.0) -> nn.Sequential:
    """``tanh`` MLP with the given layer widths (input first, output last), seeded initialization.

    Hidden layers use the PyTorch default uniform bounds; the output layer is scaled by ``out_scale``
    and its bias starts at zero.
    """
    layers: list[nn.Module] = []
    pairs = list(itertools.pairwise(widths))
    for i, (a, b) in enumerate(pairs):
        layer = nn.Linear(a, b)
        bound = 1.0 / float(a) ** 0.5
        with torch.no_grad():
            layer.weight.uniform_(-bound, bound, generator=generator)
            layer.bias.uniform_(-bound, bound, generator=generator)
            if i == len(pairs) - 1:
                layer.weight.mul_(out_scale)
                layer.bias.zero_()
        layers.append(layer)
        if i < len(pairs) - 1:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class BundleLift(nn.Module):
    """Encoder ``Phi(y, e)`` (B, r) and decoder ``Psi(z)`` (B, n) with the fiber retraction (see module doc).

    Parameters
    ----------
    coord_dim : n, the modelled coordinates
    env_dim : k, the environment (extrinsic input) dimension
    latent_dim : r >= n
    hidden : hidden widths of the encoder and decoder MLPs
    generator : seeded generator for the initialization
    """

    def __init__(
        self, coord_dim: int, env_dim: int, latent_dim: int, hidden: Sequence[int], generator: torch.Generator
    ) -> None:
        super().__init__()
        if latent_dim < coord_dim:
            raise ConfigError(f"latent_dim={latent_dim} must be >= the coordinate dimension {coord_dim}")
        self.coord_dim, self.env_dim, self.latent_dim = coord_dim, env_dim, latent_dim
        self.lift = nn.Linear(coord_dim, latent_dim, bias=False)
        self.project = nn.Linear(latent_dim, coord_dim, bias=False)
        with torch.no_grad():
            eye = torch.eye(latent_dim, coord_dim)
            self.lift.weight.copy_(eye)
            self.project.weight.copy_(eye.T)
        self.encoder_net = mlp((coord_dim + env_dim, *hidden, latent_dim), generator, out_scale=0.0)
        self.decoder_net = mlp((latent_dim, *hidden, coord_dim), generator, out_scale=0.0)

    def encode(self, coords: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``z = Phi(y, e)``: (B, n), (B, k) -> (B, r)."""
        return self.lift(coords) + self.encoder_net(torch.cat([coords, env], -1))

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """``y = Psi(z)``: (B, r) -> (B, n)."""
        return self.project(latent) + self.decoder_net(latent)

    def retract(self, latent: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``rho_e(z) = Phi(Psi(z), e)``, the point of the fiber ``Z_e`` the latent state maps to."""
        return self.encode(self.decode(latent), env)

    def fiber_distance(self, latent: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``||z - rho_e(z)||`` (B,), the distance to the fiber used by the bundle loss."""
        return (latent - self.retract(latent, env)).norm(dim=-1)

    def reconstruction_error(self, coords: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``||Psi(Phi(y, e)) - y||^2`` (B,)."""
        return (self.decode(self.encode(coords, env)) - coords).square().sum(-1)
