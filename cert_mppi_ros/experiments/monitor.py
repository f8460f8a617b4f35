"""The monitor experiment: false alarms and detection delays of the prediction test, over many episodes.

An episode (:func:`run_monitor_episode`, a pure function of its task) is the bicycle's double lane change
driven by ICODE-MPPI (nominal plant + the shipped residual, M and T as Table I), on the true state, with the
xi the plant *reports*; the monitor's :class:`~cert_mppi_ros.certify.prediction_test.PredictionTest` sees
the noisy odometry (the plant node's default noise), the command and the reported xi, exactly as the
monitor node does. Each episode saves its one-step errors, so calibration and every false-alarm rate
alpha are evaluated afterwards from the same episodes (:func:`calibrate`, :func:`evaluate`).

Episode kinds (randomized from ``numpy.random.default_rng([seed, 23])``; reference speed U(7, 12) m/s,
lateral wind U(-6, 6) m/s, initial lateral offset U(-0.2, 0.2) m; the onset t_f is when the car has
driven U(35, 45) m, before the second, sharper lane change, the one that asks the tyres for 2.6 m/s^2 at
10 m/s):

=================  ======================================================================================
``nominal``        mu U(0.5, 0.9) stepping to U(0.3, 0.9) at t_f, reported truthfully: all in the trained box
``stuck_friction`` mu 0.9 dropping to U(0.3, 0.5) at t_f while 0.9 is still reported (a stuck estimate)
``friction_low``   mu drops to 0.15 at t_f (below the trained [0.3, 0.9]), reported truthfully
``wind_high``      wind jumps to +-U(9, 12) m/s at t_f (beyond the trained 6 m/s), reported truthfully
``steering_gain``  from t_f the steering actuator delivers 0.6 of the command
``other_vehicle``  the vehicle has a 3.5 m wheelbase (the model's is 2.5 m) from the start (t_f = 0)
=================  ======================================================================================

Calibration episodes are nominal episodes with seeds from :data:`CALIBRATION_SEED0` on, so they never
overlap the evaluation's (seeds from 0).
"""

from __future__ import annotations

import math
import time as wallclock
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..certify.prediction_test import (
    ALPHAS,
    DEFAULT_BANK_WINDOWS_S,
    DEFAULT_WINDOWS_S,
    SUBJECT,
    Alternative,
    MonitorCalibration,
    OneStepPredictor,
    PredictionTest,
    TestValue,
    calibration_data_hash,
    conformal_threshold,
)
from ..core.errors import ConfigError
from ..plants import get_benchmark, make_plant
from ..plants.faults import PlantFault
from ..plants.scenario import Schedule, TrackingScenario, double_lane_change_scenario
from .runner import EpisodeTask

KINDS = ("nominal", "stuck_friction", "friction_low", "wind_high", "steering_gain", "other_vehicle")
FAULTS = KINDS[1:]
CALIBRATION_SEED0 = 1_000_000
METHOD = "csode_icode_mppi"  # the rollout model MPPI runs (experiments.methods)
DEFAULT_ALPHA = 0.01
WARN_FACTOR = 10.0  # WARN at the threshold of 10 alpha


