"""Reference paths, waypoint CSV parsing, schedules and scenarios."""

import numpy as np
import pytest

from cert_mppi_ros.core.errors import ConfigError, PathError
from cert_mppi_ros.core.paths import ReferencePath, double_lane_change, load_waypoints_csv
from cert_mppi_ros.plants.scenario import Schedule, TrackingScenario, double_lane_change_scenario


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


@pytest.mark.parametrize(
    ("points", "spacing", "message"),
    [
        ([[0.0, 0.0], [1e300, 0.0]], 0.25, r"x=1e\+300 m is beyond the bound \|x\|, \|y\| <= 1e\+06 m"),
        ([[0.0, 0.0], [1e8, 0.0]], 0.25, r"row 1: x=1e\+08 m is beyond the bound"),
        ([[0.0, 0.0], [0.0, -2e6]], 0.25, r"y=-2e\+06 m is beyond"),
        ([[0.0, 0.0], [np.inf, 0.0]], 0.25, "non-finite coordinate in row 1"),
        ([[-9e5, 0.0], [9e5, 0.0]], 0.25, r"path length 1\.8e\+06 m exceeds the maximum 100000 m"),
        ([[0.0, 0.0], [5e4, 0.0]], 0.01, r"would take 5e\+06 points, more than the maximum 1000000"),
        ([[0.0, 0.0], [1.0, 0.0]], 0.0, "spacing=0.0 must be"),
    ],
    ids=["1e300", "1e8", "y-2e6", "inf", "too-long", "too-many-points", "zero-spacing"],
)
def test_far_or_huge_paths_are_refused_before_allocating(points, spacing, message):
    import tracemalloc

    tracemalloc.start()
    try:
        with pytest.raises(PathError, match=message):
            ReferencePath.from_waypoints(np.array(points), spacing=spacing)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, f"{peak} bytes allocated before refusing"


def test_a_path_just_within_the_limits_is_built():
    from cert_mppi_ros.core.paths import MAX_COORDINATE, MAX_PATH_LENGTH

    corner = MAX_PATH_LENGTH / 2 - 1.0
    points = np.array(
        [[MAX_COORDINATE, 0.0], [MAX_COORDINATE - corner, 0.0], [MAX_COORDINATE - corner, corner]]
    )
    path = ReferencePath.from_waypoints(points, spacing=10.0)
    assert path.length == pytest.approx(2 * corner, rel=1e-4)  # the corner is cut by < 1 spacing
    assert len(path.s) == int(np.ceil(2 * corner / 10.0)) + 1
