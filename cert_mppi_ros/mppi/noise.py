r"""Seeded Gaussian control perturbations ``du ~ N(0, Sigma_u)`` (eq. 8), drawn into a preallocated buffer.

The buffer is (W, H, m, M/W): W blocks of rollouts (one per worker), time-major and column-wise inside a
block, so the rollout step ``k`` of a block reads one contiguous (m, M/W) slab (one column per rollout).
The draws are made in the canonical (H, m, M) order and then split into blocks, so rollout ``j`` gets the
same perturbation whatever the number of blocks. A diagonal ``Sigma_u`` is applied as an element-wise scale; a full one
through its Cholesky factor ``L`` (``du = L z`` with ``z ~ N(0, I)``).
"""

from __future__ import annotations

import numpy as np
import torch

from ..core.errors import ConfigError


class GaussianNoise:
    """Perturbation generator with its own ``torch.Generator`` (reproducible from ``seed``).

    Parameters
    ----------
    covariance : (m, m) symmetric positive definite ``Sigma_u``
    samples, steps : M and H of the buffer
    seed : generator seed
    dtype : torch dtype of the draws
    zero_first : keep sample 0 (block 0, column 0) at zero (the warm-started nominal sequence is rollout 0)
    blocks : number W of rollout blocks (M must be a multiple)
    """

    def __init__(
        self,
        covariance: np.ndarray,
        samples: int,
        steps: int,
        seed: int,
        dtype: torch.dtype = torch.float32,
        zero_first: bool = True,
        blocks: int = 1,
    ) -> None:
        cov = np.asarray(covariance, dtype=float)
        m = cov.shape[0]
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ConfigError(f"noise covariance {cov.tolist()} is not positive definite") from None
        self.control_dim = m
        self.samples = int(samples)
        self.steps = int(steps)
        self.seed = int(seed)
        self.dtype = dtype
        self.zero_first = bool(zero_first)
        self.diagonal = bool(np.count_nonzero(cov - np.diag(np.diag(cov))) == 0)
        self.std = torch.as_tensor(np.sqrt(np.diag(cov)), dtype=dtype)[:, None]
        self.chol = torch.as_tensor(chol, dtype=dtype)
        self.inverse = torch.as_tensor(np.linalg.inv(cov), dtype=dtype)
        self.generator = torch.Generator().manual_seed(self.seed)
        if blocks < 1 or self.samples % blocks:
            raise ConfigError(f"samples={samples} must be a multiple of blocks={blocks}")
        self.blocks = int(blocks)
        self._standard = torch.empty(self.steps, m, self.samples, dtype=dtype)
        self._scaled = torch.empty_like(self._standard) if self.blocks > 1 else None

    def reset(self) -> None:
        """Restart the generator from ``seed``."""
        self.generator.manual_seed(self.seed)

    def sample(self, out: torch.Tensor) -> torch.Tensor:
        """Fill ``out`` (W, H, m, M/W) with fresh perturbations and return it."""
        torch.randn(self._standard.shape, generator=self.generator, dtype=self.dtype, out=self._standard)
        target = out[0] if self._scaled is None else self._scaled
        if self.diagonal:
            torch.mul(self._standard, self.std, out=target)
        else:
            torch.matmul(self.chol, self._standard, out=target)
        if self.zero_first:
            target[:, :, 0].zero_()
        if self._scaled is not None:
            H, m, M = target.shape
            out.copy_(target.view(H, m, self.blocks, M // self.blocks).permute(2, 0, 1, 3))
        return out