def monitor_scenario(
    seed: int, kind: str, duration: float = 12.0
) -> tuple[TrackingScenario, PlantFault, float, dict]:
    """(scenario, fault, onset t_f [s], plant parameters) of episode ``seed`` of ``kind`` (module docstring)."""
    if kind not in KINDS:
        raise ConfigError(f"kind={kind!r} is unknown; expected one of {KINDS}")
    rng = np.random.default_rng([seed, 23])
    speed, wind, offset = rng.uniform(7.0, 12.0), rng.uniform(-6.0, 6.0), rng.uniform(-0.2, 0.2)
    onset = float(rng.uniform(35.0, 45.0) / speed)  # before the second, sharper lane change (x = 56 m)
    mu_before, mu_after = rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.9)
    extra = float(rng.uniform(0.0, 1.0))  # drawn for every kind, so the common draws agree across kinds
    fault: dict[str, Any] = {}
    parameters: dict[str, float] = {}
    if kind == "stuck_friction":
        mu_before, mu_after = 0.9, 0.3 + 0.2 * extra
        fault = {"start": 0.0, "reported_extrinsic": (0.9, math.nan)}
    elif kind == "friction_low":
        fault = {"start": onset, "true_extrinsic": (0.15, math.nan)}
    elif kind == "wind_high":
        sign = 1.0 if wind >= 0 else -1.0
        fault = {"start": onset, "true_extrinsic": (math.nan, sign * (9.0 + 3.0 * extra))}
    elif kind == "steering_gain":
        fault = {"start": onset, "control_gain": (0.6, 1.0)}
    elif kind == "other_vehicle":
        parameters, onset = {"wheelbase": 3.5}, 0.0
    base = double_lane_change_scenario(speed=speed, wind=wind, duration=duration)
    scenario = TrackingScenario(
        benchmark="bicycle",
        duration=base.duration,
        extrinsic=Schedule(
            np.array([0.0, onset if kind != "other_vehicle" else 5.0]),
            np.array([[mu_before, wind], [mu_after, wind]]),
        ),
        initial_state=base.initial_state + np.array([0.0, offset, 0.0, 0.0]),
        path=base.path,
        speed=speed,
        name=f"monitor_{kind}_seed{seed}",
    )
    plant = make_plant("bicycle")
    return scenario, PlantFault(plant.control_dim, plant.extrinsic_dim, **fault), onset, parameters


def measurement_std() -> np.ndarray:
    """The odometry noise std the plant node uses by default (the bicycle record's; the estimator's R)."""
    from ..plants import get_benchmark

    return np.asarray(get_benchmark("bicycle").measurement_std, dtype=float)


def trace_path(trace_dir: Path, kind: str, seed: int) -> Path:
    return Path(trace_dir) / f"{kind}_seed{seed}.npz"


