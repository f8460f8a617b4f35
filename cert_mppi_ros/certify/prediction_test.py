r"""The certificate monitor's sequential test: does the model MPPI rolls out still predict the vehicle?

At each odometry measurement ``x_k`` (stamp ``t_k``) the model ``F`` that MPPI rolls out (nominal plant +
ICODE residual) predicts it from the previous measurement, the command in force and the reported xi::

    e_k = err(x_k, RK4_F(x_{k-1}, u_{k-1}, xi_{k-1}; t_k - t_{k-1}))   plant.state_error: the vehicle frame
    C_i = sum of e_j over the window's steps up to i        (the drift of the measurements from the model)
    b_tau,k = least-squares slope of C_i against t_i over the steps within the last tau seconds   (d,)
    S_k = max over tau in ``windows_s`` and channels c of (b_tau,c / s_tau,c)^2   (s: calibrated scales)

This is a window-limited generalized likelihood-ratio statistic (Lai 1995; Willsky & Jones 1976) for a
change in the mean of the one-step error, with the window length and the channel maximized over. The
measurement noise ``n`` enters ``e_k`` as ``n_k - J n_{k-1}``, so the cumulative error ``C_i`` carries it as
white noise ``n_i`` (plus a constant, absorbed by the intercept) while a persistent model error (a stuck
friction estimate, an actuator that delivers less) is a slope: regressing ``C`` on time is the efficient
estimate of that slope, with a noise std of about ``sigma sqrt(12 / (N tau^2))`` over ``N`` samples (a sum of
the errors would only see the window's two end points). The scales ``s_tau`` are the RMS of ``b_tau`` on
nominal episodes, so the model error the residual network never removed is part of "nominal".

Optionally (a calibration with ``alternatives``) ``S_k`` also takes the bank statistic
``(max(z_a,tau, 0) / r_a,tau)^2``: the projection of the cumulative errors on the cumulative one-step
*signature* of an alternative vehicle a (friction halved, steering at 70 %; :func:`window_projections`).

Calibration (:func:`cert_mppi_ros.experiments.monitor.calibrate`, conformal): scales from a first group of
nominal episodes, the threshold from a second: for a false-alarm rate ``alpha`` per episode, ``h_alpha`` is
an order statistic of the ``n`` per-episode maxima of ``S`` (:func:`conformal_rank`). If a nominal episode is
exchangeable with the calibration episodes (same scenario distribution, length, odometry noise), P(it
alarms) <= alpha: on average over calibration draws for the split conformal rank (Vovk et al. 2005;
Angelopoulos & Bates 2023), or with probability ``confidence`` over the draw for the training-conditional
rank (Vovk 2012). It says nothing about longer
episodes, another odometry noise (the monitor WARNs when the odometry covariance differs from the
calibration's) or conditions outside the calibration distribution (WARN by the region check,
:meth:`PredictionTest.region_violation`).

Pure numpy/torch, no ROS: the monitor node (:mod:`cert_mppi_ros.nodes.certificate_monitor`) and the
offline experiment (:mod:`cert_mppi_ros.experiments.monitor`) use the same :class:`PredictionTest`.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import ArtifactError, ConfigError
from .rollout_model import Region

FORMAT = "cert_mppi_ros.monitor_calibration/1"
SUBJECT = "monitor"  # MODEL.monitor.cert.json beside the rollout model
DEFAULT_WINDOWS_S = (0.2, 0.5, 1.0, 2.0)
ALPHAS = (
    0.001,
    0.002,
    0.005,
    0.01,
    0.02,
    0.05,
    0.1,
    0.2,
)  # thresholds stored for the delay/false-alarm sweep
MAX_GAP_S = 0.5  # a measurement gap longer than this restarts the test (nothing to predict across it)
FULL_WINDOW = 0.8  # a window counts once its steps span this fraction of its length
MAX_STEP_S = 0.02  # the one-step prediction integrates in RK4 steps of at most this [s]
DEFAULT_BANK_WINDOWS_S = (1.0, 2.0, 4.0)


@dataclass(frozen=True)
class Alternative:
    """One alternative vehicle of the test's bank: the plant with its control scaled by ``control_scale``
    (m,) and its xi scaled by ``extrinsic_scale`` (k,) (e.g. friction halved: (1, 1), (0.5, 1)).

    Its *signature* at a step is how far its one-step prediction lands from the nominal plant's
    (:func:`alternative_signatures`); the bank statistic asks whether the measured errors follow it."""

    name: str
    control_scale: tuple[float, ...]
    extrinsic_scale: tuple[float, ...]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Alternative:
        return cls(
            str(data["name"]),
            tuple(float(v) for v in data["control_scale"]),
            tuple(float(v) for v in data["extrinsic_scale"]),
        )


def alternative_signatures(
    plant: Any,
    alternatives: Sequence[Alternative],
    states: np.ndarray,
    controls: np.ndarray,
    extrinsic: np.ndarray,
    dts: np.ndarray,
) -> np.ndarray:
    """(N, A, d) one-step signatures: ``plant.state_error(alternative's prediction, plant's prediction)``
    from ``states`` (N, n) under ``controls`` (N, m) and ``extrinsic`` (N, k) over ``dts`` (N,) [s] (one
    RK4 step each, numpy), for each of the A ``alternatives``."""
    from ..core.dynamics import rk4_step

    states = np.asarray(states, dtype=float)
    controls, extrinsic = np.asarray(controls, dtype=float), np.asarray(extrinsic, dtype=float)
    dts = np.asarray(dts, dtype=float).reshape(-1, 1)
    nominal = rk4_step(plant, 0.0, states, plant.clip_control(controls), extrinsic, dts)
    out = np.zeros((states.shape[0], len(alternatives), len(plant.error_names)))
    for a, alt in enumerate(alternatives):
        control = plant.clip_control(controls * np.asarray(alt.control_scale))
        moved = rk4_step(plant, 0.0, states, control, extrinsic * np.asarray(alt.extrinsic_scale), dts)
        out[:, a] = plant.state_error(moved, nominal)
    return out


def window_projections(
    stamps: np.ndarray,
    errors: np.ndarray,
    signatures: np.ndarray,
    now_s: float,
    windows_s: Sequence[float],
    noise_std: np.ndarray,
) -> np.ndarray:
    """(A, W) signed projections z of the cumulative one-step errors (N, d) on each alternative's
    cumulative signature (N, A, d) over the steps within the last tau seconds of ``now_s``: the GLR of a
    change to that alternative with an unknown size, ``z = <G, C>_R / |G|_R`` with centred cumulative sums
    and the channel weights ``R = diag(noise_std)^-2`` (d,). z is N(0, 1) for white measurement noise of
    that std and grows as sqrt(signal energy) when the vehicle follows the alternative; zero while a window
    fills (as :func:`window_drifts`) or when the signature has no energy."""
    weights = 1.0 / np.maximum(np.asarray(noise_std, dtype=float), 1e-12) ** 2
    out = np.zeros((signatures.shape[1], len(windows_s)))
    for w, tau in enumerate(windows_s):
        inside = stamps > now_s - tau - 1e-9
        if inside.sum() < 3 or now_s - stamps[inside][0] < FULL_WINDOW * tau - 1e-9:
            continue
        drift = np.cumsum(errors[inside], axis=0)
        drift -= drift.mean(axis=0)
        signature = np.cumsum(signatures[inside], axis=0)
        signature -= signature.mean(axis=0)
        energy = np.einsum("nad,nad,d->a", signature, signature, weights)
        inner = np.einsum("nad,nd,d->a", signature, drift, weights)
        out[:, w] = np.where(energy > 1e-12, inner / np.sqrt(np.maximum(energy, 1e-300)), 0.0)
    return out


def conformal_rank(n: int, alpha: float, confidence: float | None = None) -> int:
    """The rank (1-based, of ``n`` sorted calibration maxima) of the threshold for a false-alarm rate
    ``alpha`` per episode.

    ``confidence`` None: split conformal, ``ceil((n + 1)(1 - alpha))``: P(a new episode alarms) <= alpha,
    on average over the calibration draw (marginal validity). ``confidence`` in (0, 1), e.g. 0.9: the
    training-conditional rank, the smallest ``k`` with ``P(Binomial(n, 1 - alpha) >= k) <= 1 - confidence``:
    with probability >= ``confidence`` over the draw of the calibration episodes, the threshold's own
    false-alarm rate is <= alpha (its rate is Beta(n + 1 - k, k) distributed; Vovk 2012, "Conditional
    validity of inductive conformal predictors"). Raises :class:`ConfigError` when alpha or confidence is
    not in (0, 1) or ``n`` is too small for them (no finite threshold has the guarantee)."""
    if not (0.0 < alpha < 1.0):
        raise ConfigError(f"alpha={alpha!r} must be in (0, 1)")
    if confidence is None:
        rank = math.ceil((n + 1) * (1.0 - alpha))
        if n == 0 or rank > n:
            raise ConfigError(
                f"alpha={alpha:g} needs at least {math.ceil(1.0 / alpha) - 1} calibration episodes, got {n}"
            )
        return rank
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"confidence={confidence!r} must be in (0, 1) (or None: marginal)")
    from scipy.stats import binom

    ranks = np.arange(1, n + 1)
    valid = binom.sf(ranks - 1, n, 1.0 - alpha) <= 1.0 - confidence
    if n == 0 or not valid.any():
        needed = math.ceil(math.log(1.0 - confidence) / math.log(1.0 - alpha))
        raise ConfigError(
            f"alpha={alpha:g} at confidence {confidence:g} needs at least {needed} calibration episodes, "
            f"got {n}"
        )
    return int(ranks[valid][0])


def conformal_threshold(maxima: Sequence[float], alpha: float, confidence: float | None = None) -> float:
    """The threshold for a false-alarm rate ``alpha`` per episode: the :func:`conformal_rank`-th smallest
    of ``maxima`` (n,) (``confidence`` None: split conformal; else training-conditional at that
    confidence). Raises :class:`ConfigError` as :func:`conformal_rank` does, or on non-finite maxima."""
    values = np.sort(np.asarray(maxima, dtype=float).reshape(-1))
    rank = conformal_rank(values.size, alpha, confidence)
    if not np.isfinite(values).all():
        raise ConfigError("calibration maxima must be finite")
    return float(values[rank - 1])


@dataclass(frozen=True)
class MonitorCalibration:
    """The calibrated test of one rollout model (written beside it as ``MODEL.monitor.cert.json``).

    ``scales`` (W, d): RMS of the drift per window and error channel on the scale episodes;
    ``measurement_std`` (d,): the odometry noise std of the calibration episodes (per error channel);
    ``thresholds``: alpha (as text) -> h_alpha; ``maxima``: the per-episode maxima of S on the threshold
    episodes; ``alpha``: the default false-alarm rate per episode of ``episode_duration`` seconds;
    ``warn_factor``: the WARN level is the threshold of ``warn_factor * alpha`` (so a nominal episode
    reaches WARN with probability <= that, e.g. 0.1 for alpha = 0.01); ``confidence``: None for split
    conformal thresholds (rate <= alpha on average over calibration draws), else the probability over the
    calibration draw that each threshold's rate is <= its alpha (:func:`conformal_rank`).
    ``alternatives`` (A): the bank, ``bank_windows_s`` (Wb) its windows and ``bank_scales`` (A, Wb) the
    RMS of its projections' positive parts, max(z, 0), on the scale episodes (none: the drift alone).
    ``data_sha256`` hashes the calibration data (scales and maxima), ``command`` recomputes it.
    """

    benchmark: str
    model: str  # the rollout model's loader name (cert_mppi_ros.mppi.models)
    error_names: tuple[str, ...]
    windows_s: tuple[float, ...]
    scales: tuple[tuple[float, ...], ...]
    measurement_std: tuple[float, ...]
    thresholds: dict[str, float]
    maxima: tuple[float, ...]
    alpha: float
    warn_factor: float
    episode_duration: float
    region: Region
    scale_episodes: int
    seed: int
    data_sha256: str
    command: tuple[str, ...] = ()
    statement: str = ""
    scenario: dict[str, Any] = field(default_factory=dict)
    model_file: str = ""
    model_sha256: str | None = None
    content_sha256: str | None = None
    confidence: float | None = None
    alternatives: tuple[Alternative, ...] = ()
    bank_windows_s: tuple[float, ...] = ()
    bank_scales: tuple[tuple[float, ...], ...] = ()
    format: str = FORMAT

    @property
    def control_dim(self) -> int:
        from ..plants import get_benchmark

        return get_benchmark(self.benchmark).control_dim

    @property
    def extrinsic_dim(self) -> int:
        from ..plants import get_benchmark

        return get_benchmark(self.benchmark).extrinsic_dim

    def warn_alpha(self, alpha: float | None = None) -> float:
        """The false-alarm rate of the WARN level: ``warn_factor`` times ``alpha`` (at most 0.5)."""
        return min(0.5, self.warn_factor * (self.alpha if alpha is None else alpha))

    def threshold(self, alpha: float | None = None) -> float:
        """h_alpha for ``alpha`` (default: the calibration's): recomputed from the stored maxima."""
        return conformal_threshold(self.maxima, self.alpha if alpha is None else alpha, self.confidence)

    def to_json(self) -> str:
        data = asdict(self)
        data["region"] = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in data["region"].items()
        }
        return json.dumps(data, indent=1, sort_keys=True) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str | Path = "") -> MonitorCalibration:
        if data.get("format") != FORMAT:
            raise ArtifactError(f"{path}: format {data.get('format')!r} is not {FORMAT!r}")
        try:
            fields = {
                **data,
                "region": Region.from_dict(data["region"]),
                "error_names": tuple(data["error_names"]),
                "windows_s": tuple(float(w) for w in data["windows_s"]),
                "scales": tuple(tuple(float(v) for v in row) for row in data["scales"]),
                "measurement_std": tuple(float(v) for v in data["measurement_std"]),
                "maxima": tuple(float(v) for v in data["maxima"]),
                "thresholds": {str(k): float(v) for k, v in data["thresholds"].items()},
                "command": tuple(data.get("command", ())),
                "alternatives": tuple(Alternative.from_dict(a) for a in data.get("alternatives", ())),
                "bank_windows_s": tuple(float(w) for w in data.get("bank_windows_s", ())),
                "bank_scales": tuple(tuple(float(v) for v in row) for row in data.get("bank_scales", ())),
            }
            calibration = cls(**fields)
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"{path}: malformed monitor calibration ({exc!r})") from None
        calibration.validate(path)
        return calibration

    def validate(self, path: str | Path = "") -> None:
        """ArtifactError naming the field when the shapes or values are inconsistent."""
        scales = np.asarray(self.scales, dtype=float)
        d = len(self.error_names)
        if scales.shape != (len(self.windows_s), d) or not (np.isfinite(scales).all() and (scales > 0).all()):
            raise ArtifactError(f"{path}: scales must be ({len(self.windows_s)}, {d}) positive numbers")
        if len(self.measurement_std) != d or min(self.measurement_std, default=0) < 0:
            raise ArtifactError(
                f"{path}: measurement_std={list(self.measurement_std)} must be {d} numbers >= 0"
            )
        if not (0 < self.alpha < 1) or not (self.warn_factor >= 1):
            raise ArtifactError(
                f"{path}: alpha={self.alpha} must be in (0, 1) and warn_factor={self.warn_factor} >= 1"
            )
        shape = (len(self.alternatives), len(self.bank_windows_s))
        bank = np.asarray(self.bank_scales, dtype=float)
        if self.alternatives and (bank.shape != shape or not (np.isfinite(bank).all() and (bank > 0).all())):
            raise ArtifactError(f"{path}: bank_scales must be {shape} positive numbers")
        for alt in self.alternatives:
            if len(alt.control_scale) != self.control_dim or len(alt.extrinsic_scale) != self.extrinsic_dim:
                raise ArtifactError(
                    f"{path}: alternative {alt.name!r} must scale {self.control_dim} controls and "
                    f"{self.extrinsic_dim} extrinsic inputs"
                )
        if self.confidence is not None and not (0 < self.confidence < 1):
            raise ArtifactError(f"{path}: confidence={self.confidence} must be in (0, 1) or null")
        data_hash = calibration_data_hash(self.scales, self.maxima, self.bank_scales)
        if data_hash != self.data_sha256:
            raise ArtifactError(f"{path}: data_sha256 does not match the stored scales and maxima")
        for key, value in self.thresholds.items():
            expected = conformal_threshold(self.maxima, float(key), self.confidence)
            if abs(expected - value) > 1e-9 * max(1.0, abs(value)):
                raise ArtifactError(
                    f"{path}: threshold for alpha={key} does not follow from the stored maxima"
                )


