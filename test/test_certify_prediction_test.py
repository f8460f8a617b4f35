"""The certificate monitor's prediction test (issue 16): statistic, calibration artifact, faults, watch."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from cert_mppi_ros.certify.prediction_test import (
    Alternative,
    MonitorCalibration,
    OneStepPredictor,
    PredictionTest,
    PredictionWatch,
    StampedInputs,
    calibration_data_hash,
    conformal_rank,
    conformal_threshold,
    load_calibration,
    load_prediction_watch,
    window_drifts,
)
from cert_mppi_ros.certify.rollout_model import Region
from cert_mppi_ros.core.errors import ArtifactError, ConfigError
from cert_mppi_ros.experiments.monitor import statistic_series
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.faults import PlantFault

DT = 0.02


def test_conformal_threshold_is_the_order_statistic_and_refuses_too_few_episodes():
    maxima = np.arange(1.0, 100.0)  # 99 episodes
    assert conformal_threshold(maxima, 0.01) == 99.0  # rank ceil(100 * 0.99) = 99
    assert conformal_threshold(maxima, 0.1) == 90.0  # rank ceil(100 * 0.9) = 90
    assert conformal_threshold(maxima[::-1], 0.1) == 90.0  # order does not matter
    with pytest.raises(ConfigError, match="at least 199"):
        conformal_threshold(maxima, 0.005)
    with pytest.raises(ConfigError, match="alpha"):
        conformal_threshold(maxima, 0.0)


def test_training_conditional_rank_by_hand_and_by_simulation():
    """n = 450, alpha = 0.01, confidence 0.9: P(Bin(450, 0.99) >= 450) = 0.99^450 = 0.011 and
    P(>= 449) = 0.011 + 450 * 0.01 * 0.99^449 = 0.061 <= 0.1, but P(>= 448) = 0.173: rank 449."""
    assert conformal_rank(450, 0.01, 0.9) == 449
    assert conformal_rank(450, 0.01) == 447  # marginal: ceil(451 * 0.99)
    assert conformal_threshold(np.arange(1.0, 451.0), 0.01, 0.9) == 449.0
    with pytest.raises(ConfigError, match="at least 230"):  # 0.99^n <= 0.1 needs n >= 230
        conformal_rank(200, 0.01, 0.9)
    with pytest.raises(ConfigError, match="confidence"):
        conformal_rank(450, 0.01, 1.0)
    # the guarantee: over many calibration draws, the threshold's true false-alarm rate exceeds alpha in at
    # most 1 - confidence of them (uniform maxima: the rate of threshold h is 1 - h)
    rng = np.random.default_rng(5)
    draws = rng.uniform(size=(4000, 100))
    rates = 1.0 - np.array([conformal_threshold(d, 0.05, 0.8) for d in draws])
    assert np.mean(rates > 0.05) <= 0.2 + 3 * math.sqrt(0.2 * 0.8 / 4000)
    marginal = 1.0 - np.array([conformal_threshold(d, 0.05) for d in draws])
    assert np.mean(marginal > 0.05) > 0.3  # marginal thresholds exceed alpha often for one draw
    assert marginal.mean() <= 0.05 + 3 * marginal.std() / math.sqrt(4000)  # but not on average


def test_window_drift_is_the_slope_of_a_bias_and_ignores_differenced_noise():
    stamps = np.arange(1, 101) * DT
    bias = np.tile([0.0, 0.0, 0.001, 0.0], (100, 1))  # 1 mrad per step: 0.05 rad/s
    drift = window_drifts(stamps, bias, stamps[-1], (0.5, 1.0))
    np.testing.assert_allclose(drift[:, 2], 0.001 / DT, rtol=1e-9)
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.02, (101, 4))
    differenced = np.diff(noise, axis=0)  # what measurement noise does to one-step errors
    slope = window_drifts(stamps, differenced, stamps[-1], (1.0,))[0]
    assert np.all(np.abs(slope) < 0.1)  # sigma sqrt(12 / (N tau^2)) = 0.01 rad/s; a 0.05 bias is far above
    assert np.all(window_drifts(stamps[:2], bias[:2], stamps[1], (0.5,)) == 0)  # a window still filling


def test_state_error_is_in_the_vehicle_frame_and_wraps_the_heading():
    plant = make_plant("bicycle")
    predicted = np.array([10.0, 5.0, math.pi / 2, 8.0])
    measured = np.array(
        [10.0, 6.0, -math.pi + 0.01 + math.pi / 2 + math.pi, 8.5]
    )  # 1 m ahead, heading + 0.01
    error = plant.state_error(measured, predicted)
    np.testing.assert_allclose(error, [1.0, 0.0, 0.01, 0.5], atol=1e-12)
    theta, shift = 0.7, np.array([200.0, -50.0])
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])

    def moved(x):
        return np.r_[rot @ x[:2] + shift, x[2] + theta, x[3]]

    np.testing.assert_allclose(plant.state_error(moved(measured), moved(predicted)), error, atol=1e-9)


def _calibration(scales, maxima, alpha=0.1, windows=(0.5, 1.0)):
    plant = make_plant("bicycle")
    thresholds = {f"{alpha:g}": conformal_threshold(maxima, alpha)}
    return MonitorCalibration(
        benchmark="bicycle",
        model="plant",
        error_names=plant.error_names,
        windows_s=windows,
        scales=tuple(tuple(r) for r in scales),
        measurement_std=(0.1, 0.1, 0.02, 0.1),
        thresholds=thresholds,
        maxima=tuple(maxima),
        alpha=alpha,
        warn_factor=2.0,
        episode_duration=6.0,
        region=Region.for_plant(plant),
        scale_episodes=1,
        seed=0,
        data_sha256=calibration_data_hash(scales, maxima),
    )


def _drive(test_or_watch, plant, steps, fault, noise=0.0, seed=0, steer=0.1):
    """A straight-then-turning drive of ``plant`` (with ``fault``) fed to the test; returns the values."""
    from cert_mppi_ros.core.dynamics import rk4_step

    rng = np.random.default_rng(seed)
    x = np.array([0.0, 0.0, 0.0, 10.0])
    xi = np.array([0.9, 0.0])
    feed = test_or_watch.update if isinstance(test_or_watch, PredictionTest) else test_or_watch.measurement
    values = [feed(0.0, x, None, None)]
    for k in range(steps):
        t = k * DT
        u = np.array([steer * math.sin(0.5 * t), 0.0])
        x = rk4_step(
            plant, t, x[None], plant.clip_control(fault.actuate(t, u))[None], fault.true(t, xi)[None], DT
        )[0]
        y = x + noise * rng.standard_normal(4)
        values.append(feed((k + 1) * DT, y, u, fault.reported(t, fault.true(t, xi))))
    return [v for v in values if v is not None]


def test_a_perfect_model_stays_quiet_and_a_steering_fault_alarms():
    plant = make_plant("bicycle")
    calibration = _calibration(np.full((2, 4), 0.01), np.linspace(1.0, 10.0, 19))
    test = PredictionTest(plant, OneStepPredictor(plant), calibration)
    quiet = _drive(test, plant, 300, PlantFault.none(2, 2))
    assert max(v.statistic for v in quiet) < 1e-6  # the model is the plant: errors are round-off
    test.reset()
    faulty = _drive(test, plant, 300, PlantFault(2, 2, start=2.0, control_gain=(0.5, 1.0)))
    alarms = [v for v in faulty if v.level == "ERROR"]
    assert alarms and alarms[0].stamp_s >= 2.0 and alarms[0].channel == "psi"


def test_the_watch_latches_reports_regions_and_refuses_another_noise():
    plant = make_plant("bicycle")
    calibration = _calibration(np.full((2, 4), 0.01), np.linspace(1.0, 10.0, 19))
    test = PredictionTest(plant, OneStepPredictor(plant), calibration)
    watch = PredictionWatch(test, calibration.region, latch=True)
    _drive(watch, plant, 250, PlantFault(2, 2, start=2.0, control_gain=(0.5, 1.0)))
    assert watch.error.startswith("model prediction test") and "psi" in watch.error
    watch2 = PredictionWatch(PredictionTest(plant, OneStepPredictor(plant), calibration), calibration.region)
    watch2.measurement(
        0.0, np.array([0, 0, 0, 10.0]), None, None, measurement_std=np.array([0.1, 0.1, 0.02, 0.1])
    )
    assert watch2.warning == "" and watch2.error == ""
    watch2.measurement(DT, np.array([0.2, 0, 0, 10.0]), np.zeros(2), np.array([0.15, 0.0]))
    assert "mu=0.15 < 0.3" in watch2.warning
    watch2.measurement(
        2 * DT, np.array([0.4, 0, 0, 10.0]), np.zeros(2), np.array([0.9, 0.0]), np.full(4, 0.5)
    )
    assert "not calibrated for this odometry" in watch2.warning
    fresh = watch.fresh()
    assert fresh.error == "" and fresh.test.threshold == watch.test.threshold


def test_stamped_inputs_hold_the_newest_at_or_before_a_stamp_in_any_arrival_order():
    inputs = StampedInputs()
    inputs.add_command(60_000_000, np.array([3.0, 0.0]))
    inputs.add_command(0, np.array([1.0, 0.0]))  # arrives late
    inputs.add_command(20_000_000, np.array([2.0, 0.0]))
    assert inputs.in_force(40_000_000)[0][0] == 2.0
    assert inputs.in_force(60_000_000)[0][0] == 3.0
    assert inputs.in_force(-2_000)[0] is None and inputs.in_force(0)[1] is None


def test_plant_faults_report_act_and_refuse_bad_fields():
    fault = PlantFault(2, 2, start=5.0, reported_extrinsic=(0.9, math.nan), true_extrinsic=(0.15, math.nan))
    truth = fault.true(6.0, np.array([0.4, 3.0]))
    np.testing.assert_allclose(truth, [0.15, 3.0])
    np.testing.assert_allclose(fault.reported(6.0, truth), [0.9, 3.0])
    np.testing.assert_allclose(fault.true(4.0, np.array([0.4, 3.0])), [0.4, 3.0])  # before the start
    gain = PlantFault(2, 2, control_gain=(0.6, 1.0), control_offset=(0.05, 0.0))
    np.testing.assert_allclose(gain.actuate(0.0, np.array([0.1, 1.0])), [0.11, 1.0])
    assert "control_gain" in gain.describe() and PlantFault.none(2, 2).describe() == "none"
    with pytest.raises(ConfigError, match="control_gain"):
        PlantFault(2, 2, control_gain=(0.5,))
    with pytest.raises(ConfigError, match="reported_extrinsic"):
        PlantFault(2, 2, reported_extrinsic=(math.inf, 0.0))
    with pytest.raises(ConfigError, match="start"):
        PlantFault(2, 2, start=-1.0)


def test_the_plant_simulation_reports_what_the_fault_says():
    from cert_mppi_ros.plants.scenario import double_lane_change_scenario
    from cert_mppi_ros.plants.simulate import PlantSimulation

    scenario = double_lane_change_scenario(mu_before=0.9, mu_after=0.4, drop_time=1.0, wind=2.0, duration=3.0)
    fault = PlantFault(2, 2, reported_extrinsic=(0.9, math.nan), control_gain=(0.5, 1.0))
    sim = PlantSimulation(scenario, DT, np.zeros(4), 0, fault=fault)
    for _ in range(60):
        sim.step(np.array([0.2, 0.0]))
    np.testing.assert_allclose(sim.extrinsic, [0.4, 2.0])
    np.testing.assert_allclose(sim.reported_extrinsic, [0.9, 2.0])
    np.testing.assert_allclose(sim.applied, [0.1, 0.0])
    with pytest.raises(ConfigError, match="fault is for"):
        PlantSimulation(scenario, DT, np.zeros(4), 0, fault=PlantFault(1, 1))


def test_a_calibration_file_is_bound_to_its_model_and_its_data(tmp_path):
    from cert_mppi_ros.certify.certificate import bind_certificate

    model = tmp_path / "model.json"
    model.write_text("{}")
    calibration = bind_certificate(_calibration(np.full((2, 4), 0.01), np.linspace(1, 10, 19)), model)
    path = tmp_path / "model.monitor.cert.json"
    path.write_text(calibration.to_json())
    loaded = load_calibration(path, model)
    assert loaded.threshold() == calibration.threshold() and loaded.region == calibration.region
    data = json.loads(path.read_text())
    data["maxima"][0] = 0.5  # an edited calibration
    path.write_text(json.dumps(data))
    with pytest.raises(ArtifactError, match="modified"):
        load_calibration(path, model)
    path.write_text(calibration.to_json())
    model.write_text('{"retrained": true}')
    with pytest.raises(ArtifactError, match="sha256"):
        load_calibration(path, model)
    with pytest.raises(ArtifactError, match="data_sha256"):
        MonitorCalibration.from_dict({**json.loads(calibration.to_json()), "data_sha256": "0" * 64})


def test_a_training_conditional_calibration_round_trips_and_its_confidence_is_checked():
    maxima = np.linspace(1.0, 30.0, 40)
    draft = _calibration(np.full((2, 4), 0.01), maxima)
    conditional = replace(draft, confidence=0.9, thresholds={"0.1": conformal_threshold(maxima, 0.1, 0.9)})
    assert conditional.threshold() > draft.threshold()  # the stronger claim needs a higher threshold
    loaded = MonitorCalibration.from_dict(json.loads(conditional.to_json()))
    assert loaded.confidence == 0.9 and loaded.threshold() == conditional.threshold()
    with pytest.raises(ArtifactError, match="does not follow"):  # thresholds of another confidence
        MonitorCalibration.from_dict({**json.loads(conditional.to_json()), "confidence": None})
    with pytest.raises(ArtifactError, match="confidence"):
        MonitorCalibration.from_dict({**json.loads(conditional.to_json()), "confidence": 1.5})


def test_the_shipped_calibration_is_bound_to_the_shipped_residual():
    watch, note = load_prediction_watch("bicycle", "", "", None, True)
    assert watch is not None, note
    calibration = watch.test.calibration
    assert calibration.alpha == 0.01 and calibration.confidence == 0.9
    assert len(calibration.maxima) >= 230  # enough for alpha = 0.01 at confidence 0.9
    assert "training-conditional" in calibration.statement and calibration.command[:3] == (
        "cert-mppi",
        "calibrate",
        "monitor",
    )
    assert watch.test.threshold == conformal_threshold(calibration.maxima, 0.01, 0.9)
    none, why = load_prediction_watch("duffing", "", "", None, True)
    assert none is None and "not calibrated" in why


@pytest.mark.slow
def test_the_calibration_is_reproducible_from_its_seeds(tmp_path):
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR
    from cert_mppi_ros.experiments import monitor

    model = SHIPPED_MODELS_DIR / "residual_bicycle.json"
    results = []
    for run, seeds in (("a", [5, 6, 7, 8]), ("b", [5, 6, 7, 8]), ("c", [9, 10, 11, 12])):
        out = tmp_path / run
        params = monitor.episode_params(
            out, samples=32, horizon=0.5, duration=2.0, compile_=False, models=None
        )
        rows = monitor.run_episodes({"nominal": seeds}, out, params, workers=1)
        assert len(rows) == 4 and all(r["kind"] == "nominal" for r in rows)
        results.append(monitor.calibrate(out / "traces", seeds, 2, model, SHIPPED_MODELS_DIR, alpha=0.5))
    a, b, c = results
    assert a.data_sha256 == b.data_sha256 and a.maxima == b.maxima and a.scales == b.scales
    assert c.data_sha256 != a.data_sha256  # other episodes, other data
    assert a.model_sha256 and a.model_file == "residual_bicycle.json"
    assert a.thresholds["0.5"] == conformal_threshold(a.maxima, 0.5)


def test_a_non_finite_prediction_is_an_alarm():
    plant = make_plant("bicycle")
    calibration = _calibration(np.full((2, 4), 0.01), np.linspace(1.0, 10.0, 19))
    test = PredictionTest(plant, OneStepPredictor(plant), calibration)
    value = test.push_error(1.0, np.array([0.0, np.nan, 0.0, 0.0]))
    assert value.level == "ERROR" and value.channel == "non-finite"
    assert test.push_error(1.02, np.zeros(4)).statistic < 1.0  # the NaN is not in the window


def test_the_bank_follows_its_alternative_and_replays_offline_as_it_ran_live():
    """A vehicle whose steering delivers 70 % projects on the "steering x0.7" signature with z of order
    sqrt(signal energy), a nominal one near zero; the offline replay (batch signatures of the recorded
    intervals, what the calibration uses) gives the live statistics exactly."""
    from cert_mppi_ros.core.dynamics import rk4_step

    plant = make_plant("bicycle")
    bank = [
        Alternative("friction x0.5", (1.0, 1.0), (0.5, 1.0)),
        Alternative("steering x0.7", (0.7, 1.0), (1.0, 1.0)),
    ]
    noise = plant.error_std(np.array([0.1, 0.1, 0.02, 0.1]))
    results = {}
    for gain in (1.0, 0.7):
        test = PredictionTest(plant, OneStepPredictor(plant), alternatives=bank, noise_std=noise)
        rng = np.random.default_rng(3)
        x, xi = np.array([0.0, 0.0, 0.0, 10.0]), np.array([0.9, 0.0])
        test.update(0.0, x, None, None)
        live, intervals = [], []
        for k in range(200):
            u = np.array([0.08 * math.sin(1.5 * k * DT), 0.0])
            x = rk4_step(plant, 0.0, x[None], (u * [gain, 1.0])[None], xi[None], DT)[0]
            anchor = test.previous
            value = test.update((k + 1) * DT, x + rng.normal(0.0, [0.1, 0.1, 0.02, 0.1]), u, xi)
            live.append(value.statistic)
            intervals.append((value.stamp_s, value.error, anchor[1], u, xi, DT))
        results[gain] = test.projections[1].max()
        trace = {
            "stamps": np.array([i[0] for i in intervals]),
            "errors": np.array([i[1] for i in intervals]),
            "previous": np.array([i[2] for i in intervals]),
            "commands": np.array([i[3] for i in intervals]),
            "reported": np.array([i[4] for i in intervals]),
            "dts": np.array([i[5] for i in intervals]),
        }
        np.testing.assert_allclose(statistic_series(test, trace), live, rtol=1e-12, atol=1e-12)
    assert results[0.7] > 8.0 and abs(results[1.0]) < 4.0, results


def test_the_oracle_snr_of_a_constant_yaw_rate_error_by_hand():
    """A yaw-rate error r from the onset for N steps integrates to D_k = r dt k: SNR^2 = (r dt / sigma)^2
    N (N^2 - 1) / 12."""
    from cert_mppi_ros.experiments.monitor import oracle_snr

    times = np.arange(300) * DT
    effect = np.zeros((300, 4))
    effect[100:, 2] = 0.05  # rad/s from t = 2 s
    trace = {"times": times, "effect": effect, "onset": np.array(2.0)}
    n = 200
    expected = 0.05 * DT / 0.02 * math.sqrt(n * (n * n - 1) / 12)
    assert oracle_snr(trace, [0.1, 0.1, 0.02, 0.1]) == pytest.approx(expected, rel=1e-9)
    assert oracle_snr({**trace, "effect": np.zeros((300, 4))}, [0.1, 0.1, 0.02, 0.1]) == 0.0


def test_the_oracle_delay_of_a_constant_yaw_rate_error_by_hand():
    """The same error: SNR after n samples from the onset is (r dt / sigma) sqrt(n (n^2 - 1) / 12), so the
    oracle's delay is (n - 1) dt for the smallest n with SNR >= z_{1-alpha}; a weaker effect takes longer,
    none never arrives."""
    from scipy.stats import norm

    from cert_mppi_ros.experiments.monitor import oracle_delay

    times = np.arange(300) * DT
    std = [0.1, 0.1, 0.02, 0.1]
    for rate, alpha in ((0.05, 0.01), (0.05, 0.1), (0.01, 0.01)):
        effect = np.zeros((300, 4))
        effect[100:, 2] = rate
        trace = {"times": times, "effect": effect, "onset": np.array(2.0)}
        n = np.arange(1, 201)
        snr = rate * DT / 0.02 * np.sqrt(n * (n * n - 1) / 12)
        first = int(n[np.argmax(snr >= norm.ppf(1 - alpha))])
        assert oracle_delay(trace, std, alpha) == pytest.approx((first - 1) * DT, abs=1e-9)
    strong = {"times": times, "effect": np.where(np.arange(300)[:, None] >= 100, 0.05, 0.0) * np.eye(4)[2]}
    weak = {"times": times, "effect": strong["effect"] / 5}
    onset = {"onset": np.array(2.0)}
    assert oracle_delay({**strong, **onset}, std, 0.01) < oracle_delay({**weak, **onset}, std, 0.01)
    assert oracle_delay({**strong, "effect": np.zeros((300, 4)), **onset}, std, 0.01) == math.inf


@pytest.mark.slow
def test_the_monitor_experiment_runs_end_to_end_from_a_first_seed(tmp_path, capsys):
    """`cert-mppi experiment monitor` on a tiny calibration: episodes from --first-seed, the summary with
    the bank's statistic, the oracle bound and the figure; a first seed inside the calibration's is refused."""
    from cert_mppi_ros.cli.main import main
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR
    from cert_mppi_ros.experiments import monitor

    model = SHIPPED_MODELS_DIR / "residual_bicycle.json"
    seeds = [1_000_000 + i for i in range(5)]
    params = monitor.episode_params(tmp_path / "cal", 32, 0.5, 2.0, False, None)
    monitor.run_episodes({"nominal": seeds}, tmp_path / "cal", params, workers=1)
    calibration = monitor.calibrate(
        tmp_path / "cal" / "traces", seeds, 2, model, SHIPPED_MODELS_DIR, alpha=0.5, bank_windows_s=(1.0,)
    )
    assert [a.name for a in calibration.alternatives] == ["friction x0.5", "steering x0.7"]
    cal_file = tmp_path / "cal.json"
    cal_file.write_text(calibration.to_json())
    size = ["--samples", "32", "--horizon", "0.5", "--bicycle-duration", "2", "--workers", "1"]
    common = ["experiment", "monitor", "--out", str(tmp_path / "x"), "--calibration", str(cal_file), *size]
    assert main([*common, "--episodes", "2", "--fault-episodes", "1", "--first-seed", "7", "--json"]) == 0
    summary = json.loads((tmp_path / "x" / "monitor" / "summary.json").read_text())
    assert summary["by_alpha"]["0.5"]["nominal"]["episodes"] == 2
    assert summary["oracle"]["other_vehicle"]["median_snr"] > 0  # the only onset inside 2 s episodes
    assert 0.0 <= summary["oracle"]["other_vehicle"]["delay_le_1s_rate"] <= 1.0
    assert sorted(p.name for p in (tmp_path / "x" / "monitor" / "traces").glob("nominal_*")) == [
        "nominal_seed7.npz",
        "nominal_seed8.npz",
    ]
    assert (tmp_path / "x" / "monitor" / "delay_vs_false_alarms.png").stat().st_size > 0
    assert '"false_alarm_rate"' in capsys.readouterr().out
    # --report-only evaluates the recorded traces again (here: the same calibration, the same summary) and
    # runs nothing; an episode without a trace is refused, not run
    written = (tmp_path / "x" / "monitor" / "summary.json").read_text()
    (tmp_path / "x" / "monitor" / "summary.json").unlink()
    again = [*common, "--fault-episodes", "1", "--first-seed", "7", "--report-only"]
    assert main([*again, "--episodes", "2"]) == 0
    assert (tmp_path / "x" / "monitor" / "summary.json").read_text() == written
    capsys.readouterr()
    assert main([*again, "--episodes", "3"]) == 2
    assert "--report-only: 1 of the 8 episodes have no trace" in capsys.readouterr().err
    assert not (tmp_path / "x" / "monitor" / "traces" / "nominal_seed9.npz").exists()
    assert main([*common, "--episodes", "2", "--first-seed", str(monitor.CALIBRATION_SEED0)]) == 2
    assert "first-seed=1000000" in capsys.readouterr().err


def test_a_calibration_without_the_bank_is_the_drift_statistic_alone(tmp_path):
    """calibrate(alternatives=()) (the shipped form): no bank fields, and the test's statistic is the drift's."""
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR
    from cert_mppi_ros.experiments import monitor

    seeds = [1_000_000 + i for i in range(4)]
    params = monitor.episode_params(tmp_path, 32, 0.5, 2.0, False, None)
    monitor.run_episodes({"nominal": seeds}, tmp_path, params, workers=1)
    model = SHIPPED_MODELS_DIR / "residual_bicycle.json"
    plain = monitor.calibrate(
        tmp_path / "traces", seeds, 2, model, SHIPPED_MODELS_DIR, alpha=0.5, alternatives=()
    )
    assert plain.alternatives == () and plain.bank_windows_s == () and plain.bank_scales == ()
    assert MonitorCalibration.from_dict(json.loads(plain.to_json())).threshold() == plain.threshold()