def run_monitor_episode(task: EpisodeTask) -> dict[str, Any]:
    """Run one monitor episode (``task.method`` is its kind) and save its errors under
    ``task.params['trace_dir']``; returns the row (onset, region-WARN time, tracking metrics, wall time)."""
    import torch

    from ..mppi import scenario_reference
    from ..mppi.metrics import tracking_metrics
    from ..plants.simulate import EpisodeResult, PlantSimulation
    from ..ros.gate import call_steps
    from .episodes import controller_for
    from .methods import get_method, load_method_model, models_dir_of

    params = task.params
    kind, seed = task.method, int(task.seed)
    scenario, fault, onset, parameters = monitor_scenario(seed, kind, float(params.get("duration", 12.0)))
    rollout_task = EpisodeTask(task.experiment, METHOD, seed, {**params, "benchmark": "bicycle"})
    controller = controller_for(rollout_task)
    controller.reference = scenario_reference(scenario)
    controller.reset()
    model = load_method_model("bicycle", get_method("bicycle", METHOD), models_dir_of(params))
    plant = make_plant("bicycle")
    test = PredictionTest(plant, OneStepPredictor(model))
    region = rollout_region(models_dir_of(params))
    noise = measurement_std()
    sim = PlantSimulation(
        scenario, scenario.dt, noise, seed=seed + 7_000_000, plant_parameters=parameters, fault=fault
    )
    calls = call_steps(sim.steps, sim.dt, float(params.get("rate", 20.0)))
    believed = make_plant("bicycle")  # the model's vehicle, at the command and the reported xi
    stamps, errors, outside, effect = [], [], [], []
    previous, commands, reports, dts = [], [], [], []  # each checked interval: what update() was given
    states = [sim.state.copy()]
    controls, extrinsic = [], []
    command = np.zeros(plant.control_dim)
    start = wallclock.perf_counter()
    with torch.inference_mode():
        test.update(sim.time, sim.measure(), None, None)
        for k in range(sim.steps):
            t, reported = sim.time, sim.reported_extrinsic
            if k in calls:
                command = np.asarray(controller.command(t, sim.state.copy(), reported.copy()), dtype=float)
            extrinsic.append(sim.extrinsic)
            delivered = sim.plant.clip_control(sim.fault.actuate(t, command))
            truth = sim.plant.derivative(t, sim.state[None], delivered[None], sim.extrinsic[None])[0]
            belief = believed.derivative(t, sim.state[None], command[None], reported[None])[0]
            effect.append(truth - belief)
            sim.step(command)
            controls.append(sim.applied)
            states.append(sim.state.copy())
            measured = sim.measure()
            anchor = test.previous
            value = test.update(sim.time, measured, command, reported)  # the interval just simulated
            if value is not None:
                assert anchor is not None
                stamps.append(sim.time)
                errors.append(value.error)
                outside.append(bool(test.region_violation(region, measured, reported)))
                previous.append(anchor[1])
                commands.append(command.copy())
                reports.append(np.asarray(reported, dtype=float).copy())
                dts.append(sim.time - anchor[0])
    times = np.arange(sim.steps + 1) * sim.dt
    result = EpisodeResult(
        times,
        np.array(states),
        np.array(controls),
        np.array(extrinsic),
        scenario.reference(times),
        np.zeros(0),
    )
    trace_dir = Path(params["trace_dir"])
    trace_dir.mkdir(parents=True, exist_ok=True)
    np.savez(
        trace_path(trace_dir, kind, seed),
        stamps=np.array(stamps),
        errors=np.array(errors),
        outside=np.array(outside),
        previous=np.array(previous),
        commands=np.array(commands),
        reported=np.array(reports),
        dts=np.array(dts),
        onset=onset,
        effect=np.array(effect),
        times=times[:-1],
    )
    region_times = np.array(stamps)[np.array(outside, dtype=bool)] if outside else np.zeros(0)
    metrics = tracking_metrics(scenario, result)
    return {
        "kind": kind,
        "onset_s": onset,
        "speed_m_s": scenario.speed,
        "fault_effect_rad_s": fault_effect(times[:-1], np.array(effect), onset),
        "region_warn_s": float(region_times[0]) if region_times.size else math.nan,
        "lateral_rmse_m": metrics["lateral_rmse_m"],
        "wall_s": wallclock.perf_counter() - start,
    }


def fault_effect(times: np.ndarray, effect: np.ndarray, onset: float, window_s: float = 1.0) -> float:
    """How much the fault changes the physics: the largest mean over ``window_s`` after ``onset`` of the
    yaw-rate difference [rad/s] between the true vehicle (its parameters, delivered control, true xi) and
    the model's vehicle (default parameters, the command, the reported xi), along the episode (``effect``:
    (N, 4) derivative differences at ``times`` (N,)). 0 for a nominal episode."""
    yaw = effect[:, 2]
    steps = max(1, int(round(window_s / float(np.median(np.diff(times))))))
    after = yaw[times >= onset - 1e-9]
    if after.size < steps:
        return 0.0
    means = np.convolve(after, np.ones(steps) / steps, mode="valid")
    return float(np.abs(means).max())


def oracle_snr(
    trace: dict[str, np.ndarray], noise_std: Sequence[float], channels: Sequence[int] = (2, 3)
) -> float:
    """The detection SNR of an oracle that knows the fault's onset and its exact effect on the dynamics
    (``trace["effect"]``, the derivative differences between the true vehicle and the model's at the
    reported xi) and sees the measured states of ``channels`` (default heading and speed) with white noise
    of ``noise_std`` (d,) and no model error: ``sqrt(sum_c sum_k (D_kc - mean D_c)^2 / sigma_c^2)`` with
    ``D`` the effect integrated from the onset (an unknown offset removed). Its matched filter detects the
    fault at a false-alarm rate alpha with probability ``Phi(SNR - z_{1-alpha})``: no test of these
    measurements does better, so it bounds what a monitor can see."""
    times, effect = trace["times"], trace["effect"]
    after = times >= float(trace["onset"]) - 1e-9
    if after.sum() < 2:
        return 0.0
    dt = float(np.median(np.diff(times)))
    total = 0.0
    for c in channels:
        drift = np.cumsum(effect[after, c]) * dt
        total += float(np.sum((drift - drift.mean()) ** 2)) / float(noise_std[c]) ** 2
    return math.sqrt(total)