def calibration_data_hash(scales: Any, maxima: Any, bank_scales: Any = ()) -> str:
    """sha256 of the calibration data (scales, per-episode maxima and, when there is a bank, its scales,
    as float64 bytes)."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(np.asarray(scales, dtype=np.float64)).tobytes())
    digest.update(np.ascontiguousarray(np.asarray(maxima, dtype=np.float64)).tobytes())
    if len(bank_scales):
        digest.update(np.ascontiguousarray(np.asarray(bank_scales, dtype=np.float64)).tobytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class TestValue:
    """One step of :class:`PredictionTest`: ``statistic`` S_k, its ``threshold`` h (ERROR above) and
    ``warn_threshold``, the window ``window_s`` and error channel ``channel`` that maximize it, the newest
    one-step ``error`` (d,) in the plant's error coordinates."""

    stamp_s: float
    statistic: float
    threshold: float
    warn_threshold: float
    window_s: float
    channel: str
    error: np.ndarray

    @property
    def level(self) -> str:
        if self.statistic > self.threshold:
            return "ERROR"
        return "WARN" if self.statistic > self.warn_threshold else "OK"


def window_drifts(
    stamps: np.ndarray, errors: np.ndarray, now_s: float, windows_s: Sequence[float]
) -> np.ndarray:
    """(W, d) least-squares slopes [error units/s] of the cumulative one-step errors (N, d) against their
    stamps (N,) [s], over the steps stamped within the last tau seconds of ``now_s``, per window tau (zero
    until a window spans :data:`FULL_WINDOW` of tau with at least 3 steps)."""
    out = np.zeros((len(windows_s), errors.shape[1]))
    for w, tau in enumerate(windows_s):
        inside = stamps > now_s - tau - 1e-9
        if inside.sum() < 3 or now_s - stamps[inside][0] < FULL_WINDOW * tau - 1e-9:
            continue  # a window still filling (start-up, after a gap): a slope of few samples is noise
        t = stamps[inside] - stamps[inside].mean()
        drift = np.cumsum(errors[inside], axis=0)
        out[w] = t @ (drift - drift.mean(axis=0)) / (t @ t)
    return out


