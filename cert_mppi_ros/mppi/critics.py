r"""The terms of the MPPI cost (8), one class per term, each adding its share into a cost tensor (M,).

.. math::

    J^{(m)} = \sum_{k=0}^{H-1} \Bigl(\|x^{(m)}_{k+1} - r_{k+1}\|_Q^2 + \|u^{(m)}_k - u_{\mathrm{ref}}\|_R^2\Bigr)\,dt
              + \|x^{(m)}_H - r_H\|_{Q_f}^2
              \;[+\; w\,\lambda_T \sum_k u_{\mathrm{nom},k}^T \Sigma_u^{-1}\,\delta u^{(m)}_k]

is the right-endpoint Riemann sum of the integral in (8) (the start state is common to all rollouts, so it
only shifts J) plus the terminal cost ``phi``. Errors of the ``angle_states`` are wrapped to [-pi, pi).
Weights are diagonal. Each ``__call__`` is a pure function of tensors (no branches on data), so it can be
fused into the compiled rollout step.

Layout: the rollout keeps batches column-wise, states (n, M) and controls (m, M) ("one column per
rollout"), so that every state component is a contiguous row the compiler can vectorize. The weighted sums
over the few rows are written as additions (:func:`weighted_square_sum`), not as a ``sum(0)`` reduction:
compiled, a reduction ends Inductor's loop over the rollouts, so a chunk of steps ran as one loop per
step with its values passed through buffers allocated at every call (docs/mppi.md).
"""

from __future__ import annotations

import math

import torch

from .config import CostConfig

TWO_PI = 2.0 * math.pi


def weighted_square_sum(error: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``sum_i w_i e_i^2`` (M,) over the rows of ``error`` (r, M) with weights (r, 1), as r - 1 additions."""
    terms = error * error * weights
    total = terms[0]
    for row in range(1, terms.shape[0]):
        total = total + terms[row]
    return total


class _StateError:
    def __init__(self, cost: CostConfig, dtype: torch.dtype) -> None:
        n = len(cost.state_weights)
        mask = torch.zeros(n, 1, dtype=dtype)
        for i in cost.angle_states:
            mask[i] = 1.0
        self.angle_mask = mask if cost.angle_states else None

    def error(self, state: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """``state - reference`` for states (n, M) and reference (n,), angles wrapped."""
        error = state - reference[:, None]
        if self.angle_mask is None:
            return error
        return error - self.angle_mask * (TWO_PI * torch.round(error * (1.0 / TWO_PI)))


class TrackingCritic(_StateError):
    """Adds ``dt ||x_{k+1} - r_{k+1}||_Q^2`` for states (n, M) and reference (n,) into cost (M,)."""

    def __init__(self, cost: CostConfig, dt: float, dtype: torch.dtype) -> None:
        super().__init__(cost, dtype)
        self.weights = (torch.tensor(cost.state_weights, dtype=dtype) * dt)[:, None]

    def __call__(self, cost: torch.Tensor, state: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        return cost + weighted_square_sum(self.error(state, reference), self.weights)


class ControlCritic:
    """Adds ``dt ||u_k - u_ref||_R^2`` for controls (m, M) into cost (M,)."""

    def __init__(self, cost: CostConfig, dt: float, dtype: torch.dtype) -> None:
        self.weights = (torch.tensor(cost.control_weights, dtype=dtype) * dt)[:, None]
        self.reference = (
            None
            if cost.control_reference is None
            else torch.tensor(cost.control_reference, dtype=dtype)[:, None]
        )

    def __call__(self, cost: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        if self.reference is not None:
            control = control - self.reference
        return cost + weighted_square_sum(control, self.weights)


class TerminalCritic(_StateError):
    """Adds ``phi(x_H) = ||x_H - r_H||_{Q_f}^2`` for final states (n, M) into cost (M,)."""

    def __init__(self, cost: CostConfig, dtype: torch.dtype) -> None:
        super().__init__(cost, dtype)
        self.weights = torch.tensor(cost.terminal_weights, dtype=dtype)[:, None]

    def __call__(self, cost: torch.Tensor, state: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        return cost + weighted_square_sum(self.error(state, reference), self.weights)


class PerturbationCritic:
    """Adds ``w lambda_T sum_k u_nom,k^T Sigma_u^{-1} (u_k - u_nom,k)`` (Williams et al. 2017) for the applied
    controls u (H, m, B) of a block of rollouts around the nominal sequence (H, m)."""

    def __init__(self, weight: float, temperature: float, sigma_inverse: torch.Tensor) -> None:
        self.scale = float(weight) * float(temperature)
        self.sigma_inverse = sigma_inverse

    def __call__(self, cost: torch.Tensor, nominal: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        projected = (nominal @ self.sigma_inverse).reshape(-1)  # (H m,)
        steps, m, batch = controls.shape
        applied = projected @ controls.reshape(steps * m, batch)  # one matrix-vector product
        return cost + self.scale * (applied - projected @ nominal.reshape(-1))
