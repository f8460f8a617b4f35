"""Settings of the ICODE-MPPI controller as frozen dataclasses that check themselves at construction.

:class:`MppiConfig` holds the sampler and optimizer settings (M, T, dt, Sigma_u, lambda_T, limits, seed,
integrator, execution); :class:`CostConfig` the weights of the cost (8). Every invalid value raises
:class:`~cert_mppi_ros.core.errors.ConfigError` naming the field, the value and what was expected, so the
hot loop never checks anything. Defaults for the two benchmarks come from :func:`default_config` and
:func:`default_cost`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.errors import ConfigError
from ..plants.benchmark import DEFAULT_HORIZON, DEFAULT_SAMPLES

INTEGRATORS = ("euler", "midpoint", "split-midpoint", "rk4", "discrete")
DTYPES = ("float32", "float64")


def _vector(name: str, value: object, length: int | None = None) -> tuple[float, ...]:
    """Coerce ``value`` to a tuple of finite floats (optionally of ``length``), or raise ConfigError."""
    try:
        array = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}={value!r} must be a sequence of numbers") from None
    if length is not None and array.shape != (length,):
        raise ConfigError(f"{name}={array.tolist()} must have {length} entries, got {array.size}")
    if not np.isfinite(array).all():
        raise ConfigError(f"{name}={array.tolist()} must be finite")
    return tuple(float(v) for v in array)


@dataclass(frozen=True)
class MppiConfig:
    r"""Sampler and optimizer settings of :class:`~cert_mppi_ros.mppi.optimizer.MppiController`.

    Attributes
    ----------
    noise_covariance : (m, m) nested sequence, the perturbation covariance ``Sigma_u`` of eq. (8)
        (symmetric positive definite; a diagonal one is sampled without a matrix product).
    control_low, control_high : (m,) hard box limits of every sampled and applied control.
    samples : M >= 1, rollouts per control step.
    horizon : T > 0 [s]; must be a whole number of ``dt`` steps (H = T / dt).
    dt : rollout step [s] (zero-order hold of the sampled controls).
    temperature : lambda_T > 0 of the weights ``exp(-(J - min J) / lambda_T)`` (eq. 9); with ``target_ess``
        it is only the scale of the perturbation cost (the information-theoretic term), not of the weights.
    target_ess : 0 (off: the weights use ``temperature``) or the fraction in (0, 1) of the M samples the
        effective sample size ``1 / sum w^2`` should be: each step the weights' temperature is the one that
        gives it (:func:`~cert_mppi_ros.mppi.optimizer.temperature_for_ess`), so the update never collapses
        onto one sample whatever the cost's scale.
    rate_limit : (m,) maximum |du/dt| [control unit / s] or None; a sampled sequence obeys
        ``|u_k - u_{k-1}| <= rate_limit * dt`` with ``u_{-1}`` the previous command.
    smoothing_window : 0 (off) or an odd window >= 5 of the Savitzky-Golay filter (quadratic) applied to
        the optimal sequence before it becomes the next warm start.
    include_nominal : make rollout 0 the warm-started nominal sequence itself (zero perturbation).
    safe_command : (m,) command returned with a flag when the input is not finite or every rollout
        diverged; None means zeros. Must lie inside the box limits.
    integrator : 'euler' | 'midpoint' | 'split-midpoint' | 'rk4' for continuous-time models; 'discrete'
        for a model's own ``step``. 'split-midpoint' integrates a model's ``nominal_derivative`` with the
        midpoint rule and its ``residual`` with Euler (one network call per step; see docs/mppi.md).
    seed : seed of the perturbation generator (the same seed gives the same commands).
    dtype : 'float32' (fast) or 'float64' of the rollouts.
    compile : fuse the rollout step: traced with ``make_fx``, columnized, compiled by Inductor (needs a C++
        compiler; seconds at construction).
    threads : torch intra-op threads to set at construction (process-wide), or None to leave them; must
        be None or 1 with ``workers > 1``.
    workers : rollout processes W >= 1; M must be a multiple of W. W = 1 rolls out in the calling process;
        W > 1 splits the rollouts into W column blocks: the calling process runs block 0 and W - 1 worker
        processes the others, each with one torch thread, on shared memory: one message per control step
        and worker, no OpenMP barrier per kernel. Each block draws its own perturbations from its own
        generator, so the same seed gives the same commands for the same W (and different ones for another
        W).
    keep_samples : how many sampled state trajectories to keep for inspection (0..M; -1 = all).
    prefetch_noise : draw the next control step's perturbations as soon as this step's rollouts are done,
        in a background thread (block 0) and in each worker process after its reply, so the draw overlaps
        the weighting and the time between control steps instead of delaying the next command (as Nav2's
        MPPI draws its noise in a thread). The draws and their order are those of a synchronous draw: the
        same seed gives bit-identical commands either way.
    """

    noise_covariance: tuple[tuple[float, ...], ...]
    control_low: tuple[float, ...]
    control_high: tuple[float, ...]
    samples: int = DEFAULT_SAMPLES
    horizon: float = DEFAULT_HORIZON
    dt: float = 0.02
    temperature: float = 1.0
    target_ess: float = 0.0
    rate_limit: tuple[float, ...] | None = None
    smoothing_window: int = 0
    include_nominal: bool = True
    safe_command: tuple[float, ...] | None = None
    integrator: str = "euler"
    seed: int = 0
    dtype: str = "float32"
    compile: bool = False
    threads: int | None = None
    workers: int = 1
    keep_samples: int = -1
    prefetch_noise: bool = True

    def __post_init__(self) -> None:
        if (
            isinstance(self.samples, bool)
            or not isinstance(self.samples, int | np.integer)
            or self.samples < 1
        ):
            raise ConfigError(f"samples={self.samples!r} must be an integer M >= 1")
        for name in ("horizon", "dt", "temperature"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}={value!r} must be a finite number > 0")
        ess = self.target_ess
        if not (isinstance(ess, int | float) and not isinstance(ess, bool) and 0.0 <= ess < 1.0):
            raise ConfigError(f"target_ess={ess!r} must be 0 (off) or a fraction in (0, 1) of the samples")
        steps = round(self.horizon / self.dt)
        if steps < 1 or abs(steps * self.dt - self.horizon) > 1e-9 * max(1.0, self.horizon):
            raise ConfigError(
                f"horizon={self.horizon!r} s must be a whole number (>= 1) of dt={self.dt!r} s steps"
            )
        low = _vector("control_low", self.control_low)
        m = len(low)
        if m < 1:
            raise ConfigError("control_low must have at least one entry")
        high = _vector("control_high", self.control_high, m)
        bad = [i for i in range(m) if not low[i] < high[i]]
        if bad:
            raise ConfigError(
                f"control limits contradict: control_low={list(low)} must be < control_high={list(high)} "
                f"(entry {bad[0]})"
            )
        cov = np.asarray(self.noise_covariance, dtype=float)
        if cov.shape != (m, m) or not np.isfinite(cov).all():
            raise ConfigError(
                f"noise_covariance must be a finite ({m}, {m}) matrix, got shape {cov.shape}: {cov.tolist()}"
            )
        if not np.allclose(cov, cov.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(cov).max()))):
            raise ConfigError(f"noise_covariance={cov.tolist()} must be symmetric")
        eig = np.linalg.eigvalsh(cov)
        if eig.min() <= 0:
            raise ConfigError(
                f"noise_covariance={cov.tolist()} must be positive definite (smallest eigenvalue {eig.min():.3g})"
            )
        rate = None if self.rate_limit is None else _vector("rate_limit", self.rate_limit, m)
        if rate is not None and min(rate) <= 0:
            raise ConfigError(f"rate_limit={list(rate)} must be > 0 per channel (or None for no limit)")
        safe = (0.0,) * m if self.safe_command is None else _vector("safe_command", self.safe_command, m)
        outside = [i for i in range(m) if not low[i] <= safe[i] <= high[i]]
        if outside:
            raise ConfigError(
                f"safe_command={list(safe)} must lie inside [control_low, control_high] "
                f"(entry {outside[0]}: [{low[outside[0]]}, {high[outside[0]]}])"
            )
        window = self.smoothing_window
        if not isinstance(window, int | np.integer) or (window != 0 and (window < 5 or window % 2 == 0)):
            raise ConfigError(f"smoothing_window={window!r} must be 0 (off) or an odd integer >= 5")
        if window > steps:
            raise ConfigError(f"smoothing_window={window} is longer than the horizon ({steps} steps)")
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"integrator={self.integrator!r} is unknown; expected one of {INTEGRATORS}")
        if self.dtype not in DTYPES:
            raise ConfigError(f"dtype={self.dtype!r} is unknown; expected one of {DTYPES}")
        if self.threads is not None and (not isinstance(self.threads, int | np.integer) or self.threads < 1):
            raise ConfigError(f"threads={self.threads!r} must be None or an integer >= 1")
        workers = self.workers
        if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 1:
            raise ConfigError(f"workers={workers!r} must be an integer >= 1")
        if self.samples % workers:
            raise ConfigError(f"samples={self.samples} must be a multiple of workers={workers}")
        if workers > 1 and self.threads not in (None, 1):
            raise ConfigError(
                f"threads={self.threads} with workers={workers}: every rollout process uses one torch thread; "
                "set threads to None or 1"
            )
        if not isinstance(self.prefetch_noise, bool | np.bool_):
            raise ConfigError(f"prefetch_noise={self.prefetch_noise!r} must be a bool")
        if not isinstance(self.seed, int | np.integer) or isinstance(self.seed, bool):
            raise ConfigError(f"seed={self.seed!r} must be an integer")
        keep = self.keep_samples
        if not isinstance(keep, int | np.integer) or keep < -1 or keep > self.samples:
            raise ConfigError(f"keep_samples={keep!r} must be -1 (all) or in [0, samples={self.samples}]")
        object.__setattr__(self, "samples", int(self.samples))
        object.__setattr__(self, "control_low", low)
        object.__setattr__(self, "control_high", high)
        object.__setattr__(self, "noise_covariance", tuple(tuple(float(v) for v in row) for row in cov))
        object.__setattr__(self, "rate_limit", rate)
        object.__setattr__(self, "safe_command", safe)
        object.__setattr__(self, "smoothing_window", int(window))
        object.__setattr__(self, "workers", int(workers))
        object.__setattr__(self, "keep_samples", int(self.samples if keep == -1 else keep))

    @property
    def steps(self) -> int:
        """Horizon length H in rollout steps."""
        return round(self.horizon / self.dt)

    @property
    def control_dim(self) -> int:
        return len(self.control_low)

    @classmethod
    def from_std(cls, noise_std: tuple[float, ...] | list[float], **kwargs: Any) -> MppiConfig:
        """Build a config with a diagonal ``Sigma_u = diag(noise_std^2)``."""
        std = _vector("noise_std", noise_std)
        if min(std) <= 0:
            raise ConfigError(f"noise_std={list(std)} must be > 0 per channel")
        cov = tuple(tuple(s * s if i == j else 0.0 for j in range(len(std))) for i, s in enumerate(std))
        return cls(noise_covariance=cov, **kwargs)


@dataclass(frozen=True)
class CostConfig:
    r"""Weights of the cost (8), ``J = sum_k (||x_{k+1} - r_{k+1}||_Q^2 + ||u_k||_R^2) dt + phi(x_H)``.

    Attributes
    ----------
    state_weights : (n,) diagonal of Q (>= 0).
    control_weights : (m,) diagonal of R (>= 0).
    terminal_weights : (n,) diagonal of Q_f in ``phi(x_H) = ||x_H - r_H||_{Q_f}^2`` (>= 0).
    angle_states : state indices whose error is wrapped to [-pi, pi) (the heading).
    control_reference : (m,) or None; R then penalizes ``u - control_reference`` (None = zeros).
    perturbation_weight : 0 (the paper's cost) or 1 to add the information-theoretic term
        ``lambda_T sum_k u_nom,k^T Sigma_u^-1 du_k`` of Williams et al. (2017) that pytorch_mppi adds.
    """

    state_weights: tuple[float, ...]
    control_weights: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    angle_states: tuple[int, ...] = field(default=())
    control_reference: tuple[float, ...] | None = None
    perturbation_weight: float = 0.0

    def __post_init__(self) -> None:
        q = _vector("state_weights", self.state_weights)
        n = len(q)
        r = _vector("control_weights", self.control_weights)
        qf = _vector("terminal_weights", self.terminal_weights, n)
        for name, values in (("state_weights", q), ("control_weights", r), ("terminal_weights", qf)):
            if min(values) < 0:
                raise ConfigError(f"{name}={list(values)} must be >= 0 (a diagonal PSD weight)")
        angles = tuple(int(i) for i in self.angle_states)
        if any(i < 0 or i >= n for i in angles):
            raise ConfigError(f"angle_states={list(angles)} must index the {n} states")
        ref = (
            None
            if self.control_reference is None
            else _vector("control_reference", self.control_reference, len(r))
        )
        if not (math.isfinite(self.perturbation_weight) and self.perturbation_weight >= 0):
            raise ConfigError(f"perturbation_weight={self.perturbation_weight!r} must be finite and >= 0")
        object.__setattr__(self, "state_weights", q)
        object.__setattr__(self, "control_weights", r)
        object.__setattr__(self, "terminal_weights", qf)
        object.__setattr__(self, "angle_states", angles)
        object.__setattr__(self, "control_reference", ref)
        object.__setattr__(self, "perturbation_weight", float(self.perturbation_weight))


def default_config(benchmark: str, **overrides: Any) -> MppiConfig:
    """The controller settings used by ``cert-mppi track`` and ``bench mppi`` for ``benchmark``.

    Sigma_u and the rate limit from the benchmark's record (``plants.benchmark``; bicycle: Sigma_u =
    diag(0.05 rad, 1.0 m/s^2)^2 at <= 0.8 rad/s and 8 m/s^3; Duffing: Sigma_u = 1.0^2), the control box
    from its plant, M and T from the record (the paper's 1500 and 2 s), lambda_T = 0.05, dt = 0.02 s, Euler
    rollouts, float32, eager. ``overrides`` replace any field (``noise_std=(...)`` for a diagonal Sigma_u,
    or ``noise_covariance``).
    """
    from ..plants import get_benchmark, make_plant

    record, plant = get_benchmark(benchmark), make_plant(benchmark)
    base: dict[str, Any] = dict(
        noise_std=record.mppi_noise_std,
        rate_limit=record.mppi_rate_limit,
        samples=record.mppi_samples,
        horizon=record.mppi_horizon,
        temperature=0.05,
        integrator="euler",
    )
    base.update(
        control_low=tuple(plant.control_low.tolist()), control_high=tuple(plant.control_high.tolist())
    )
    base.update(overrides)
    if "noise_covariance" in base:
        base.pop("noise_std", None)
        return MppiConfig(**base)
    return MppiConfig.from_std(**base)


def default_cost(benchmark: str) -> CostConfig:
    """The tracking cost of ``benchmark``: Q, R, Q_f and the wrapped states of its record
    (``plants.benchmark``; bicycle: Q = diag(4, 4, 2, 0.5), R = diag(2, 0.05), Q_f = diag(8, 8, 4, 1),
    heading wrapped; Duffing: Q = diag(20, 1), R = 0.02, Q_f = diag(20, 1))."""
    from ..plants import get_benchmark

    record = get_benchmark(benchmark)
    return CostConfig(
        state_weights=record.state_weights,
        control_weights=record.control_weights,
        terminal_weights=record.terminal_weights,
        angle_states=record.angle_states,
    )