class OneStepPredictor:
    """``predict(x, u, xi, dt)``: the continuous-time ``model`` (torch or numpy ``derivative``) integrated
    over ``dt`` seconds with RK4 in steps of at most :data:`MAX_STEP_S`, zero-order hold on u and xi."""

    def __init__(self, model: Any) -> None:
        if not callable(getattr(model, "derivative", None)):
            raise ConfigError(
                f"model {type(model).__name__!r} has no derivative(): the test needs a continuous-time model"
            )
        self.model = model

    def predict(self, state: np.ndarray, control: np.ndarray, extrinsic: np.ndarray, dt: float) -> np.ndarray:
        import torch

        from ..core.dynamics import rk4_step

        steps = max(1, math.ceil(dt / MAX_STEP_S - 1e-9))
        h = dt / steps
        with torch.inference_mode():
            x = torch.as_tensor(np.asarray(state, dtype=float)[None])
            u = torch.as_tensor(np.asarray(control, dtype=float)[None])
            w = torch.as_tensor(np.asarray(extrinsic, dtype=float)[None])
            for _ in range(steps):
                x = rk4_step(self.model, 0.0, x, u, w, h)
        return x[0].numpy().astype(float)


class PredictionTest:
    """The sequential test of the module docstring over a stream of measurements.

    ``plant`` gives ``state_error`` (and the bank's signatures); ``predictor`` a :class:`OneStepPredictor`
    of the rollout model; ``calibration`` the scales, bank and threshold (None: uncalibrated, what the
    calibration runs: ``scales`` (W, d) and ``bank_scales`` (A, Wb), default ones, the bank
    ``alternatives`` over ``bank_windows_s``, channel weights from ``noise_std`` (d,) in error
    coordinates, and no threshold); ``alpha`` overrides the calibration's false-alarm rate.
    """

    def __init__(
        self,
        plant: Any,
        predictor: OneStepPredictor,
        calibration: MonitorCalibration | None = None,
        alpha: float | None = None,
        windows_s: Sequence[float] = DEFAULT_WINDOWS_S,
        scales: np.ndarray | None = None,
        alternatives: Sequence[Alternative] = (),
        bank_windows_s: Sequence[float] = DEFAULT_BANK_WINDOWS_S,
        bank_scales: np.ndarray | None = None,
        noise_std: np.ndarray | None = None,
    ) -> None:
        self.plant = plant
        self.predictor = predictor
        self.calibration = calibration
        d = len(plant.error_names)
        if calibration is not None:
            self.windows_s = tuple(calibration.windows_s)
            self.scales = np.asarray(calibration.scales, dtype=float)
            self.alternatives = tuple(calibration.alternatives)
            self.bank_windows_s = tuple(calibration.bank_windows_s) if self.alternatives else ()
            bank: np.ndarray | None = np.asarray(calibration.bank_scales, dtype=float)
            self.noise_std = np.asarray(calibration.measurement_std, dtype=float)
        else:
            self.windows_s = tuple(float(w) for w in windows_s)
            self.scales = np.ones((len(self.windows_s), d)) if scales is None else np.asarray(scales, float)
            self.alternatives = tuple(alternatives)
            self.bank_windows_s = tuple(float(w) for w in bank_windows_s) if self.alternatives else ()
            bank = None if bank_scales is None else np.asarray(bank_scales, dtype=float)
            self.noise_std = np.ones(d) if noise_std is None else np.asarray(noise_std, dtype=float)
        if not self.windows_s or min(self.windows_s) <= 0 or min(self.bank_windows_s, default=1.0) <= 0:
            raise ConfigError(
                f"windows_s={list(self.windows_s)} and bank_windows_s={list(self.bank_windows_s)} must be "
                "positive durations [s]"
            )
        if self.scales.shape != (len(self.windows_s), d):
            raise ConfigError(f"scales: expected shape ({len(self.windows_s)}, {d}), got {self.scales.shape}")
        shape = (len(self.alternatives), len(self.bank_windows_s))
        self.bank_scales = np.ones(shape) if bank is None or not self.alternatives else bank.reshape(shape)
        if self.noise_std.shape != (d,):
            raise ConfigError(f"noise_std: expected {d} entries, got {self.noise_std.shape}")
        self.longest = max((*self.windows_s, *self.bank_windows_s))
        self.alpha = (calibration.alpha if alpha is None else float(alpha)) if calibration else math.nan
        if calibration is not None:
            self.threshold = calibration.threshold(alpha)
            self.warn_threshold = calibration.threshold(calibration.warn_alpha(self.alpha))
        else:
            self.threshold = self.warn_threshold = math.inf
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next measurement starts a fresh window."""
        self.previous: tuple[float, np.ndarray] | None = None  # (stamp [s], state) of the last measurement
        self.errors: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (stamp, error, signatures)
        self.steps = 0
        self.drifts = np.zeros_like(self.scales)  # the newest raw b (W, d) and z (A, Wb), before scaling
        self.projections = np.zeros_like(self.bank_scales)

    def noise_mismatch(self, measurement_std: np.ndarray, tolerance: float = 0.2) -> str:
        """Why the odometry noise std (d,) in error coordinates is not the calibration's ("" when every
        entry is within ``tolerance`` relative): the threshold only holds for the noise it was calibrated with."""
        if self.calibration is None:
            return ""
        std = np.asarray(measurement_std, dtype=float).reshape(-1)
        cal = np.asarray(self.calibration.measurement_std, dtype=float)
        if std.shape != cal.shape:
            return f"odometry noise has {std.size} entries, the calibration {cal.size}"
        if np.all(np.abs(std - cal) <= tolerance * np.maximum(cal, 1e-12)):
            return ""
        return f"odometry noise std {np.round(std, 4).tolist()} differs from the calibration's {list(cal)}"

    def update(
        self, stamp_s: float, state: np.ndarray, control: np.ndarray | None, extrinsic: np.ndarray | None
    ) -> TestValue | None:
        """Feed the measurement ``state`` (n,) at ``stamp_s`` [s] with the command ``control`` (m,) and the
        xi (k,) in force over the interval since the previous measurement (None: not known, the interval is
        not checked). Returns the test value once an interval was predicted, else None (the first
        measurement, after a gap over :data:`MAX_GAP_S`, unknown inputs; a stamp not after the previous
        one is ignored and keeps the previous anchor)."""
        state = np.asarray(state, dtype=float)
        value = None
        if self.previous is not None:
            t0, x0 = self.previous
            dt = stamp_s - t0
            if dt <= 0:
                return None  # out of order or repeated: keep the previous anchor
            if dt > MAX_GAP_S:
                self.errors.clear()
            elif control is not None and extrinsic is not None:
                u, w = np.asarray(control, dtype=float), np.asarray(extrinsic, dtype=float)
                predicted = self.predictor.predict(x0, u, w, dt)
                error = np.asarray(self.plant.state_error(state, predicted))
                value = self.push_error(stamp_s, error, self.signatures(x0[None], u[None], w[None], [dt])[0])
        self.previous = (stamp_s, state)
        return value

    def signatures(
        self,
        states: np.ndarray,
        controls: np.ndarray,
        extrinsic: np.ndarray,
        dts: Sequence[float] | np.ndarray,
    ) -> np.ndarray:
        """(N, A, d) the bank's one-step signatures (:func:`alternative_signatures`) for N intervals."""
        if not self.alternatives:
            return np.zeros((len(dts), 0, len(self.plant.error_names)))
        return alternative_signatures(
            self.plant, self.alternatives, states, controls, extrinsic, np.asarray(dts)
        )

    def push_error(
        self, stamp_s: float, error: np.ndarray, signatures: np.ndarray | None = None
    ) -> TestValue:
        """Add the one-step error (d,) of the interval ending at ``stamp_s`` (and the bank's signatures
        (A, d) of that interval) and return the test value (what :meth:`update` does after its prediction;
        the offline calibration replays recorded intervals)."""
        error = np.asarray(error, dtype=float)
        d = len(self.plant.error_names)
        signatures = (
            np.zeros((len(self.alternatives), d)) if signatures is None else np.asarray(signatures, float)
        )
        if not (np.isfinite(error).all() and np.isfinite(signatures).all()):
            self.steps += 1  # the model predicted inf/NaN: nothing it says can be trusted
            return TestValue(stamp_s, math.inf, self.threshold, self.warn_threshold, 0.0, "non-finite", error)
        self.errors.append((stamp_s, error, signatures))
        while self.errors and self.errors[0][0] <= stamp_s - self.longest - 1e-9:
            self.errors.popleft()
        self.steps += 1
        stamps = np.array([item[0] for item in self.errors])
        errors = np.stack([item[1] for item in self.errors])
        self.drifts = window_drifts(stamps, errors, stamp_s, self.windows_s)
        normalized = (self.drifts / self.scales) ** 2
        best, channel = np.unravel_index(int(np.argmax(normalized)), normalized.shape)
        statistic, window, name = (
            float(normalized[best, channel]),
            self.windows_s[best],
            self.plant.error_names[channel],
        )
        if self.alternatives:
            signed = np.stack([item[2] for item in self.errors])
            self.projections = window_projections(
                stamps, errors, signed, stamp_s, self.bank_windows_s, self.noise_std
            )
            bank = (np.maximum(self.projections, 0.0) / self.bank_scales) ** 2
            alt, w = np.unravel_index(int(np.argmax(bank)), bank.shape)
            if bank[alt, w] > statistic:
                statistic, window, name = (
                    float(bank[alt, w]),
                    self.bank_windows_s[w],
                    self.alternatives[alt].name,
                )
        return TestValue(stamp_s, statistic, self.threshold, self.warn_threshold, window, name, error)

    def region_violation(self, region: Region, state: np.ndarray, extrinsic: np.ndarray | None) -> str:
        """Why (state, xi) is outside ``region`` ("" when inside), e.g. ``"mu=0.15 < 0.3"``; the speed is
        the state entry named ``v`` (if the plant has one)."""
        names = getattr(self.plant, "extrinsic_names", ())
        reasons = []
        if extrinsic is not None:
            for i, value in enumerate(np.asarray(extrinsic, dtype=float)):
                name = names[i] if i < len(names) else f"xi[{i}]"
                if value < region.extrinsic_low[i] - 1e-9:
                    reasons.append(f"{name}={value:.3g} < {region.extrinsic_low[i]:g}")
                elif value > region.extrinsic_high[i] + 1e-9:
                    reasons.append(f"{name}={value:.3g} > {region.extrinsic_high[i]:g}")
        if "v" in self.plant.state_names:
            speed = float(state[self.plant.state_names.index("v")])
            if speed < region.speed_low - 1e-9 or speed > region.speed_high + 1e-9:
                reasons.append(f"speed={speed:.3g} m/s outside [{region.speed_low:g}, {region.speed_high:g}]")
        return "; ".join(reasons)


