"""Reference paths, waypoint CSV parsing, schedules and scenarios."""

import numpy as np
import pytest

from cert_mppi_ros.core.errors import ConfigError, PathError
from cert_mppi_ros.core.paths import ReferencePath, double_lane_change, load_waypoints_csv
from cert_mppi_ros.core.scenario import Schedule, TrackingScenario, double_lane_change_scenario


def test_double_lane_change_geometry():
    path = double_lane_change(120.0)
    y_at = lambda x: np.interp(x, path.x, path.y)  # noqa: E731
    assert abs(y_at(0.0)) < 0.05
    assert 3.3 < path.y.max() < 3.7 and 45.0 < path.x[np.argmax(path.y)] < 65.0  # the left lane
    assert y_at(120.0) == pytest.approx(4.05 - 5.7, abs=0.05)
    assert np.all(np.diff(path.s) > 0)


def test_projection_signed_lateral_error():
    path = ReferencePath.from_waypoints(np.array([[0.0, 0.0], [10.0, 0.0]]))
    s, lateral = path.project(np.array([[3.0, 0.5], [7.0, -0.25]]))
    np.testing.assert_allclose(s, [3.0, 7.0])
    np.testing.assert_allclose(lateral, [0.5, -0.25])


def test_waypoint_csv_round_trip(tmp_path):
    path = double_lane_change(60.0, spacing=1.0)
    file = tmp_path / "wp.csv"
    path.to_csv(file)
    loaded = load_waypoints_csv(file, spacing=1.0)
    assert loaded.length == pytest.approx(path.length, rel=1e-3)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("x,y\n0,0\n1,abc\n", ":3: not a number"),
        ("x,y\n0,0\n1\n", "expected 2 columns"),
        ("x,y\n0,0\n", "at least 2"),
        ("x,y\n0,0\n1,nan\n", "non-finite"),
        ("x,y\n0,0\n0,0\n", "coincide"),
    ],
)
def test_malformed_waypoint_csv_is_named(tmp_path, text, message):
    file = tmp_path / "bad.csv"
    file.write_text(text)
    with pytest.raises(PathError, match=message):
        load_waypoints_csv(file)


def test_schedule_parse_and_lookup():
    sched = Schedule.parse("0:0.9,2;5:0.3,2", width=2)
    np.testing.assert_allclose(sched.at([0.0, 4.99, 5.0, 9.0]), [[0.9, 2], [0.9, 2], [0.3, 2], [0.3, 2]])
    with pytest.raises(ConfigError, match="expected 2 values"):
        Schedule.parse("0:0.9", width=2)
    with pytest.raises(ConfigError, match="start at 0"):
        Schedule(np.array([1.0]), np.array([[0.5]]))


def test_friction_outside_range_is_refused():
    good = double_lane_change_scenario()
    with pytest.raises(ConfigError, match=r"mu=0\.1"):
        TrackingScenario(
            benchmark="bicycle",
            duration=5.0,
            extrinsic=Schedule.constant([0.1, 0.0]),
            initial_state=good.initial_state,
            path=good.path,
        )


def test_non_finite_initial_state_is_refused():
    good = double_lane_change_scenario()
    with pytest.raises(ConfigError, match="initial_state"):
        TrackingScenario("bicycle", 5.0, good.extrinsic, np.array([0.0, np.nan, 0, 10]), path=good.path)


def test_default_scenario_has_friction_drop_at_five_seconds():
    sc = double_lane_change_scenario()
    assert sc.extrinsic.at(4.98)[0] == 0.9 and sc.extrinsic.at(5.0)[0] == 0.3
    assert sc.steps == 600
