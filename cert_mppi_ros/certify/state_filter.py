r"""An acceptance certificate for the state EKF of a pose-frame Koopman model: one that a wrong model fails.

The lifted filter's certificate (:mod:`cert_mppi_ros.certify.certificate`, subject 'estimator') is a
property of ``(A, C)`` alone: with ``C = I`` every model passes, a deliberately unstable ``1.05 A``
included. What an estimator owes its user is an accurate, honest estimate, and that is a property of the
model **against data**. This certificate runs the filter the estimator node runs
(:class:`~cert_mppi_ros.koopman.state_filter.StateKalmanFilter`) over held-out trajectories the model was
not fitted on, with simulated measurements ``y = x + v``, ``v ~ N(0, diag(std^2))`` (seeded), and accepts
the model when, on that data,

1. every state's estimation RMSE is below its measurement noise std (the filter improves on the raw
   measurement, the reason to run it), and
2. the mean NIS is at most ``nis_factor`` (2) times its consistent value n (the filter's covariance is not
   over-confident by more than 2x, which the monitor's residual checks and the gates rely on).

It also records the largest RMS of the filter's residual ``||nu / scale||`` over windows of 1 to 200 steps
on that data; the certificate monitor watches the live residual against 1.5 times it
(:class:`EmpiricalResidualBound`): a measured bound, not a proved one, so the monitor fires when the
residual leaves what the held-out data showed.

It is an empirical acceptance test on the named data (content hash recorded), not a proof for other data;
``statement`` says so. A model with 1.05 A, or one of another benchmark, fails it (tests). Its numbers are
covered by the model's sha256 and the data's content hash, and :func:`certify_state_filter` recomputes them
bit for bit from the same data and seed.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..core.errors import ArtifactError, ConfigError
from ..data.dataset import Dataset
from ..koopman.model import KoopmanModel
from ..koopman.state_filter import StateKalmanFilter

FORMAT = "cert_mppi_ros.state_filter_certificate/1"
SUBJECT = "state-filter"
NIS_FACTOR = 2.0


@dataclass(frozen=True)
class StateFilterCertificate:
    """What :func:`certify_state_filter` measured and concluded (see ``statement``)."""

    feasible: bool
    statement: str
    system: dict[str, Any]
    data: dict[str, Any]
    measurement_std: list[float]
    estimation_rmse: dict[str, float]
    mean_nis: float
    nis_limit: float
    message: str
    residual_rms_max: dict[str, float] | None = None
    model_file: str | None = None
    model_sha256: str | None = None
    content_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "subject": SUBJECT, **asdict(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    def residual(self) -> EmpiricalResidualBound | None:
        """The monitor's bound on the filter's residual (None for an infeasible certificate or one without
        the recorded maxima)."""
        if not self.feasible or not self.residual_rms_max:
            return None
        return EmpiricalResidualBound({str(k): float(v) for k, v in self.residual_rms_max.items()})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StateFilterCertificate:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ArtifactError(f"state-filter certificate: format={got!r}, expected {FORMAT!r}")
        names = set(cls.__dataclass_fields__)
        try:
            return cls(**{k: v for k, v in data.items() if k in names})
        except TypeError as exc:
            raise ArtifactError(f"state-filter certificate: malformed ({exc})") from None


@dataclass(frozen=True)
class FilterStatistics:
    """What the state EKF did on held-out data: per-state RMSE (n,), mean NIS, trajectories and steps."""

    rmse: np.ndarray
    mean_nis: float
    trajectories: int
    steps: int
    residual_rms_max: dict[str, float]


def filter_statistics(
    model: KoopmanModel,
    data: str | Path,
    measurement_std: np.ndarray,
    trajectories: int,
    seed: int,
    first: int = 0,
    process_cov: np.ndarray | None = None,
) -> FilterStatistics:
    """Run :class:`~cert_mppi_ros.koopman.state_filter.StateKalmanFilter` (``process_cov``: default the
    model's) over ``trajectories`` trajectories from index ``first`` of ``data`` with measurements
    ``y = x + std * N(0, 1)`` drawn from ``seed``. ConfigError when the data does not fit the model."""
    dataset = Dataset(data)
    std = np.asarray(measurement_std, dtype=np.float64).reshape(-1)
    n = model.state_dim
    if dataset.benchmark != model.benchmark:
        raise ConfigError(f"data {str(data)!r} is {dataset.benchmark!r}, the model is {model.benchmark!r}")
    if abs(dataset.dt - model.dt) > 1e-12:
        raise ConfigError(f"data dt={dataset.dt} s differs from the model's dt={model.dt} s")
    if std.shape != (n,) or not (np.isfinite(std).all() and np.all(std > 0)):
        raise ConfigError(f"measurement_std={std.tolist()} must be {n} finite numbers > 0")
    if int(trajectories) < 1 or int(first) < 0:
        raise ConfigError(f"trajectories={trajectories!r} must be >= 1 and first={first!r} >= 0")
    rng = np.random.default_rng(seed)
    sq, nis, count, used, index = np.zeros(n), 0.0, 0, 0, -1
    window_max = dict.fromkeys(RESIDUAL_WINDOWS, 0.0)
    kf = StateKalmanFilter(model, process_cov=process_cov, measurement_cov=np.diag(std**2))
    angles = list(model.dictionary.angles)
    for shard in dataset.shards():
        for states, controls, extrinsic in zip(shard.states, shard.controls, shard.extrinsic, strict=True):
            index += 1
            if index < first:
                continue
            if used >= trajectories:
                break
            states = states.astype(np.float64)
            noisy = states + std * rng.standard_normal(states.shape)
            kf.reset(noisy[0])
            residuals = np.empty(len(controls))
            for k in range(len(controls)):
                w = model.disturbance(k * model.dt, extrinsic[k][None].astype(np.float64))[0]
                kf.predict(controls[k].astype(np.float64), w)
                estimate = kf.update(noisy[k + 1])
                error = estimate.state - states[k + 1]
                if angles:
                    error[angles] = (error[angles] + np.pi) % (2 * np.pi) - np.pi
                sq += error**2
                nis += estimate.nis
                residuals[k] = estimate.residual_norm
                count += 1
            _windowed_maxima(residuals, window_max)
            used += 1
        if used >= trajectories:
            break
    if count == 0:
        raise ConfigError(f"data {str(data)!r} has no trajectories from index {first}")
    maxima = {str(t): v for t, v in window_max.items()}
    return FilterStatistics(np.sqrt(sq / count), float(nis / count), used, count, maxima)


RESIDUAL_WINDOWS = (1, 5, 10, 25, 50, 100, 200)
RESIDUAL_MARGIN = 1.5


def _windowed_maxima(residuals: np.ndarray, maxima: dict[int, float]) -> None:
    """Update ``maxima[T]`` with the largest RMS of ``residuals`` over any T consecutive steps."""
    squares = np.concatenate([[0.0], np.cumsum(np.where(np.isfinite(residuals), residuals, np.inf) ** 2)])
    for t in maxima:
        if len(residuals) >= t:
            mean_sq = (squares[t:] - squares[:-t]) / t
            maxima[t] = max(maxima[t], float(np.sqrt(np.nanmax(mean_sq))))


@dataclass(frozen=True)
class EmpiricalResidualBound:
    """A bound on the RMS of the state filter's residual ``||nu / scale||`` over T consecutive updates:
    ``margin`` times the largest such RMS on the certificate's held-out data, for the largest recorded
    window <= T (the maximum over windows only falls as T grows, so this is the conservative choice).
    Measured, not proved: it says the live residual is larger than anything seen on the held-out data by
    ``margin``; the monitor's :class:`~cert_mppi_ros.certify.residual_watch.ResidualWatch` uses it like the
    lifted certificate's bound."""

    maxima: dict[str, float]
    margin: float = RESIDUAL_MARGIN
    label: ClassVar[str] = "1.5 x its held-out maximum"  # how the monitor names it

    def bound(self, window: int) -> float:
        if int(window) < 1:
            raise ConfigError(f"window={window!r} must be an integer >= 1")
        usable = [int(t) for t in self.maxima if int(t) <= int(window)]
        return float(self.margin * self.maxima[str(max(usable))])


CALIBRATION_SCALES = (1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0)


def calibrate_process_noise(
    model: KoopmanModel,
    data: str | Path,
    measurement_std: np.ndarray,
    trajectories: int = 8,
    seed: int = 1,
    first: int = 0,
    scales: tuple[float, ...] = CALIBRATION_SCALES,
) -> tuple[float, dict[str, float]]:
    """The factor ``c`` of the state filter's Q (:func:`~cert_mppi_ros.koopman.state_filter.state_process_cov`)
    whose mean NIS on the held-out ``data`` is closest to its consistent value n, from ``scales``; returns
    ``(c, {scale: mean NIS})``. Uses another noise seed than the certificate (default 1 vs 0)."""
    from ..koopman.state_filter import PROCESS_SCALE_KEY, state_process_cov

    q = state_process_cov(model) / float(model.metadata.get(PROCESS_SCALE_KEY, 1.0))  # the factor-1 Q
    table = {}
    for c in scales:
        stats = filter_statistics(model, data, measurement_std, trajectories, seed, first, process_cov=c * q)
        table[f"{c:g}"] = stats.mean_nis
    n = model.state_dim
    best = min(scales, key=lambda c: abs(table[f"{c:g}"] - n))
    return float(best), table


def certify_state_filter(
    model: KoopmanModel,
    data: str | Path,
    measurement_std: tuple[float, ...] | np.ndarray,
    trajectories: int = 16,
    seed: int = 0,
    nis_factor: float = NIS_FACTOR,
    first: int = 0,
) -> StateFilterCertificate:
    """Run the state EKF of ``model`` (its own Q and the R of ``measurement_std``) over ``trajectories``
    trajectories from index ``first`` of the dataset ``data`` (held out from the model's fit) with
    measurement noise ``measurement_std`` (n,) [state units] drawn from ``seed``, and decide (module
    docstring). ConfigError when the data does not fit the model (another benchmark, state size or dt)."""
    if not (np.isfinite(nis_factor) and nis_factor > 0):
        raise ConfigError(f"nis_factor={nis_factor!r} must be a finite number > 0")
    std = np.asarray(measurement_std, dtype=np.float64).reshape(-1)
    stats = filter_statistics(model, data, std, trajectories, seed, first)
    dataset = Dataset(data)
    n = model.state_dim
    rmse, mean_nis, used = stats.rmse, stats.mean_nis, stats.trajectories
    names = list(model.dictionary.state_names)
    limit = float(nis_factor) * n
    worse = [f"{name} {r:.4g} >= {s:.4g}" for name, r, s in zip(names, rmse, std, strict=True) if not r < s]
    problems = ([f"RMSE not below the measurement noise: {', '.join(worse)}"] if worse else []) + (
        [f"mean NIS {mean_nis:.4g} > {limit:g} (over-confident)"] if not mean_nis <= limit else []
    )
    feasible = not problems
    statement = (
        f"On trajectories [{first}, {first + used}) of the dataset with content hash {dataset.content_hash[:16]}... "
        f"(the model's held-out data), with measurements y = x + v, v ~ N(0, diag({std.tolist()}^2)) drawn "
        f"from seed {seed}, the extended Kalman filter on the state with this model's one-step map (Q from "
        "its training residuals times its calibrated factor, R = diag(std^2)) has every state's RMSE below "
        f"its noise std and mean NIS <= {limit:g} (= {nis_factor:g} n). An acceptance test on this data, not a "
        "proof for other data."
    )
    detail = ", ".join(f"{name} {r:.4g}" for name, r in zip(names, rmse, strict=True))
    message = (
        f"feasible: RMSE {detail}; mean NIS {mean_nis:.3g} (limit {limit:g})"
        if feasible
        else "infeasible: " + "; ".join(problems)
    )
    return StateFilterCertificate(
        feasible=feasible,
        statement=statement,
        system={
            "model": f"Koopman model ({'bilinear' if model.is_bilinear else 'linear'}, {model.frame.describe()})",
            "filter": "StateKalmanFilter (EKF on the state, Jacobian by central differences)",
            "inputs": "controls and extrinsic inputs of the data; w = " + model.disturbance_map.describe(),
            "outputs": "the state estimate " + str(names),
        },
        data={
            "path": str(dataset.path),
            "content_hash": dataset.content_hash,
            "manifest_sha256": dataset.manifest_hash,
            "first_trajectory": int(first),
            "trajectories": used,
            "steps": stats.steps,
            "seed": int(seed),
        },
        measurement_std=std.tolist(),
        estimation_rmse={name: float(r) for name, r in zip(names, rmse, strict=True)},
        mean_nis=float(mean_nis),
        nis_limit=limit,
        message=message,
        residual_rms_max=stats.residual_rms_max,
    )


def certificate_path(model_path: str | Path) -> Path:
    from .certificate import sidecar_path

    return sidecar_path(model_path, SUBJECT)


def write_state_filter_certificate(
    cert: StateFilterCertificate, model_path: str | Path, path: str | Path | None = None
) -> Path:
    """Bind ``cert`` to the model file (name, sha256) and its content (sha256) and write it beside it."""
    from .certificate import write_bound_certificate

    return write_bound_certificate(cert, model_path, SUBJECT, path)


def load_state_filter_certificate(path: str | Path, model_path: str | Path) -> StateFilterCertificate:
    """Read a certificate and check its content hash and that it is about ``model_path`` (ArtifactError)."""
    from .certificate import read_bound_json

    return StateFilterCertificate.from_dict(read_bound_json(path, model_path, "state-filter"))
