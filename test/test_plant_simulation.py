"""The plant node's ROS-free parts: the episode its parameters describe and the simulation it steps."""

from __future__ import annotations

import numpy as np
import pytest

from cert_mppi_ros.core.dynamics import rk4_step
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.scenario import TrackingScenario, scenario_from_parameters
from cert_mppi_ros.plants.simulate import PlantSimulation

BICYCLE = dict(
    benchmark="bicycle",
    speed=8.0,
    mu_before=0.9,
    mu_after=0.4,
    drop_time=3.0,
    wind=2.0,
    duration=6.0,
    waypoints_csv="",
    extrinsic_schedule="",
    initial_state=[],
    amplitude_w=0.5,
)


def test_bicycle_parameters_give_the_double_lane_change_with_their_friction_drop():
    scenario = scenario_from_parameters(BICYCLE)
    assert isinstance(scenario, TrackingScenario) and scenario.benchmark == "bicycle"
    assert scenario.speed == 8.0 and scenario.steps == 300
    np.testing.assert_allclose(scenario.extrinsic.at(2.9), [0.9, 2.0])
    np.testing.assert_allclose(scenario.extrinsic.at(3.0), [0.4, 2.0])
    np.testing.assert_allclose(scenario.initial_state, [0.0, 0.0, 0.0, 8.0])


def test_a_schedule_and_a_waypoint_file_replace_the_defaults(tmp_path):
    csv = tmp_path / "path.csv"
    csv.write_text("x,y\n5,1\n25,1\n45,4\n")
    scenario = scenario_from_parameters(
        dict(BICYCLE, waypoints_csv=str(csv), extrinsic_schedule="0:0.8,0;2:0.5,-1")
    )
    np.testing.assert_allclose(scenario.extrinsic.at(2.5), [0.5, -1.0])
    # the vehicle starts on the file's first waypoint, heading along it, at the speed
    np.testing.assert_allclose(scenario.initial_state, [5.0, 1.0, 0.0, 8.0], atol=1e-9)
    with pytest.raises(ConfigError, match="schedule entry"):
        scenario_from_parameters(dict(BICYCLE, extrinsic_schedule="0:0.8"))


def test_the_simulation_steps_rk4_with_the_clipped_control_and_the_scheduled_xi():
    scenario = scenario_from_parameters(BICYCLE)
    sim = PlantSimulation(scenario, 0.02, np.zeros(4), seed=0)
    plant = make_plant("bicycle")
    state = scenario.initial_state.copy()
    for k in range(200):  # across the friction drop at 3 s
        control = np.array([0.9, 5.0])  # beyond the steering and acceleration limits: clipped
        sim.step(control)
        clipped = plant.clip_control(control)
        xi = scenario.extrinsic.at(k * 0.02)
        state = rk4_step(plant, k * 0.02, state[None], clipped[None], xi[None], 0.02)[0]
        np.testing.assert_array_equal(sim.applied, clipped)
    np.testing.assert_allclose(sim.state, state, rtol=0, atol=1e-12)
    assert sim.k == 200 and sim.time == pytest.approx(4.0)
    np.testing.assert_allclose(sim.extrinsic, [0.4, 2.0])


def test_measurements_are_seeded_and_the_noise_is_checked():
    scenario = scenario_from_parameters(BICYCLE)
    std = np.array([0.1, 0.1, 0.02, 0.1])
    a = PlantSimulation(scenario, 0.02, std, seed=7)
    b = PlantSimulation(scenario, 0.02, std, seed=7)
    samples = np.array([a.measure() for _ in range(2000)])
    np.testing.assert_array_equal(samples[:5], [b.measure() for _ in range(5)])
    np.testing.assert_allclose(samples.std(0), std, rtol=0.1)
    with pytest.raises(ConfigError, match="noise_std"):
        PlantSimulation(scenario, 0.02, np.array([0.1, -0.1, 0.0, 0.0]), seed=0)
    with pytest.raises(ConfigError, match="noise_std"):
        PlantSimulation(scenario, 0.02, np.zeros(3), seed=0)


def test_the_simulated_vehicle_takes_its_parameters():
    """PlantSimulation (the plant node's) with a 5 m wheelbase turns half as fast as the default 2.5 m."""
    from cert_mppi_ros.plants.scenario import double_lane_change_scenario
    from cert_mppi_ros.plants.simulate import PlantSimulation

    scenario = double_lane_change_scenario(wind=0.0)
    rates = []
    for parameters in (None, {"wheelbase": 5.0}):
        sim = PlantSimulation(scenario, 0.02, np.zeros(4), 0, parameters)
        sim.step(np.array([0.02, 0.0]))
        rates.append(sim.state[2] / 0.02)
    assert rates[1] == pytest.approx(rates[0] / 2.0, rel=1e-2)  # tanh saturation: 0.3 % off linear