class PredictionWatch:
    """The monitor's online prediction check: a :class:`PredictionTest`, the region and noise checks, and
    the levels they give (ROS-free; the node feeds it measurements).

    ERROR: ``S_k > h_alpha`` (latched when ``latch``). WARN: ``S_k`` above ``h`` at ``warn_factor alpha``, the
    state or the reported xi outside the certified region, or an odometry noise other than the
    calibration's. ``error`` and ``warning`` are the messages ("" when none), ``values()`` the key-values for
    ``/diagnostics``.
    """

    def __init__(self, test: PredictionTest, region: Region | None, latch: bool = True) -> None:
        if test.calibration is None:
            raise ConfigError("PredictionWatch needs a calibrated PredictionTest")
        self.test = test
        self.region = region
        self.latch = latch
        self.error = ""
        self.region_reason = ""
        self.noise_reason = ""
        self.last: TestValue | None = None
        self.max_statistic = 0.0
        self.checked = 0
        self.skipped = 0  # measurements without a known command or xi for their interval

    def measurement(
        self,
        stamp_s: float,
        state: np.ndarray,
        control: np.ndarray | None,
        extrinsic: np.ndarray | None,
        measurement_std: np.ndarray | None = None,
    ) -> TestValue | None:
        """One odometry measurement ``state`` (n,) at ``stamp_s`` [s]; ``control`` and ``extrinsic``: the
        command and xi in force since the previous measurement (None: unknown); ``measurement_std`` (n,):
        the odometry's own noise std (from its covariance), checked against the calibration's."""
        plant = self.test.plant
        if measurement_std is not None:
            self.noise_reason = self.test.noise_mismatch(plant.error_std(measurement_std))
        if self.region is not None:
            self.region_reason = self.test.region_violation(self.region, state, extrinsic)
        first = self.test.previous is None
        value = self.test.update(stamp_s, state, control, extrinsic)
        if value is None:
            self.skipped += int(not first and (control is None or extrinsic is None))
            return None
        self.checked += 1
        self.last = value
        self.max_statistic = max(self.max_statistic, value.statistic)
        if value.level == "ERROR" and not self.error:
            assert self.test.calibration is not None  # __init__ refuses an uncalibrated test
            self.error = (
                f"model prediction test: S={value.statistic:.3g} > h={value.threshold:.3g} (alpha="
                f"{self.alpha:g} per {self.test.calibration.episode_duration:g} s episode; {value.channel} "
                f"drift over {value.window_s:g} s) at t={stamp_s:.2f} s: the rollout model no longer "
                "predicts the vehicle"
            )
        elif self.error and not self.latch and value.level != "ERROR":
            self.error = ""
        return value

    def measurement_ns(
        self, stamp_ns: int, state: np.ndarray, inputs: StampedInputs, covariance: np.ndarray | None
    ) -> TestValue | None:
        """:meth:`PredictionWatch.measurement` for a node: the stamp in ns, the command and xi looked up in
        ``inputs`` at the previous measurement's stamp, the noise std from the odometry ``covariance`` (n, n)
        (all zeros: the odometry does not say, the noise check is skipped)."""
        previous = self.test.previous
        control = extrinsic = None
        if previous is not None:
            control, extrinsic = inputs.in_force(int(round(previous[0] * 1e9)))
        std = None
        if covariance is not None and np.any(np.asarray(covariance) != 0):
            std = np.sqrt(np.clip(np.diag(np.asarray(covariance, dtype=float)), 0.0, None))
        return self.measurement(stamp_ns * 1e-9, state, control, extrinsic, std)

    def fresh(self) -> PredictionWatch:
        """A new watch with the same test, region and latch (nothing seen yet)."""
        test = PredictionTest(self.test.plant, self.test.predictor, self.test.calibration, self.test.alpha)
        return PredictionWatch(test, self.region, self.latch)

    @property
    def alpha(self) -> float:
        assert self.test.calibration is not None
        return self.test.alpha

    @property
    def warning(self) -> str:
        """Why the check is at WARN ("" when not)."""
        if self.region_reason:
            return f"outside the certified region: {self.region_reason}"
        if self.noise_reason:
            return f"prediction test not calibrated for this odometry: {self.noise_reason}"
        if self.last is not None and self.last.level == "WARN":
            return (
                f"model prediction test: S={self.last.statistic:.3g} above the warning level "
                f"{self.last.warn_threshold:.3g} ({self.last.channel} over {self.last.window_s:g} s)"
            )
        return ""

    def values(self) -> dict[str, object]:
        out: dict[str, object] = {
            "prediction_threshold": self.test.threshold,
            "prediction_alpha": self.alpha,
            "prediction_steps": self.checked,
            "prediction_max": self.max_statistic,
        }
        if self.last is not None:
            out.update(
                prediction_statistic=self.last.statistic,
                prediction_window_s=self.last.window_s,
                prediction_channel=self.last.channel,
            )
        if self.skipped:
            out["prediction_skipped"] = self.skipped
        return out


