"""Message <-> array conversions, input gate, stamp sync and parameter specs (no ROS processes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cert_mppi_ros.core.errors import ConfigError, NonFiniteError, ShapeError
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.scenario import double_lane_change_scenario
from cert_mppi_ros.plants.simulate import run_closed_loop
from cert_mppi_ros.ros import conversions as cv
from cert_mppi_ros.ros.gate import InputGate, StampSync, call_steps, is_call_stamp
from cert_mppi_ros.ros.params import ParamSpec, help_text


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.9, math.pi - 1e-6, 3.5])
def test_yaw_quaternion_round_trip(yaw):
    back = cv.quaternion_to_yaw(*cv.yaw_to_quaternion(yaw))
    assert abs(math.remainder(back - yaw, 2 * math.pi)) < 1e-12
    # scale invariance: an unnormalized quaternion gives the same yaw
    q = np.array(cv.yaw_to_quaternion(yaw)) * 3.0
    assert abs(math.remainder(cv.quaternion_to_yaw(*q) - yaw, 2 * math.pi)) < 1e-12


def test_unwrap_to_keeps_heading_continuous():
    assert cv.unwrap_to(-3.1, 3.1) == pytest.approx(-3.1 + 2 * math.pi)
    assert cv.unwrap_to(0.2, 0.1 + 4 * math.pi) == pytest.approx(0.2 + 4 * math.pi)


@pytest.mark.parametrize("benchmark, n", [("bicycle", 4), ("duffing", 2)])
def test_odometry_round_trip_with_covariance(benchmark, n):
    rng = np.random.default_rng(0)
    state = rng.normal(size=n)
    root = rng.normal(size=(n, n))
    cov = root @ root.T
    msg = cv.odometry_from_state(state, 1_234_567_890, benchmark, covariance=cov)
    assert cv.stamp_to_ns(msg.header.stamp) == 1_234_567_890
    np.testing.assert_allclose(cv.state_from_odometry(msg, benchmark), state, atol=1e-12)
    back = cv.covariance_from_odometry(msg, benchmark)
    expected = cov.copy()
    if benchmark == "bicycle":  # pose (x, y, psi) / twist (v) cross terms have no place in Odometry
        expected[:3, 3] = expected[3, :3] = 0.0
    else:
        expected[0, 1] = expected[1, 0] = 0.0
    np.testing.assert_allclose(back, expected, atol=1e-12)


def test_a_layout_that_is_not_ours_round_trips_and_a_bad_one_is_refused():
    """A plant with another state layout is one OdometryLayout, not a branch: a 5-state vehicle with a yaw
    rate and a lateral speed travels through Odometry and back, covariance included, and the existing
    benchmarks' records give the documented fields."""
    from cert_mppi_ros.core.messages import OdometryLayout
    from cert_mppi_ros.plants.benchmark import get_benchmark

    layout = OdometryLayout(("position.x", "position.y", "yaw", "linear.x", "angular.z"))
    state = np.array([3.0, -1.0, 0.4, 7.5, 0.2])
    cov = np.diag([0.01, 0.02, 0.003, 0.04, 0.005])
    cov[3, 4] = cov[4, 3] = 0.001  # twist-twist: kept
    cov[0, 3] = cov[3, 0] = 0.002  # pose-twist: no place in Odometry
    msg = cv.odometry_from_state(state, 10, layout, covariance=cov)
    assert msg.twist.twist.angular.z == pytest.approx(0.2) and msg.twist.covariance[5 * 6 + 0] == 0.001
    np.testing.assert_allclose(cv.state_from_odometry(msg, layout), state, atol=1e-12)
    expected = cov.copy()
    expected[0, 3] = expected[3, 0] = 0.0
    np.testing.assert_allclose(cv.covariance_from_odometry(msg, layout), expected, atol=1e-15)
    msg.twist.twist.angular.z = float("nan")
    with pytest.raises(NonFiniteError, match=r"twist\.angular\.z"):
        cv.state_from_odometry(msg, layout)
    for bad in ((), ("position.x", "position.x"), ("position.w",)):
        with pytest.raises(ConfigError, match="odometry layout"):
            OdometryLayout(bad)
    assert get_benchmark("bicycle").odometry.fields == ("position.x", "position.y", "yaw", "linear.x")
    assert get_benchmark("bicycle").heading_state == 2 and get_benchmark("duffing").heading_state is None