def oracle_delay(
    trace: dict[str, np.ndarray], noise_std: Sequence[float], alpha: float, channels: Sequence[int] = (2, 3)
) -> float:
    """The earliest delay [s] after the onset at which the oracle of :func:`oracle_snr`, run on the
    measurements from the onset up to then, reaches ``SNR = z_{1-alpha}``: where even a test that knows the
    onset and the exact effect, and is allowed one look, detects with probability 1/2 at false-alarm rate
    alpha. A sequential test that must also find the onset is later. ``inf`` when the episode ends first."""
    from scipy.stats import norm

    times, effect = trace["times"], trace["effect"]
    after = times >= float(trace["onset"]) - 1e-9
    if after.sum() < 2:
        return math.inf
    dt = float(np.median(np.diff(times)))
    count = np.arange(1, int(after.sum()) + 1)
    energy = np.zeros(len(count))
    for c in channels:
        drift = np.cumsum(effect[after, c]) * dt
        # sum over the first n samples of (D - mean_n D)^2, for every n at once
        energy += (np.cumsum(drift**2) - np.cumsum(drift) ** 2 / count) / float(noise_std[c]) ** 2
    reached = np.flatnonzero(np.sqrt(np.maximum(energy, 0.0)) >= float(norm.ppf(1.0 - alpha)))
    if reached.size == 0:
        return math.inf
    return float(times[after][reached[0]] - float(trace["onset"]))


def rollout_region(models_dir: Path) -> Any:
    """The region of the rollout model's certificate (``residual_bicycle.rollout.cert.json``)."""
    from ..certify.rollout_model import load_rollout_certificate

    return load_rollout_certificate(Path(models_dir) / "residual_bicycle.rollout.cert.json").region


def load_trace(trace_dir: Path, kind: str, seed: int) -> dict[str, np.ndarray]:
    with np.load(trace_path(trace_dir, kind, seed)) as data:
        return {k: data[k] for k in data.files}


def trace_signatures(test: PredictionTest, trace: dict[str, np.ndarray]) -> np.ndarray:
    """(N, A, d) the bank's signatures of a recorded episode's intervals (A = 0 without a bank)."""
    if not test.alternatives:
        return np.zeros((len(trace["stamps"]), 0, trace["errors"].shape[1]))
    if "previous" not in trace:
        raise ConfigError("the trace has no recorded intervals (an older trace): run its episode again")
    return test.signatures(trace["previous"], trace["commands"], trace["reported"], trace["dts"])


def replay(test: PredictionTest, trace: dict[str, np.ndarray]) -> Iterator[TestValue]:
    """``test`` (reset first) fed a recorded episode's intervals: the recorded one-step errors and the
    bank's signatures of the recorded state, command, xi and interval (the live code path); one value per
    interval."""
    test.reset()
    signatures = trace_signatures(test, trace)
    for t, e, g in zip(trace["stamps"], trace["errors"], signatures, strict=True):
        yield test.push_error(float(t), e, g)


def statistic_series(test: PredictionTest, trace: dict[str, np.ndarray]) -> np.ndarray:
    """S_k (N,) of ``test`` replayed over a recorded episode (:func:`replay`)."""
    return np.array([value.statistic for value in replay(test, trace)])


