"""Estimator and certificate monitor as live processes under faults (issue 12, items 6 and 8): stamp jitter
on wall-clock stamps, gross measurement faults and isolated outliers, repeated re-initializations.

The inputs are a bicycle trajectory simulated offline (the plant model, seeded noise at the shipped
filter's R) published by a probe, so stamps and faults are under the test's control."""

from __future__ import annotations

import itertools
import re
import time

import numpy as np
import pytest

from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import (
    odometry_from_state,
    stamp_to_ns,
    state_from_odometry,
    status_level,
    status_values,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(131)
DT_NS = 20_000_000  # 50 Hz
NOISE_STD = np.array([0.1, 0.1, 0.02, 0.1])  # the shipped bicycle filter's R (docs/koopman.md)
STEPS = 300


@pytest.fixture(scope="module")
def trajectory():
    """True states (STEPS+1, 4), controls (STEPS, 2), xi (STEPS+1, 2) and seeded measurements (STEPS+1, 4)."""
    from cert_mppi_ros.plants import make_plant
    from cert_mppi_ros.plants.simulate import simulate_batch

    t = np.arange(STEPS) * 0.02
    controls = np.stack([0.05 * np.sin(0.8 * t), 0.3 * np.cos(0.5 * t)], -1)
    xi = np.tile([0.9, 0.0], (STEPS + 1, 1))
    states = simulate_batch(
        make_plant("bicycle"), np.array([[0.0, 0.0, 0.0, 10.0]]), controls[None], xi[None, :-1], 0.02
    )[0]
    measured = states + np.random.default_rng(7).normal(size=states.shape) * NOISE_STD
    return states, controls, xi, measured


@pytest.fixture
def ros(tmp_path):
    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        yield launch, probe


def _statuses(diags, name):
    return [s for _, a in diags for s in a.status if is_node_status(s.name, name)]


def _ready(probe, launch, status):
    for topic in (topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC, topics.RESIDUAL):
        assert probe.wait_for_subscribers(topic, 1, 30), f"nobody subscribed to {topic}"
    assert probe.spin_until(lambda: bool(status), 60, launch.check_alive), "the monitor published no status"


def _send(probe, trajectory, k, stamp, measured=None):
    _, controls, xi, noisy = trajectory
    control = controls[k - 1] if k > 0 else np.zeros(2)
    probe.publisher(topics.EXTRINSIC).publish(vector_from_array(xi[k], stamp, "extrinsic"))
    probe.publisher(topics.CONTROL_APPLIED).publish(vector_from_array(control, stamp, "base_link"))
    y = noisy[k] if measured is None else measured
    probe.publisher(topics.ODOM_MEASURED).publish(odometry_from_state(y, stamp, "bicycle"))
    probe.spin(0.004)


def _estimates(estimates):
    return {stamp_to_ns(m.header.stamp): state_from_odometry(m, "bicycle") for _, m in estimates}


def test_jittered_wall_clock_stamps_are_filtered_not_reinitialized(ros, trajectory):
    """±5 ms of stamp jitter on 1.8e9 s wall-clock stamps: before, every step re-initialized (the estimate
    was the raw measurement, x RMSE 0.099 m) and the monitor said OK while checking nothing."""
    launch, probe = ros
    states, _, _, noisy = trajectory
    diags = probe.subscribe(topics.DIAGNOSTICS)
    status = probe.subscribe(topics.CERTIFICATE_STATUS)
    estimates = probe.subscribe(topics.ESTIMATE)
    launch.start("estimator", {"use_sim_time": True})
    launch.start("certificate_monitor", {"use_sim_time": True, "status_period": 0.2})
    _ready(probe, launch, status)
    base = 1_800_000_000 * 1_000_000_000  # ns: a wall-clock stamp
    jitter = np.random.default_rng(3).integers(-5_000_000, 5_000_000, size=STEPS + 1)
    stamps = [base + k * DT_NS + int(jitter[k]) for k in range(STEPS + 1)]
    for k in range(STEPS + 1):
        _send(probe, trajectory, k, stamps[k])
    assert probe.spin_until(lambda: len(estimates) >= STEPS + 1, 30, launch.check_alive), len(estimates)
    got = _estimates(estimates)
    est = np.array([got[s] for s in stamps])
    settle = 25
    rmse = np.sqrt(np.mean((est[settle:] - states[settle:]) ** 2, axis=0))
    raw = np.sqrt(np.mean((noisy[settle:] - states[settle:]) ** 2, axis=0))
    assert rmse[0] < 0.5 * raw[0] and rmse[1] < 0.5 * raw[1], (rmse, raw)

    def settled():
        est_status = _statuses(diags, "estimator")
        return est_status and status_values(est_status[-1]).get("steps") == str(STEPS + 1)

    assert probe.spin_until(settled, 10, launch.check_alive)
    values = status_values(_statuses(diags, "estimator")[-1])
    assert values["resets"] == "1" and values["gated_measurements"] == "0", values
    assert status_level(_statuses(diags, "estimator")[-1]) == "OK"
    assert probe.spin_until(
        lambda: int(status_values(status[-1][1]).get("residual_steps", 0)) >= STEPS - 1,
        10,
        launch.check_alive,
    )
    final = status[-1][1]
    assert status_level(final) == "OK" and "residual within" in final.message, final.message
    print(f"jitter: estimate RMSE {rmse.round(4)} vs measurement {raw.round(4)}; monitor {final.message}")


FAULTS = {  # state index, offset: 300, 50 and 50 sigma
    "y +-30 m": (1, 30.0),
    "heading +-1 rad": (2, 1.0),
    "speed +-5 m/s": (3, 5.0),
}


def test_gross_measurement_faults_are_rejected_and_end_in_error_isolated_outliers_warn(ros, trajectory):
    """Alternating gross faults (before: OK, worst ratio 0.32, absorbed into the estimate): rejected by the
    estimator's innovation gate (WARN naming the stamp and the NIS), ERROR 'measurements the estimator
    cannot explain' on /certificate/status within max_gated = 5 measurement periods; an isolated outlier
    is only a WARN, and never enters the estimate."""
    launch, probe = ros
    states, _, _, noisy = trajectory
    diags = probe.subscribe(topics.DIAGNOSTICS)
    status = probe.subscribe(topics.CERTIFICATE_STATUS)
    estimates = probe.subscribe(topics.ESTIMATE)
    launch.start("estimator", {"use_sim_time": True})
    monitor = {"use_sim_time": True, "latch_error": False, "max_gated": 5, "window": 50, "status_period": 0.2}
    launch.start("certificate_monitor", monitor)
    _ready(probe, launch, status)
    k = 0

    def send_until(stop, fault=None):
        nonlocal k
        sent = []
        while k < stop:
            y = noisy[k].copy()
            if fault is not None:
                index, size = fault
                y[index] += size if k % 2 == 0 else -size
            _send(probe, trajectory, k, k * DT_NS, y)
            sent.append(k)
            k += 1
        return sent

    send_until(60)
    assert probe.spin_until(lambda: status_level(status[-1][1]) == "OK", 10, launch.check_alive)
    faulty: list[int] = []
    reactions = {}
    for name, fault in FAULTS.items():
        start = k
        wall = time.monotonic()
        faulty += send_until(start + 12, fault)

        def cannot_explain():
            s = status[-1][1]
            return status_level(s) == "ERROR" and "measurements the estimator cannot explain" in s.message

        assert probe.spin_until(cannot_explain, 10, launch.check_alive), (name, status[-1][1].message)
        latency = time.monotonic() - wall
        t_error = float(re.search(r"t=([0-9.]+) s", status[-1][1].message).group(1))
        reactions[name] = (t_error - start * 0.02, latency)
        assert -1e-6 <= t_error - start * 0.02 <= 4 * 0.02 + 1e-6, (name, status[-1][1].message)  # 5th fault
        gate_warnings = [s for s in _statuses(diags, "estimator") if "innovation gate" in s.message]
        assert gate_warnings and status_level(gate_warnings[-1]) == "WARN", name
        assert f"t={start * 0.02:.3f} s" in gate_warnings[-1].message and "NIS" in gate_warnings[-1].message
        send_until(k + 60)  # clean measurements: one window later the ERROR clears (latch_error false)
        assert probe.spin_until(lambda: status_level(status[-1][1]) != "ERROR", 10, launch.check_alive), name
    outlier = k + 5
    send_until(outlier)
    faulty += send_until(outlier + 1, (1, 30.0))
    send_until(outlier + 12)
    assert probe.spin_until(lambda: "isolated outliers" in status[-1][1].message, 10, launch.check_alive), (
        status[-1][1].message
    )
    assert status_level(status[-1][1]) == "WARN"
    assert probe.spin_until(lambda: len(estimates) >= k, 20, launch.check_alive)
    got = _estimates(estimates)
    error = np.array([np.abs(got[j * DT_NS] - states[j]) for j in faulty])
    # no fault entered the estimate: within 0.5 m / 0.1 rad / 0.5 m/s of the truth at every faulty step
    assert (error.max(0) < [0.5, 0.5, 0.1, 0.5]).all(), error.max(0)
    assert not any(status_level(s) == "ERROR" for _, s in status if f"t={outlier * 0.02:.2f} s" in s.message)

    def counted():
        return status_values(_statuses(diags, "estimator")[-1]).get("steps") == str(k)

    assert probe.spin_until(counted, 10, launch.check_alive)  # /diagnostics is periodic: the final counts
    values = status_values(_statuses(diags, "estimator")[-1])
    assert int(values["gated_measurements"]) == len(faulty) and values["resets"] == "1", values
    for launched in launch.nodes.values():
        assert launched.alive(), launched.name
    print("reaction (stamp delay after the first fault, wall latency after sending the block):", reactions)


def test_repeated_reinitialization_is_an_error_and_unchecked_residuals_a_warning(ros):
    """Residuals that are all re-initializations (what the estimator published on every jittered step):
    before, OK 'certificates hold' while nothing was checked; now ERROR after more than max_resets within
    reset_window, and WARN 'no residual checked' when resets are allowed."""
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    common = {"use_sim_time": True, "status_period": 0.2, "info_models": []}
    launch.start("certificate_monitor", {**common, "max_resets": 3}, name="monitor_strict")
    launch.start(
        "certificate_monitor", {**common, "max_resets": 1000, "residual_timeout": 1.0}, name="monitor_lax"
    )
    assert probe.wait_for_subscribers(topics.RESIDUAL, 2, 30)
    assert probe.spin_until(
        lambda: _statuses(diags, "monitor_strict") and _statuses(diags, "monitor_lax"), 60, launch.check_alive
    )
    for k in range(100):  # 2 s of stamps, every step a reset
        probe.publisher(topics.RESIDUAL).publish(vector_from_array([0.0, 0.0, 1.0], k * DT_NS, "estimator"))
        probe.spin(0.004)

    def level(name, wanted, text):
        found = _statuses(diags, name)
        return found and status_level(found[-1]) == wanted and text in found[-1].message

    assert probe.spin_until(
        lambda: level("monitor_strict", "ERROR", "re-initialized 4 times"), 10, launch.check_alive
    ), _statuses(diags, "monitor_strict")[-1].message
    assert "t=0.06 s" in _statuses(diags, "monitor_strict")[-1].message  # the 4th reset
    assert probe.spin_until(
        lambda: level("monitor_lax", "WARN", "no residual checked"), 10, launch.check_alive
    ), _statuses(diags, "monitor_lax")[-1].message
    assert probe.spin_until(
        lambda: status_values(_statuses(diags, "monitor_lax")[-1]).get("estimator_resets") == "100",
        10,
        launch.check_alive,
    ), status_values(_statuses(diags, "monitor_lax")[-1])


def test_the_estimator_node_filters_with_a_pose_frame_model_in_the_wind(ros, trajectory):
    """``model_path:=`` the shipped pose-frame bilinear model: the node runs the state EKF (measurement
    'state'), with 3 m/s of wind in xi and 1.8e9 s wall-clock stamps, and its estimate beats the
    measurement (issue 15)."""
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR

    launch, probe = ros
    states, controls, _, noisy = trajectory
    windy = np.tile([0.9, 3.0], (STEPS + 1, 1))
    from cert_mppi_ros.plants import make_plant
    from cert_mppi_ros.plants.simulate import simulate_batch

    states = simulate_batch(make_plant("bicycle"), states[:1], controls[None], windy[None, :-1], 0.02)[0]
    noisy = states + np.random.default_rng(8).normal(size=states.shape) * NOISE_STD
    diags = probe.subscribe(topics.DIAGNOSTICS)
    estimates = probe.subscribe(topics.ESTIMATE)
    launch.start(
        "estimator",
        {"use_sim_time": True, "model_path": str(SHIPPED_MODELS_DIR / "koopman_bicycle_pose.npz")},
    )
    for topic in (topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC):
        assert probe.wait_for_subscribers(topic, 1, 30), f"nobody subscribed to {topic}"
    base = 1_800_000_000 * 1_000_000_000
    stamps = [base + k * DT_NS for k in range(STEPS + 1)]
    for k in range(STEPS + 1):
        _send(probe, (states, controls, windy, noisy), k, stamps[k])
    assert probe.spin_until(lambda: len(estimates) >= STEPS + 1, 30, launch.check_alive), len(estimates)
    got = _estimates(estimates)
    est = np.array([got[s] for s in stamps])
    rmse = np.sqrt(np.mean((est[25:] - states[25:]) ** 2, axis=0))
    raw = np.sqrt(np.mean((noisy[25:] - states[25:]) ** 2, axis=0))
    assert np.all(rmse < 0.6 * raw), (rmse, raw)
    assert probe.spin_until(lambda: bool(_statuses(diags, "estimator")), 10, launch.check_alive)
    values = status_values(_statuses(diags, "estimator")[-1])
    assert values["measurement"] == "state" and values["resets"] == "1", values
    print(f"pose-frame EKF in 3 m/s wind: estimate RMSE {rmse.round(4)} vs measurement {raw.round(4)}")
