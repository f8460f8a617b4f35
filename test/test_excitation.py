"""The exciter's core (no ROS): limits that name the field, a reproducible random reference inside the geofence
and the curvature bound, a local projection on a path that crosses itself, the safety envelope at every
speed, and a closed loop on the kinematic bicycle that excites the vehicle over its range and then stops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cert_mppi_ros.control.excitation import (
    DONE,
    EXCITING,
    STALE,
    STOPPING,
    WAITING,
    ExcitationLimits,
    ExcitationSettings,
    Exciter,
    apply_envelope,
    curvature_bound,
    random_dither,
    random_speed_profile,
)
from cert_mppi_ros.core.dynamics import rk4_step
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.core.paths import ReferencePath
from cert_mppi_ros.plants import KinematicBicycle

LIMITS = ExcitationLimits()  # 3..12 m/s, 4 m/s^2 lateral, 150 m geofence
TIGHT = ExcitationLimits(max_speed=8.0, max_lateral_accel=3.0, geofence_radius=90.0)  # the ROS test's
XI = np.array([[0.9, 0.0]])  # dry road, no wind


def closed_loop(
    exciter: Exciter, seconds: float, start: tuple = (10.0, -5.0, 0.7, 0.0), dt: float = 0.05
) -> dict[str, np.ndarray]:
    """Drive the kinematic bicycle (RK4, dt/2 substeps) with the exciter's commands at 1/dt Hz."""
    plant = KinematicBicycle()
    x = np.array([start], dtype=float)
    exciter.start(x[0, :3])
    times, states, commands, modes = [], [], [], []
    for k in range(round(seconds / dt)):
        u = exciter.command(k * dt, x[0])
        times.append(k * dt)
        states.append(x[0].copy())
        commands.append(u)
        modes.append(exciter.mode)
        for _ in range(2):
            x = rk4_step(plant, 0.0, x, u[None], XI, dt / 2)
    return {
        "t": np.array(times),
        "x": np.array(states),
        "u": np.array(commands),
        "mode": np.array(modes),
        "start": np.array(start),
    }


@pytest.fixture(scope="module")
def run() -> dict:
    """120 s on the bicycle, 100 s of excitation, then the stop."""
    exciter = Exciter(LIMITS, ExcitationSettings(seed=7, duration=100.0))
    out = closed_loop(exciter, 120.0)
    out["exciter"] = exciter
    return out


# -- configuration --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"max_speed": -1.0}, "max_speed"),
        ({"max_speed": float("nan")}, "max_speed"),
        ({"max_accel": 0.0}, "max_accel"),
        ({"max_decel": float("inf")}, "max_decel"),
        ({"min_speed": 12.0}, "min_speed"),
        ({"min_speed": -0.5}, "min_speed"),
        ({"steer_limit": 1.6}, "steer_limit"),
        ({"max_speed": 45.0}, "max_speed"),
        ({"geofence_radius": 0.0}, "geofence_radius"),
        ({"max_lateral_accel": "4"}, "max_lateral_accel"),
        ({"max_tracking_error": -2.0}, "max_tracking_error"),
    ],
)
def test_limits_validation_names_the_field_and_the_value(kwargs, field):
    with pytest.raises(ConfigError, match=field) as info:
        ExcitationLimits(**kwargs)
    assert repr(next(iter(kwargs.values())))[:4] in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"wheelbase": 0.0}, "wheelbase"),
        ({"steer_dither": -0.1}, "steer_dither"),
        ({"dither_hold_min": 3.0}, "dither_hold_min"),
        ({"dither_transition": 1.0}, "dither_transition"),
        ({"speed_hold_min": 20.0}, "speed_hold_min"),
        ({"curvature_distance_max": 5.0}, "curvature_distance_min"),
        ({"duration": float("nan")}, "duration"),
    ],
)
def test_settings_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        ExcitationSettings(**kwargs)


def test_a_geofence_too_small_for_the_u_turn_is_refused_naming_it():
    with pytest.raises(ConfigError, match=r"geofence_radius=80 m is too small.*needs >= 84\.0 m"):
        Exciter(
            ExcitationLimits(max_speed=8.0, max_lateral_accel=3.0, geofence_radius=80.0), ExcitationSettings()
        )
    Exciter(
        ExcitationLimits(max_speed=8.0, max_lateral_accel=3.0, geofence_radius=84.1), ExcitationSettings()
    )


