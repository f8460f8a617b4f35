r"""Input-concomitant neural ODE (ICODE), paper eq. (5), with the common-P contraction LMIs.

.. math::

    \dot z = A_0 z + \sum_{j=1}^{q} s_j(\xi)\, N_j z + B_0 \tilde u + g_\theta(z, s)

on the bundle latent state ``z``, with ``s`` the extrinsic features in [-1, 1]^q (bicycle: scaled friction
and wind; Duffing: the forcing ``a_w cos(omega t)``), ``N_j`` learnable interaction matrices and
``g_theta`` a small ``tanh`` MLP. ``L = prod_i ||W_i||_2`` (with only the z-columns of the first layer) bounds
``||dg/dz||_2``, so :func:`~cert_mppi_ros.certify.neural_lmi.solve_contraction` can certify contraction over the
whole xi box from ``(A0, {N_j}, L)``.

Caveat (documented in docs/neural.md): the bicycle's control features ``u~`` depend on the decoded speed, so
``B0 u~`` also depends on ``z``; the certificate treats ``u~`` as the exogenous input signal (contraction of
the latent vector field for every fixed input signal ``u~(t)``).

The optional ``contraction`` training penalty (identity metric) is
``sum_v relu(lambda_max(sym A(v)) + L + c_target)^2`` over the vertices ``v``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ..certify.neural_lmi import ContractionCertificate, box_vertices, solve_contraction
from .bundle import mlp
from .latent import LatentODE


class ICODE(LatentODE):
    """ICODE of eq. (5) on a bundle lifting; see the module docstring.

    Parameters
    ----------
    benchmark : 'bicycle' or 'duffing'
    latent_dim : r
    hidden : hidden widths of ``g_theta``
    lift_hidden : hidden widths of the encoder/decoder
    seed : initialization seed
    contraction_target : ``c_target`` [1/s] of the optional contraction penalty
    """

    kind = "icode"

    def __init__(
        self,
        benchmark: str,
        latent_dim: int = 8,
        hidden: Sequence[int] = (32,),
        lift_hidden: Sequence[int] = (32,),
        seed: int = 0,
        contraction_target: float = 0.1,
    ) -> None:
        super().__init__(benchmark, latent_dim, lift_hidden, seed)
        r, q = self.latent_dim, self.frame.extrinsic_feature_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.contraction_target = float(contraction_target)
        self.A0 = nn.Parameter(0.05 * torch.randn(r, r, generator=self.generator))
        self.N = nn.Parameter(0.01 * torch.randn(q, r, r, generator=self.generator))
        self.g_net = mlp((r + q, *self.hidden, r), self.generator, out_scale=0.1)
        self.register_buffer("_vertices", torch.as_tensor(box_vertices(q), dtype=torch.float32))

    def vector_field(self, latent: torch.Tensor, ufeat: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        coupled = torch.einsum("qij,bj->bqi", self.N, latent)
        bilinear = (s.unsqueeze(-1) * coupled).sum(1)
        return latent @ self.A0.T + bilinear + ufeat @ self.B.T + self.g_net(torch.cat([latent, s], -1))

    def lipschitz_bound(self) -> torch.Tensor:
        """Upper bound on ``||dg/dz||_2`` (tanh is 1-Lipschitz): product of the layers' spectral norms."""
        linears = [m for m in self.g_net if isinstance(m, nn.Linear)]
        bound = torch.linalg.matrix_norm(linears[0].weight[:, : self.latent_dim], ord=2)
        for layer in linears[1:]:
            bound = bound * torch.linalg.matrix_norm(layer.weight, ord=2)
        return bound

    def vertex_matrices(self) -> torch.Tensor:
        """``A(v) = A0 + sum_j v_j N_j`` at the box vertices, (2^q, r, r)."""
        return self.A0 + torch.einsum("vq,qij->vij", self._vertices, self.N)

    def structure_terms(self, latent: torch.Tensor, s: torch.Tensor) -> dict[str, torch.Tensor]:
        del latent, s
        A = self.vertex_matrices()
        top = torch.linalg.eigvalsh(0.5 * (A + A.transpose(-1, -2)))[:, -1]
        excess = top + self.lipschitz_bound() + self.contraction_target
        return {"contraction": torch.relu(excess).square().sum()}

    def certificate(self, solver: str = "CLARABEL") -> ContractionCertificate:
        """Solve the contraction LMIs over the xi-box vertices for the current weights."""
        with torch.no_grad():
            return solve_contraction(
                self.A0.double().numpy(),
                self.N.double().numpy(),
                float(self.lipschitz_bound()),
                solver=solver,
            )

    def architecture(self) -> dict[str, Any]:
        return {
            "latent_dim": self.latent_dim,
            "hidden": list(self.hidden),
            "lift_hidden": list(self.lift_hidden),
            "seed": self.seed,
            "contraction_target": self.contraction_target,
        }


def interaction_spectrum(model: ICODE) -> dict[str, list[float]]:
    """Largest real part of the eigenvalues of A(v) at each vertex (diagnostic for the docs)."""
    with torch.no_grad():
        A = model.vertex_matrices().double().numpy()
    return {"vertex_max_real_eig": [float(np.linalg.eigvals(a).real.max()) for a in A]}
