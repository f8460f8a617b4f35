r"""Vanilla neural ODE baseline: an unconstrained MLP vector field, ``dx/dt = S * MLP([phi_raw(x, u), s(t, xi)])``.

``phi_raw`` are the frame's raw inputs (bicycle: ``[sin psi, cos psi, v/10, delta/0.5, a/4]``, positions never
enter; Duffing: ``[q/2, q'/3, u/3]``), ``s`` the extrinsic features, ``S`` a fixed per-state output scale.
No structure, no certificate: the baseline the certified models are compared with. Integrated with
fixed-step RK4 at the data rate (:func:`~cert_mppi_ros.neural.rollout.rollout_continuous`);
implements ``ContinuousDynamics``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from ..plants import make_plant
from .bundle import mlp
from .features import make_frame
from .rollout import ContinuousRolloutMixin


class NeuralODE(ContinuousRolloutMixin, nn.Module):
    """Vanilla NODE on the physical state; ``derivative`` (B, n) like a plant.

    Parameters
    ----------
    benchmark : 'bicycle' or 'duffing'
    hidden : hidden widths of the ``tanh`` MLP
    seed : initialization seed
    """

    kind = "node"

    def __init__(self, benchmark: str, hidden: Sequence[int] = (64, 64), seed: int = 0) -> None:
        super().__init__()
        self.benchmark = benchmark
        self.plant = make_plant(benchmark)
        self.frame = make_frame(self.plant)
        self.hidden = tuple(int(h) for h in hidden)
        self.seed = int(seed)
        self.state_dim = self.plant.state_dim
        self.control_dim = self.plant.control_dim
        self.extrinsic_dim = self.plant.extrinsic_dim
        generator = torch.Generator().manual_seed(self.seed)
        widths = (self.frame.raw_input_dim + self.frame.extrinsic_feature_dim, *self.hidden, self.state_dim)
        self.net = mlp(widths, generator, out_scale=0.1)
        self.register_buffer("scale", torch.tensor(self.frame.node_output_scale, dtype=torch.float32))

    def derivative(
        self, time: torch.Tensor | float, state: torch.Tensor, control: torch.Tensor, extrinsic: torch.Tensor
    ) -> torch.Tensor:
        """``dx/dt`` (B, n) for state (B, n), control (B, m), extrinsic (B, k)."""
        features = torch.cat(
            [self.frame.raw_inputs(state, control), self.frame.extrinsic_features(time, extrinsic)], -1
        )
        return self.net(features) * self.scale

    def architecture(self) -> dict[str, Any]:
        return {"hidden": list(self.hidden), "seed": self.seed, "activation": "tanh"}