def raw_squares(test: PredictionTest, trace: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, int]:
    """Sums over one episode's steps of the squared raw drifts b (W, d) and of the squared positive parts of
    the bank projections max(z, 0) (A, Wb) of an unscaled ``test``, and the step count: the scales are
    their RMS, so each term of S has mean 1 on the scale episodes (the bank's is one-sided: a vehicle that
    turns more than the model, away from every alternative, does not inflate its scale)."""
    drifts, projections, steps = np.zeros_like(test.scales), np.zeros_like(test.bank_scales), 0
    for _ in replay(test, trace):
        drifts += test.drifts**2
        projections += np.maximum(test.projections, 0.0) ** 2  # the one-sided statistic's own scale
        steps += 1
    return drifts, projections, steps


def calibrate(
    trace_dir: Path,
    seeds: Sequence[int],
    scale_episodes: int,
    model_path: Path,
    models_dir: Path,
    alpha: float = DEFAULT_ALPHA,
    windows_s: Sequence[float] = DEFAULT_WINDOWS_S,
    command: Sequence[str] = (),
    scenario: dict[str, Any] | None = None,
    confidence: float | None = None,
    alternatives: Sequence[Alternative] | None = None,
    bank_windows_s: Sequence[float] = DEFAULT_BANK_WINDOWS_S,
) -> MonitorCalibration:
    """The conformal calibration (:mod:`~cert_mppi_ros.certify.prediction_test`) from the nominal
    episodes ``seeds`` already run into ``trace_dir``: scales from the first ``scale_episodes``, thresholds
    from the rest (``confidence``: None for marginal thresholds, else training-conditional ones,
    :func:`~cert_mppi_ros.certify.prediction_test.conformal_rank`). ``alternatives``: the bank (None: the
    benchmark record's ``monitor_alternatives``; empty: the drift statistic alone) over ``bank_windows_s``."""
    from ..certify.certificate import bind_certificate

    seeds = list(seeds)
    if not (1 <= scale_episodes < len(seeds)):
        raise ConfigError(f"scale_episodes={scale_episodes} must be in [1, {len(seeds) - 1}]")
    plant = make_plant("bicycle")
    if alternatives is None:
        alternatives = [Alternative(n, c, x) for n, c, x in get_benchmark("bicycle").monitor_alternatives]
    if not alternatives:
        bank_windows_s = ()
    noise = plant.error_std(measurement_std())

    def make_test(
        bank_windows: Sequence[float], scales: Any = None, bank_scales: Any = None
    ) -> PredictionTest:
        return PredictionTest(
            plant,
            OneStepPredictor(plant),
            windows_s=windows_s,
            scales=scales,
            alternatives=alternatives,
            bank_windows_s=bank_windows,
            bank_scales=bank_scales,
            noise_std=noise,
        )

    unscaled = make_test(bank_windows_s)
    drifts, projections, count = np.zeros_like(unscaled.scales), np.zeros_like(unscaled.bank_scales), 0
    for seed in seeds[:scale_episodes]:
        d2, z2, steps = raw_squares(unscaled, load_trace(trace_dir, "nominal", seed))
        drifts, projections, count = drifts + d2, projections + z2, count + steps
    scales = np.sqrt(drifts / max(count, 1))
    bank_scales = np.sqrt(projections / max(count, 1))
    filled = (bank_scales > 0).any(axis=0)  # a window longer than the episodes never fills: left out
    assert isinstance(filled, np.ndarray)  # bank_scales is 2-D (scale rows x bank windows)
    bank_windows_s, bank_scales = (
        [w for w, f in zip(bank_windows_s, filled, strict=True) if f],
        bank_scales[:, filled],
    )
    if alternatives and not bank_windows_s:
        raise ConfigError("no bank window fills within the scale episodes: they are too short")
    if not ((scales > 0).all() and (bank_scales > 0).all()):
        raise ConfigError(
            "a scale is zero on the scale episodes: episodes shorter than a window, or an unused channel or "
            "alternative"
        )
    draft = MonitorCalibration(
        benchmark="bicycle",
        model=rollout_model_name(),
        error_names=tuple(plant.error_names),
        windows_s=tuple(float(w) for w in windows_s),
        scales=tuple(tuple(float(v) for v in row) for row in scales),
        measurement_std=tuple(float(v) for v in noise),
        thresholds={},
        maxima=(1.0,),
        alpha=alpha,
        warn_factor=WARN_FACTOR,
        episode_duration=float((scenario or {}).get("duration", 12.0)),
        region=rollout_region(models_dir),
        scale_episodes=scale_episodes,
        seed=int(seeds[0]),
        data_sha256="",
    )
    test = make_test(bank_windows_s, scales, bank_scales)
    maxima = tuple(
        float(statistic_series(test, load_trace(trace_dir, "nominal", s)).max())
        for s in seeds[scale_episodes:]
    )
    n = len(maxima)
    conformal_threshold(maxima, alpha, confidence)  # ConfigError: too few episodes for the default alpha
    thresholds = {}
    for a in sorted({*ALPHAS, float(alpha)}):
        try:
            thresholds[f"{a:g}"] = conformal_threshold(maxima, a, confidence)
        except ConfigError:  # too few episodes for this alpha: left out of the sweep
            continue
    if confidence is None:
        claim = "exceeds h_alpha with probability <= alpha (on average over calibration draws)"
    else:
        claim = (
            f"exceeds h_alpha with probability <= alpha, with probability >= {confidence:g} over the draw "
            "of the calibration episodes (training-conditional conformal)"
        )
    statement = (
        "System: the closed loop of ICODE-MPPI and the bicycle plant, observed through odometry with noise std "
        f"{list(measurement_std())} (p_x, p_y, psi, v). Test: window-limited GLR on the one-step prediction "
        "errors of the rollout model (nominal bicycle + ICODE residual), S_k = max over tau and channel c of "
        f"(b_tau,c / s_tau,c)^2 (b: drift slope) over windows {list(windows_s)} s"
        + (
            ", and of (max(z_a,tau, 0) / r_a,tau)^2 (z: projection on the signature of alternative a: "
            f"{', '.join(a.name for a in alternatives)}) over windows {list(bank_windows_s)} s"
            if alternatives
            else ""
        )
        + ". Claim (exchangeable episodes): a nominal "
        f"episode of {draft.episode_duration:g} s (the randomization of cert_mppi_ros.experiments.monitor, xi "
        f"reported truthfully, inside the region) {claim}; calibrated on {n} "
        f"episodes (scales from {scale_episodes} others). It says nothing about longer episodes or other "
        "conditions; outside the region the monitor WARNs."
    )
    calibration = replace(
        draft,
        thresholds=thresholds,
        maxima=maxima,
        data_sha256=calibration_data_hash(scales, maxima, bank_scales if alternatives else ()),
        command=tuple(command),
        statement=statement,
        scenario=dict(scenario or {}),
        confidence=confidence,
        alternatives=tuple(alternatives),
        bank_windows_s=tuple(float(w) for w in bank_windows_s) if alternatives else (),
        bank_scales=tuple(tuple(float(v) for v in row) for row in bank_scales) if alternatives else (),
    )
    calibration.validate()
    return bind_certificate(calibration, model_path)