# -- the reference ---------------------------------------------------------------------------------
@pytest.mark.parametrize("limits", [LIMITS, TIGHT], ids=["default", "tight"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_reference_stays_in_the_geofence_and_the_curvature_bound_for_600_s(limits, seed):
    settings = ExcitationSettings(seed=seed, duration=600.0)
    exciter = Exciter(limits, settings)
    pose = np.array([120.0, -40.0, 2.5])
    exciter.start(pose)
    path = exciter.reference
    assert path.length >= 600.0 * limits.max_speed
    radius = np.hypot(path.x - pose[0], path.y - pose[1])
    assert radius.max() <= limits.geofence_radius - settings.geofence_margin
    assert radius.max() > exciter.r_turn  # it did reach the turn radius and came back, again and again
    kappa = curvature_bound(limits, settings.wheelbase)
    assert np.abs(path.curvature).max() <= kappa + 1e-12
    # the integrated heading agrees with the curvature: smooth (no kinks between samples)
    assert np.abs(np.diff(path.heading)).max() <= kappa * settings.path_spacing + 1e-12
    chord = np.hypot(np.diff(path.x), np.diff(path.y))
    assert np.allclose(chord, settings.path_spacing, rtol=1e-4)
    # anchored at the start pose, heading along it
    assert np.allclose([path.x[0], path.y[0], path.heading[0]], pose)
    # the lateral acceleration at max_speed, and the steering it needs, are within the limits
    assert (limits.max_speed**2 * np.abs(path.curvature)).max() <= limits.max_lateral_accel + 1e-9
    assert np.arctan(settings.wheelbase * np.abs(path.curvature)).max() <= limits.steer_limit


def test_same_seed_same_reference_different_seed_different_reference():
    a, b, c = (Exciter(LIMITS, ExcitationSettings(seed=s, duration=120.0)) for s in (3, 3, 4))
    for exciter in (a, b, c):
        exciter.start([1.0, 2.0, 0.3])
    assert np.array_equal(a.reference_points(), b.reference_points())
    pa, pc = a.reference_points(), c.reference_points()
    n = min(len(pa), len(pc))
    assert np.abs(pa[:n, :2] - pc[:n, :2]).max() > 10.0


def test_same_seed_same_commands():
    runs = [closed_loop(Exciter(LIMITS, ExcitationSettings(seed=11, duration=20.0)), 25.0) for _ in range(2)]
    assert np.array_equal(runs[0]["u"], runs[1]["u"])
    other = closed_loop(Exciter(LIMITS, ExcitationSettings(seed=12, duration=20.0)), 25.0)
    assert not np.allclose(runs[0]["u"], other["u"])


def test_the_local_projection_stays_on_its_lap_where_the_path_crosses_itself():
    # a circle of radius 20 m driven twice: every point lies on the path twice, 2 pi 20 m apart
    angle = np.linspace(0.0, 4.0 * np.pi, 2001)
    path = ReferencePath.from_waypoints(np.stack([20.0 * np.sin(angle), 20.0 - 20.0 * np.cos(angle)], -1))
    lap = 2.0 * np.pi * 20.0
    point = np.array(path.sample(lap + 10.0)[:2]) + np.array([0.3, 0.0])
    s_global, _ = path.project(point[None])
    assert s_global[0] < lap  # the global nearest point is on the first lap
    s_local, lateral = path.project_local(point, lap + 5.0, lap + 45.0)
    assert abs(s_local - (lap + 10.0)) < 0.5 and abs(lateral) < 0.31


# -- the speed profile and the dither --------------------------------------------------------------------
def test_the_speed_profile_is_within_the_limits_with_bounded_acceleration():
    settings = ExcitationSettings(duration=600.0, seed=5)
    profile = random_speed_profile(LIMITS, settings, np.random.default_rng(5), initial_speed=0.0)
    t = np.arange(0.0, 600.0, 0.05)
    v = np.array([profile.speed(ti) for ti in t])
    reached = t >= np.argmax(v >= LIMITS.min_speed) * 0.05
    assert v[reached].min() >= LIMITS.min_speed - 1e-9 and v.max() <= LIMITS.max_speed + 1e-9
    slopes = np.array([profile.slope(ti) for ti in t])
    assert slopes.max() <= 0.75 * LIMITS.max_accel + 1e-9 and slopes.min() >= -0.75 * LIMITS.max_decel - 1e-9
    rate = np.diff(v) / 0.05  # the profile itself, not only its stated slope
    assert rate.max() <= 0.75 * LIMITS.max_accel + 1e-9 and rate.min() >= -0.75 * LIMITS.max_decel - 1e-9
    span = LIMITS.max_speed - LIMITS.min_speed
    assert v.max() - v[reached].min() > 0.9 * span  # the whole range is visited


def test_the_dither_is_bounded_and_band_limited():
    settings = ExcitationSettings(duration=300.0, dither_transition=0.25)
    dither = random_dither(0.05, settings, np.random.default_rng(0))
    t = np.arange(0.0, 300.0, 0.01)
    d = np.array([dither(ti) for ti in t])
    assert np.abs(d).max() <= 0.05 and d.std() > 0.05 / 3.0
    assert np.abs(np.diff(d)).max() / 0.01 <= 2 * 0.05 / 0.25 + 1e-9  # no steps: slope <= 2 A / transition
    # most of the power lies below 1 / dither_transition
    power = np.abs(np.fft.rfft(d - d.mean())) ** 2
    freq = np.fft.rfftfreq(len(d), 0.01)
    assert power[freq < 1.0 / 0.25].sum() > 0.99 * power.sum()


# -- the envelope ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("speed", [0.0, 0.5, 2.0, 5.0, 8.0, 12.0, 12.5, 15.0, -0.3])
def test_commands_respect_the_envelope_at_any_speed(speed):
    # large dithers, so the envelope has to clip
    settings = ExcitationSettings(seed=2, duration=60.0, steer_dither=0.5, accel_dither=4.0)
    exciter = Exciter(LIMITS, settings)
    exciter.start([0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    cap = min(
        LIMITS.steer_limit, math.atan(settings.wheelbase * LIMITS.max_lateral_accel / max(speed**2, 1e-12))
    )
    for k in range(400):
        point = exciter.reference.sample(exciter.progress + 0.3)
        state = np.array([point[0], point[1], point[2] + rng.normal(0, 0.2), speed]) + [
            *rng.normal(0, 0.5, 2),
            0,
            0,
        ]
        u = exciter.command(0.05 * k, state)
        assert abs(u[0]) <= cap + 1e-12
        assert -LIMITS.max_decel - 1e-12 <= u[1] <= LIMITS.max_accel + 1e-12
        if speed > LIMITS.max_speed:
            assert u[1] <= -min(LIMITS.max_decel, 2.0 * (speed - LIMITS.max_speed)) + 1e-12
        if speed < 0:
            assert u[1] >= 0.0
    assert sum(exciter.interventions.values()) > 0 and exciter.last_intervention


def test_apply_envelope_reasons():
    L = 2.5
    u, why = apply_envelope(np.array([0.4, 0.5]), 10.0, LIMITS, L)
    assert why == ["lateral_accel"] and u[0] == pytest.approx(math.atan(L * 4.0 / 100.0))
    u, why = apply_envelope(np.array([-0.7, 2.0]), 1.0, LIMITS, L)
    assert why == ["steer_limit", "max_accel"] and u.tolist() == [-0.5, 1.5]
    u, why = apply_envelope(np.array([0.0, 1.0]), 13.0, LIMITS, L)
    assert why == ["overspeed"] and u[1] == pytest.approx(-2.0)
    u, why = apply_envelope(np.array([0.0, -9.0]), -0.2, LIMITS, L)
    assert why == ["max_decel", "reverse"] and u[1] == 0.0
    u, why = apply_envelope(np.array([np.nan, 0.0]), 5.0, LIMITS, L)
    assert "non_finite" in why and u.tolist() == [0.0, -LIMITS.max_decel]
    u, why = apply_envelope(np.array([0.01, 0.2]), 5.0, LIMITS, L)
    assert why == [] and u.tolist() == [0.01, 0.2]


# -- the closed loop -----------------------------------------------------------------------------------
def test_the_closed_loop_stays_in_the_geofence_and_the_speed_limits(run):
    x, start = run["x"], run["start"]
    radius = np.hypot(x[:, 0] - start[0], x[:, 1] - start[1])
    assert radius.max() <= LIMITS.geofence_radius - 2.0
    assert x[:, 3].max() <= LIMITS.max_speed + 0.3
    assert np.abs(run["exciter"].lateral) < 1.0 and not run["exciter"].end_reason


def test_the_closed_loop_excites_the_vehicle_over_its_range(run):
    """The point of excitation: the recorded steering, accelerations and speeds cover a useful range."""
    x, u, exciting = run["x"], run["u"], run["mode"] == EXCITING
    assert exciting.sum() == round(100.0 / 0.05)
    speeds = x[exciting, 3]
    span = LIMITS.max_speed - LIMITS.min_speed
    settled = speeds[round(10.0 / 0.05) :]  # after the first ramp up from rest
    assert settled.max() - settled.min() >= 0.6 * span, (settled.min(), settled.max())
    steer_range = math.atan(2.5 * curvature_bound(LIMITS, 2.5))  # the largest steering the path needs
    assert u[exciting, 0].std() >= 0.3 * steer_range, u[exciting, 0].std()
    assert u[exciting, 0].min() < -0.5 * steer_range and u[exciting, 0].max() > 0.5 * steer_range
    accel = u[exciting, 1]
    assert accel.std() >= 0.3 and accel.min() < -0.5 and accel.max() > 0.5
    # the yaw rate the vehicle did (lateral acceleration): a spread of it too
    lateral = x[exciting, 3] ** 2 * np.tan(u[exciting, 0]) / 2.5
    assert np.abs(lateral).max() >= 0.5 * LIMITS.max_lateral_accel
    assert np.abs(lateral).max() <= LIMITS.max_lateral_accel + 1e-9


def test_after_the_duration_it_brakes_to_rest_holds_and_never_reverses(run):
    x, u, mode, t = run["x"], run["u"], run["mode"], run["t"]
    after = t >= 100.0 - 1e-9
    assert set(mode[after]) <= {STOPPING, DONE} and mode[-1] == DONE
    assert (mode[~after] == EXCITING).all()
    assert x[:, 3].min() >= -1e-3  # never reversed
    stopping = mode == STOPPING
    assert (u[stopping, 1] <= 1e-12).all()  # braking only
    done_at = t[np.argmax(mode == DONE)]
    assert done_at - 100.0 <= LIMITS.max_speed / (0.5 * LIMITS.max_decel)
    assert (mode[t >= done_at] == DONE).all()  # latched
    assert np.abs(x[t >= done_at + 1.0, 3]).max() < 0.05  # at rest
    assert np.abs(u[t >= done_at + 1.0, 1]).max() < 0.2  # holding, not pushing
    assert run["exciter"].finished(120.0)


def test_stale_odometry_ends_the_run_unless_told_to_resume():
    """Default: a stale episode ends the excitation; when the odometry returns the exciter brakes to rest
    and holds instead of driving off again."""
    exciter = Exciter(LIMITS, ExcitationSettings(seed=1, duration=100.0))
    out = closed_loop(exciter, 30.0)
    exciter.hold(30.0)
    assert exciter.mode == STALE and "stale" in exciter.end_reason
    u = exciter.command(30.05, out["x"][-1, :4])
    assert exciter.finished(30.05) and exciter.mode in (STOPPING, DONE) and u[1] <= 0.0


def test_hold_brakes_on_the_dead_reckoned_speed_without_odometry():
    exciter = Exciter(LIMITS, ExcitationSettings(seed=1, duration=100.0, resume_after_stale=True))
    assert exciter.mode == WAITING and exciter.hold(0.0).tolist() == [0.0, 0.0]
    out = closed_loop(exciter, 30.0)
    speed = out["x"][-1, 3]
    assert speed > 2.0
    accels = []
    for k in range(200):  # 10 s with no odometry
        u = exciter.hold(30.0 + 0.05 * k)
        accels.append(u[1])
        assert exciter.mode == STALE
    accels = np.array(accels)
    assert accels[0] < -0.5 * LIMITS.max_decel and (accels <= 1e-12).all()
    assert abs(accels[-1]) < 1e-9  # dead reckoning says: at rest, hold
    # odometry returns: the excitation resumes
    u = exciter.command(40.0, np.array([*out["x"][-1, :3], 0.0]))
    assert exciter.mode == EXCITING and u[1] > 0


def test_leaving_the_geofence_ends_the_run_early():
    exciter = Exciter(LIMITS, ExcitationSettings(seed=1, duration=100.0))
    exciter.start([0.0, 0.0, 0.0])
    exciter.command(0.0, np.array([0.0, 0.0, 0.0, 5.0]))
    assert not exciter.finished(1.0)
    u = exciter.command(1.0, np.array([160.0, 0.0, 0.0, 5.0]))
    assert exciter.finished(1.0) and "geofence" in exciter.end_reason and exciter.mode == STOPPING
    assert u[1] < 0