def load_calibration(path: str | Path, model_path: str | Path) -> MonitorCalibration:
    """Read a calibration and check it belongs to ``model_path`` (its sha256) and to itself (content
    sha256, data sha256, thresholds re-derived from the stored maxima); :class:`ArtifactError` otherwise."""
    from .certificate import read_bound_json

    return MonitorCalibration.from_dict(read_bound_json(path, model_path, "monitor calibration"), path)


class StampedInputs:
    """The commands and reported xi a monitor has received, by stamp [ns] (the newest ``keep`` of each),
    to look up what was in force over an interval (zero-order hold: the newest at or before its start)."""

    def __init__(self, keep: int = 500) -> None:
        self.commands: deque[tuple[int, np.ndarray]] = deque(maxlen=keep)
        self.extrinsic: deque[tuple[int, np.ndarray]] = deque(maxlen=keep)

    def add_command(self, stamp_ns: int, value: np.ndarray) -> None:
        _insert(self.commands, stamp_ns, value)

    def add_extrinsic(self, stamp_ns: int, value: np.ndarray) -> None:
        _insert(self.extrinsic, stamp_ns, value)

    def in_force(self, stamp_ns: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(command, xi) in force from ``stamp_ns`` on: the newest of each stamped at or before it (1 us
        tolerance), None when none is."""
        return _at(self.commands, stamp_ns), _at(self.extrinsic, stamp_ns)


def _insert(items: deque[tuple[int, np.ndarray]], stamp_ns: int, value: np.ndarray) -> None:
    if items and stamp_ns < items[-1][0]:  # out of order: keep the deque sorted by stamp
        ordered = sorted([*items, (stamp_ns, value)], key=lambda item: item[0])
        items.clear()
        items.extend(ordered[-items.maxlen :] if items.maxlen else ordered)
    else:
        items.append((stamp_ns, value))


def _at(items: deque[tuple[int, np.ndarray]], stamp_ns: int) -> np.ndarray | None:
    for stamp, value in reversed(items):
        if stamp <= stamp_ns + 1000:
            return value
    return None


def load_prediction_watch(
    benchmark: str, model_path: str, calibration_path: str, alpha: float | None, latch: bool
) -> tuple[PredictionWatch | None, str]:
    """The monitor's prediction watch: the rollout model (``model_path``, "" for the shipped residual of
    ``benchmark``) and its calibration (``calibration_path``, "" for the one beside the model). Returns
    (None, why) when no calibration exists for that model (nothing to test against, said on /diagnostics);
    raises :class:`ArtifactError`/:class:`ConfigError` when one exists but is corrupt, edited, of another
    model, or the model itself does not load: a calibration that cannot be trusted is a fault."""
    from ..mppi.models import load_rollout_model
    from ..neural.io import default_model_path
    from ..plants import make_plant
    from .certificate import sidecar_path

    model_file = Path(model_path) if model_path else default_model_path("residual", benchmark)
    target = Path(calibration_path) if calibration_path else sidecar_path(model_file, SUBJECT)
    if not target.is_file():
        if calibration_path:
            raise ArtifactError(f"calibration {str(target)!r} does not exist")
        return None, f"prediction test not calibrated for {model_file.name} (no {target.name})"
    calibration = load_calibration(target, model_file)
    if calibration.benchmark != benchmark:
        raise ConfigError(
            f"{target}: calibration is for benchmark {calibration.benchmark!r}, not {benchmark!r}"
        )
    model = load_rollout_model(calibration.model, benchmark, model_file).model
    test = PredictionTest(make_plant(benchmark), OneStepPredictor(model), calibration, alpha)
    return PredictionWatch(test, calibration.region, latch), ""