def rollout_model_name() -> str:
    """The :data:`~..mppi.models.ROLLOUT_MODELS` name of the model the monitor watches."""
    from .methods import get_method

    return get_method("bicycle", METHOD).model


def calibration_path(model_path: Path) -> Path:
    from ..certify.certificate import sidecar_path

    return sidecar_path(model_path, SUBJECT)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score 95 % interval of a rate (0, 1 when no trials)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def median_interval(values: Sequence[float]) -> tuple[float, float]:
    """A distribution-free 95 % interval of the median (order statistics of the binomial(n, 1/2))."""
    data = np.sort(np.asarray(values, dtype=float))
    n = data.size
    if n == 0:
        return math.nan, math.nan
    half = 1.96 * math.sqrt(n) / 2
    lo, hi = max(0, math.floor(n / 2 - half)), min(n - 1, math.ceil(n / 2 + half) - 1)
    return float(data[lo]), float(data[hi])


def evaluate(
    calibration: MonitorCalibration,
    trace_dir: Path,
    episodes: Mapping[str, Sequence[int]],
    alphas: Sequence[float] = (DEFAULT_ALPHA,),
) -> dict[str, Any]:
    """Per kind and alpha: false-alarm rate (any alarm in a nominal episode, or before the onset of a fault),
    detection rate (an alarm at or after the onset), median delay [s], with 95 % intervals; and the WARN
    (region, or the statistic above the WARN level of that alpha) delays."""
    plant = make_plant("bicycle")
    summary: dict[str, Any] = {}
    series = {
        (kind, seed): (load_trace(trace_dir, kind, seed), None)
        for kind, seeds in episodes.items()
        for seed in seeds
    }
    test = PredictionTest(plant, OneStepPredictor(plant), calibration)
    stats = {key: statistic_series(test, trace) for key, (trace, _) in series.items()}
    for alpha in alphas:
        h = calibration.threshold(alpha)
        h_warn = calibration.threshold(calibration.warn_alpha(alpha))
        per_alpha: dict[str, Any] = {"threshold": h}
        for kind, seeds in episodes.items():
            false_alarms, detected, delays, warn_delays = 0, 0, [], []
            for seed in seeds:
                trace = series[(kind, seed)][0]
                s, stamps = stats[(kind, seed)], trace["stamps"]
                onset = float(trace["onset"]) if kind != "nominal" else math.inf
                alarms = stamps[s > h]
                if np.any(alarms < onset - 1e-9):
                    false_alarms += 1
                after = alarms[alarms >= onset - 1e-9]
                if after.size:
                    detected += 1
                    delays.append(float(after[0] - onset))
                warn = (s > h_warn) | trace["outside"].astype(bool)
                warns = stamps[warn & (stamps >= onset - 1e-9)]
                if kind != "nominal" and warns.size:
                    warn_delays.append(float(warns[0] - onset))
            n = len(seeds)
            row: dict[str, Any] = {"episodes": n, "false_alarm_rate": false_alarms / max(n, 1)}
            row["false_alarm_rate_ci95"] = wilson_interval(false_alarms, n)
            if kind != "nominal":
                row["detection_rate"] = detected / max(n, 1)
                row["detection_rate_ci95"] = wilson_interval(detected, n)
                row["median_delay_s"] = float(np.median(delays)) if delays else math.nan
                row["median_delay_s_ci95"] = median_interval(delays)
                row["median_warn_delay_s"] = float(np.median(warn_delays)) if warn_delays else math.nan
            else:
                warned = sum(
                    bool(
                        np.any(
                            (stats[("nominal", sd)] > h_warn)
                            | series[("nominal", sd)][0]["outside"].astype(bool)
                        )
                    )
                    for sd in seeds
                )
                row["warn_rate"] = warned / max(n, 1)
            per_alpha[kind] = row
        summary[f"{alpha:g}"] = per_alpha
    return summary


def episode_params(
    out: Path, samples: int, horizon: float, duration: float, compile_: bool, models: Path | None
) -> dict[str, Any]:
    """The task parameters of a monitor episode (what its CSV key records)."""
    return {
        "trace_dir": str(Path(out) / "traces"),
        "samples": int(samples),
        "horizon": float(horizon),
        "duration": float(duration),
        "compile": bool(compile_),
        "models": None if models is None else str(models),
    }


def run_episodes(
    kind_seeds: Mapping[str, Sequence[int]],
    out: Path,
    params: dict[str, Any],
    workers: int | None = None,
    backend: str = "process",
) -> list[dict[str, str]]:
    """Run (resumably, in ``workers`` processes of ``backend``) every (kind, seed) episode not yet in
    ``out/episodes.csv``."""
    from .runner import run_sweep

    tasks = [
        EpisodeTask("monitor", kind, int(seed), params)
        for kind, seeds in kind_seeds.items()
        for seed in seeds
    ]
    return run_sweep(
        tasks,
        run_monitor_episode,
        Path(out) / "episodes.csv",
        workers=workers,
        desc="monitor episodes",
        backend=backend,
    )