def test_non_finite_fields_are_named():
    msg = cv.odometry_from_state(np.zeros(4), 0, "bicycle")
    msg.twist.twist.linear.x = float("nan")
    with pytest.raises(NonFiniteError, match=r"twist\.linear\.x"):
        cv.state_from_odometry(msg, "bicycle")
    msg = cv.odometry_from_state(np.zeros(4), 0, "bicycle")
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(NonFiniteError, match="quaternion"):
        cv.state_from_odometry(msg, "bicycle")
    vec = cv.vector_from_array([0.1, 0.2], 5)
    vec.vector.y = float("inf")
    with pytest.raises(NonFiniteError, match=r"vector\.y"):
        cv.array_from_vector(vec, 2)
    with pytest.raises(NonFiniteError):
        cv.odometry_from_state(np.array([0, np.nan, 0, 0]), 0, "bicycle")
    with pytest.raises(ShapeError, match=r"expected shape \(4,\)"):
        cv.odometry_from_state(np.zeros(3), 0, "bicycle")
    with pytest.raises(ConfigError, match="benchmark"):
        cv.state_from_odometry(msg, "boat")


def test_vector_and_path_round_trip():
    vec = cv.vector_from_array(np.array([0.25, -1.5]), 3_000_000_000, "base_link")
    np.testing.assert_array_equal(cv.array_from_vector(vec, 2), [0.25, -1.5])
    assert vec.vector.z == 0.0 and vec.header.stamp.sec == 3
    with pytest.raises(ShapeError):
        cv.vector_from_array(np.zeros(4), 0)
    points = np.stack([np.linspace(0, 10, 21), np.sin(np.linspace(0, 3, 21))], -1)
    path = cv.path_from_points(points, 0)
    np.testing.assert_allclose(cv.points_from_path(path), points)
    path.poses[3].pose.position.y = float("nan")
    with pytest.raises(NonFiniteError, match="pose 3"):
        cv.points_from_path(path)
    markers = cv.rollout_markers(np.zeros((3, 5, 2)), 0)
    assert [m.id for m in markers.markers] == [0, 1, 2] and len(markers.markers[0].points) == 5


def test_status_helpers():
    status = cv.make_status("x", "ERROR", "bad", {"gamma": 1.23456789, "ok": False})
    assert cv.status_level(status) == "ERROR"
    assert cv.status_values(status) == {"gamma": "1.23457", "ok": "False"}
    with pytest.raises(ConfigError):
        cv.make_status("x", "FATAL", "")


def test_input_gate_reasons():
    gate = InputGate(frame_ids={"/odom": "odom"}, max_age_ns=200_000_000)
    assert gate.check("/odom", 1_000_000_000, "odom", 1_000_000_000) is None
    assert "frame_id" in gate.check("/odom", 2_000_000_000, "map", 2_000_000_000)
    assert "out of order" in gate.check("/odom", 900_000_000, "odom", 2_000_000_000)
    assert "stale" in gate.check("/odom", 1_500_000_000, "odom", 2_000_000_000)
    assert gate.check("/odom", 1_900_000_000, "odom", 2_000_000_000) is None
    assert dict(gate.drops) == {"frame_id": 1, "out_of_order": 1, "stale": 1}


def test_stamp_sync_releases_complete_steps_in_order():
    sync = StampSync(["a", "b"])
    assert sync.add("a", 2, "a2") == []
    assert sync.add("a", 1, "a1") == []
    assert sync.add("b", 1, "b1") == [(1, {"a": "a1", "b": "b1"})]
    assert sync.add("b", 3, "b3") == []
    # step 3 completing discards the incomplete step 2
    assert sync.add("a", 3, "a3") == [(3, {"a": "a3", "b": "b3"})]
    assert sync.discarded == 1 and sync.pending == {}
    with pytest.raises(ConfigError):
        sync.add("c", 1, None)


