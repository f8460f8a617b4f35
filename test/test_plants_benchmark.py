"""The benchmark records (plants.benchmark): one place for what differs between the benchmarks."""

import dataclasses

import numpy as np
import pytest

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.mppi.config import default_config, default_cost
from cert_mppi_ros.plants import BENCHMARKS, NOMINAL_EXTRINSIC, get_benchmark, make_plant
from cert_mppi_ros.plants.benchmark import DEFAULT_HORIZON, DEFAULT_SAMPLES


@pytest.mark.parametrize("name", BENCHMARKS)
def test_each_record_matches_its_plant_and_feeds_the_defaults(name):
    record = get_benchmark(name)
    plant = make_plant(name)
    assert isinstance(plant, record.plant_type) and plant.name == name
    assert (record.state_dim, record.control_dim, record.extrinsic_dim) == (
        plant.state_dim,
        plant.control_dim,
        plant.extrinsic_dim,
    )
    assert NOMINAL_EXTRINSIC[name] == record.nominal_extrinsic
    config = default_config(name)
    np.testing.assert_allclose(np.sqrt(np.diag(config.noise_covariance)), record.mppi_noise_std)
    assert (
        (config.samples, config.horizon)
        == (DEFAULT_SAMPLES, DEFAULT_HORIZON)
        == (
            record.mppi_samples,
            record.mppi_horizon,
        )
    )
    np.testing.assert_array_equal(config.control_low, plant.control_low)
    cost = default_cost(name)
    assert cost.state_weights == record.state_weights and cost.angle_states == record.angle_states


def test_an_unknown_benchmark_is_refused_naming_it():
    with pytest.raises(ConfigError, match="benchmark='rover' is unknown"):
        get_benchmark("rover")
    with pytest.raises(ConfigError, match="benchmark='rover' is unknown"):
        make_plant("rover")


def test_a_record_whose_shapes_disagree_with_its_plant_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"measurement_std=\(0.1,\) must have 4 entries"):
        dataclasses.replace(get_benchmark("bicycle"), measurement_std=(0.1,))
    with pytest.raises(ConfigError, match=r"speed_state=\(4,\) must index 0..3"):
        dataclasses.replace(get_benchmark("bicycle"), speed_state=4)
    with pytest.raises(ConfigError, match=r"accel_control=\(2,\) must index 0..1"):
        dataclasses.replace(get_benchmark("bicycle"), accel_control=2)
    with pytest.raises(ConfigError, match=r"position_states=\(0, 2\) must index 0..1"):
        dataclasses.replace(get_benchmark("duffing"), position_states=(0, 2))


def test_the_vehicle_fields_name_the_bicycle_states_and_a_state_outside_the_envelope_is_refused():
    """The controller reads the stop's speed, the envelope and cmd_vel from these fields, not from a name."""
    from cert_mppi_ros.core.errors import NonFiniteError
    from cert_mppi_ros.nodes.controller import check_envelope

    bicycle, duffing = get_benchmark("bicycle"), get_benchmark("duffing")
    plant = make_plant("bicycle")
    assert plant.state_names[bicycle.speed_state] == "v" and [
        plant.state_names[i] for i in bicycle.position_states
    ] == ["p_x", "p_y"]
    assert (
        plant.control_names[bicycle.accel_control] == "a"
        and bicycle.tracks_path
        and not bicycle.timed_reference
    )
    assert duffing.speed_state is None and duffing.accel_control is None and duffing.timed_reference
    check_envelope(np.array([1e5, -1e5, 0.0, 10.0]), bicycle)
    check_envelope(np.array([1e9, 1e9]), duffing)  # no envelope for the oscillator
    for state in ([2e6, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1e3]):
        with pytest.raises(NonFiniteError, match="outside the envelope"):
            check_envelope(np.array(state), bicycle)


def test_dataset_ranges_conditions_and_episodes_come_from_the_record():
    """Issue 18: the dataset box and its regeneration options, the evaluation conditions and the episode
    randomization are record fields (a user's vehicle is a record, not a branch); a record without an
    excitation cannot generate data, and ranges that miss an extrinsic input are refused naming it."""
    import torch

    from cert_mppi_ros.data.dataset import DatasetSpec, dataset_command, simulate_trajectories
    from cert_mppi_ros.experiments.episodes import episode_scenario
    from cert_mppi_ros.neural.evaluation import condition_masks
    from cert_mppi_ros.plants import benchmark as records

    bicycle = get_benchmark("bicycle")
    low, high = bicycle.extrinsic_box({"mu_range": (0.4, 0.7), "wind_max": 3.0})
    assert low.tolist() == [0.4, -3.0] and high.tolist() == [0.7, 3.0]
    spec = dataclasses.asdict(DatasetSpec("bicycle", 2, 1.0, mu_range=(0.4, 0.7), wind_max=3.0))
    assert dataset_command({"spec": spec}, "D")[-7:] == [
        "--mu-range",
        "0.4",
        "0.7",
        "--wind-max",
        "3",
        "--out",
        "D",
    ]
    shard = simulate_trajectories(DatasetSpec("bicycle", 3, 20.0, mu_range=(0.4, 0.7), wind_max=3.0, seed=2))
    assert 0.4 <= shard.extrinsic[..., 0].min() and shard.extrinsic[..., 0].max() <= 0.7
    assert np.abs(shard.extrinsic[..., 1]).max() <= 3.0

    class Windows:  # three windows of two steps: slippery and calm, windy, dry and calm
        extrinsic = torch.tensor(
            [[[0.3, 0.5], [0.4, -0.5]], [[0.6, 4.0], [0.6, -3.5]], [[0.85, 0.2], [0.9, 0.1]]]
        )

    masks = condition_masks("bicycle", Windows)
    assert {k: v.tolist() for k, v in masks.items()} == {
        "low_friction": [True, False, False],
        "strong_wind": [False, True, False],
        "benign": [False, False, True],
    }
    scenario = episode_scenario("bicycle", 3, {"duration": 6.0})
    assert scenario.duration == 6.0 and scenario.name == "double_lane_change_seed3"
    assert 0.8 <= scenario.extrinsic.at(0.0)[0] <= 0.9 and 0.3 <= scenario.extrinsic.at(5.5)[0] <= 0.4
    assert episode_scenario("duffing", 3, {"amplitude": 0.25}).extrinsic.at(1.0).tolist() == [0.25]

    bare = dataclasses.replace(bicycle, name="my_car", excitation=None, episode=None)
    with pytest.raises(ConfigError, match="benchmark my_car has no excitation"):
        bare.require("excitation")
    with pytest.raises(ConfigError, match="must give each of the 2 extrinsic inputs one range"):
        dataclasses.replace(bicycle, dataset_ranges=(records.DatasetRange("mu_range", 0),))
    with pytest.raises(ConfigError, match=r"evaluation condition 'gusts' must index 0\.\.1"):
        dataclasses.replace(bicycle, evaluation_conditions=(("gusts", (records.Bound(2, low=1.0),)),))
