"""Replay a recorded episode's prediction test offline and compare its alarm with the recorded one.

The certificate monitor's prediction test is a pure function of the raw odometry, the commands and the
reported xi it received (:class:`~cert_mppi_ros.certify.prediction_test.PredictionWatch`), all of them in
the bag. :func:`replay_monitor_alarm` feeds them, in stamp order, to a fresh watch built from the monitor's
recorded parameters, and compares the first alarm's stamp with the one in the recorded ERROR status
(``... at t=X s ...``): -1 stands for "no alarm". ``cert-mppi replay`` adds it to its report.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from cert_mppi_ros.data.bag import deserialize, read_bag
from cert_mppi_ros.ros import topics

ALARM = re.compile(r"^model prediction test: .* at t=([0-9.]+) s")


def recorded_alarm_s(bag: Path) -> float | None:
    """The stamp [s] of the recorded monitor's first prediction alarm (None: it never alarmed)."""
    for m in read_bag(bag, [topics.CERTIFICATE_STATUS]):
        match = ALARM.match(deserialize(m.data, m.msgtype).message)
        if match:
            return float(match.group(1))
    return None


def replayed_alarm_s(bag: Path, monitor_params: dict[str, Any]) -> tuple[float | None, int] | None:
    """(first alarm stamp [s] or None, measurements checked) of the prediction test replayed over the bag's
    odometry, commands and xi; None when the recorded monitor ran no prediction test (parameter off, or
    no calibration for its model)."""
    from cert_mppi_ros.certify.prediction_test import StampedInputs, load_prediction_watch
    from cert_mppi_ros.core.messages import covariance_from_odometry, state_from_odometry
    from cert_mppi_ros.plants.benchmark import get_benchmark
    from cert_mppi_ros.ros.conversions import array_from_vector, stamp_to_ns

    if not monitor_params.get("watch_prediction", True):
        return None
    benchmark = monitor_params.get("benchmark", "bicycle")
    alpha = float(monitor_params.get("alpha", 0.0)) or None
    watch, _ = load_prediction_watch(
        benchmark,
        monitor_params.get("rollout_model", ""),
        monitor_params.get("calibration", ""),
        alpha,
        bool(monitor_params.get("latch_error", True)),
    )
    if watch is None:
        return None
    plant = watch.test.plant
    layout = get_benchmark(benchmark).odometry
    inputs = StampedInputs(keep=1_000_000)
    odometry: list[tuple[int, np.ndarray, np.ndarray]] = []
    for m in read_bag(bag, [topics.ODOM_MEASURED, topics.COMMAND, topics.EXTRINSIC]):
        msg = deserialize(m.data, m.msgtype)
        stamp = stamp_to_ns(msg.header.stamp)
        if m.topic == topics.ODOM_MEASURED:
            odometry.append((stamp, state_from_odometry(msg, layout), covariance_from_odometry(msg, layout)))
        elif m.topic == topics.COMMAND:
            inputs.add_command(stamp, array_from_vector(msg, plant.control_dim))
        else:
            inputs.add_extrinsic(stamp, array_from_vector(msg, plant.extrinsic_dim))
    alarm = None
    for stamp, state, covariance in sorted(odometry, key=lambda item: item[0]):
        value = watch.measurement_ns(stamp, state, inputs, covariance)
        if alarm is None and value is not None and value.level == "ERROR":
            alarm = stamp * 1e-9
    return alarm, watch.checked


def replay_monitor_alarm(bag: Path, params: dict[str, dict[str, Any]]) -> Any:
    """A :class:`~cert_mppi_ros.rostools.replay.Comparison` "monitor alarm [s]" (recorded vs replayed first
    alarm stamp, -1 for none), or None when the recorded run had no prediction test."""
    from cert_mppi_ros.rostools.replay import Comparison

    replayed = replayed_alarm_s(Path(bag), params.get("certificate_monitor", {}))
    if replayed is None:
        return None
    alarm, _ = replayed
    recorded = recorded_alarm_s(Path(bag))
    comparison = Comparison("monitor alarm [s]", 1e-6)  # the message prints 2 decimals: compared to them
    comparison.add(0, _alarm_value(recorded), _alarm_value(alarm))
    return comparison


def _alarm_value(stamp_s: float | None) -> np.ndarray:
    return np.array([-1.0 if stamp_s is None else round(stamp_s, 2)])
