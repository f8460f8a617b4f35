r"""Seeded Gaussian control perturbations ``du ~ N(0, Sigma_u)`` (eq. 8), drawn into a preallocated buffer.

Every rollout block (one per rollout process, ``MppiConfig.workers``) owns one generator and draws its
(H, m, B) perturbations itself, time-major and column-wise (one column per rollout), so the rollout step
``k`` reads one contiguous (m, B) slab and the W blocks draw in parallel. Block ``i`` of ``W`` is seeded by
:func:`block_seed`; the same seed and W give the same draws. A diagonal ``Sigma_u`` is applied as an
element-wise scale; a full one through its Cholesky factor ``L`` (``du = L z`` with ``z ~ N(0, I)``).
"""

from __future__ import annotations

import numpy as np
import torch

from ..core.errors import ConfigError


def block_seed(seed: int, index: int, blocks: int) -> int:
    """Generator seed of rollout block ``index`` of ``blocks``: ``seed`` itself with one block, else a
    SeedSequence child of ``(seed, blocks, index)`` (independent streams per block)."""
    if blocks == 1:
        return int(seed)
    return int(np.random.SeedSequence([int(seed) % 2**63, int(blocks), int(index)]).generate_state(1)[0])


class GaussianNoise:
    """Perturbation generator with its own ``torch.Generator`` (reproducible from ``seed``).

    Parameters
    ----------
    covariance : (m, m) symmetric positive definite ``Sigma_u``
    samples, steps : B (rollouts of the block) and H of the buffer
    seed : generator seed
    dtype : torch dtype of the draws
    zero_first : keep column 0 at zero (the warm-started nominal sequence is rollout 0)
    """

    def __init__(
        self,
        covariance: np.ndarray,
        samples: int,
        steps: int,
        seed: int,
        dtype: torch.dtype = torch.float32,
        zero_first: bool = True,
    ) -> None:
        cov = np.asarray(covariance, dtype=float)
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ConfigError(f"noise covariance {cov.tolist()} is not positive definite") from None
        if samples < 1 or steps < 1:
            raise ConfigError(f"samples={samples} and steps={steps} must be >= 1")
        self.control_dim = cov.shape[0]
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
        # standard normals before L z (a diagonal Sigma scales the draws in place)
        self._standard = (
            None if self.diagonal else torch.empty(self.steps, self.control_dim, self.samples, dtype=dtype)
        )

    def reset(self) -> None:
        """Restart the generator from ``seed``."""
        self.generator.manual_seed(self.seed)

    def sample(self, out: torch.Tensor) -> torch.Tensor:
        """Fill ``out`` (H, m, B) with fresh perturbations and return it (:meth:`draw`, then :meth:`shape`)."""
        self.draw(out)
        return self.shape(out)

    def draw(self, out: torch.Tensor) -> None:
        """The generator's next standard normals: into ``out`` (H, m, B) for a diagonal ``Sigma_u``, else into
        a private buffer. One serial kernel (no intra-op parallel region), so it can run in a background
        thread without starting a second OpenMP team beside the rollouts' (``MppiConfig.prefetch_noise``)."""
        target = out if self._standard is None else self._standard
        torch.randn(target.shape, generator=self.generator, dtype=self.dtype, out=target)

    def shape(self, out: torch.Tensor) -> torch.Tensor:
        """Turn the standard normals of the last :meth:`draw` into perturbations ``L z`` in ``out``."""
        if self._standard is None:
            out.mul_(self.std)
        else:
            torch.matmul(self.chol, self._standard, out=out)
        if self.zero_first:
            out[:, :, 0].zero_()
        return out