def test_call_steps_match_the_offline_closed_loop():
    scenario = double_lane_change_scenario(duration=3.0)
    plant = make_plant("bicycle")
    times = []

    class Recorder:
        def reset(self):
            pass

        def command(self, time, state, extrinsic):
            times.append(time)
            return np.zeros(2)

    run_closed_loop(plant, scenario, Recorder(), control_rate=20.0)
    offline = sorted(int(round(t / scenario.dt)) for t in times)
    assert sorted(call_steps(scenario.steps, scenario.dt, 20.0)) == offline
    assert offline[:5] == [0, 3, 5, 8, 10]
    assert [is_call_stamp(int(k * 20_000_000), 0.02, 20.0) for k in range(6)] == [1, 0, 0, 1, 0, 1]
    with pytest.raises(ConfigError):
        call_steps(10, 0.02, 60.0)


def test_param_spec_checks_and_help():
    spec = ParamSpec("rate", 50.0, "plant rate", low=1.0, high=100.0)
    assert spec.check(20.0) is None
    assert "below its minimum" in spec.check(0.5)
    assert "must be a number" in spec.check("x")
    assert "must be finite" in spec.check(float("nan"))
    assert "not one of" in ParamSpec("mode", "a", "", choices=("a", "b")).check("c")
    assert "true or false" in ParamSpec("flag", False, "").check(1)
    text = help_text("plant", "Simulate.", [spec])
    assert "rate (default 50.0): plant rate (range [1.0, 100.0])" in text


def test_input_gate_reject_restores_the_previous_stamp():
    gate = InputGate()
    assert gate.check("/x", 10, "", 0) is None
    assert gate.check("/x", 20, "", 0) is None
    gate.reject("/x")  # the message at 20 was malformed after all
    assert gate.check("/x", 10, "", 0) is not None  # still out of order w.r.t. 10
    assert gate.check("/x", 15, "", 0) is None


@pytest.mark.parametrize("node", ["plant", "estimator", "controller", "certificate_monitor", "recorder"])
def test_every_node_prints_help_without_starting_ros(node, capsys):
    import importlib

    from cert_mppi_ros.rostools.launch import NODE_MODULES

    module = importlib.import_module(NODE_MODULES[node])
    assert module.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {node} ") and "parameters (set with --ros-args" in out
    for spec in module.SPECS:
        assert f"  {spec.name} (default " in out


def test_cli_commands_register():
    from cert_mppi_ros.cli.main import build_parser

    parser = build_parser({k: f"cert_mppi_ros.cli.{k}" for k in ("echo", "replay", "demo")})
    args = parser.parse_args(["replay", "bags/x", "--steps", "5"])
    assert args.steps == 5 and args.bag == "bags/x"
    args = parser.parse_args(["demo", "--set", "controller.samples=200", "--duration", "3"])
    assert args.set == ["controller.samples=200"] and args.duration == 3.0
    args = parser.parse_args(["echo", "/certificate/status", "--once"])
    assert args.once and args.topic == "/certificate/status"


def test_a_renamed_parameter_is_refused_live_and_upgraded_in_a_recording():
    """`predictor` became `model` (its `nominal` became `plant`): a node that is given the old name refuses
    it naming both; a bag recorded before the rename is read in today's names, so it replays as it ran."""
    from cert_mppi_ros.ros.params import renamed_error, upgrade_recorded

    old = {"predictor": "nominal", "samples": 256}
    assert upgrade_recorded("controller", old) == {"model": "plant", "samples": 256}
    assert upgrade_recorded("controller", {"predictor": "koopman"})["model"] == "koopman"
    assert upgrade_recorded("controller", {"predictor": "", "model": "csode"}) == {"model": "csode"}
    assert upgrade_recorded("plant", {"predictor": "x"}) == {"predictor": "x"}  # another node's own name
    message = renamed_error("controller", {"predictor": "nominal", "model": "residual"})
    assert message is not None and "predictor='nominal' was renamed model" in message
    assert renamed_error("controller", {"predictor": "", "model": "residual"}) is None
