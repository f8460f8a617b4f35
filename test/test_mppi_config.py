"""MPPI settings: every invalid parameter is refused at construction with a message naming it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.mppi import CostConfig, MppiConfig, MppiController, default_config, default_cost
from cert_mppi_ros.mppi.noise import GaussianNoise, block_seed
from cert_mppi_ros.plants import make_plant


def _config(**kwargs: object) -> MppiConfig:
    base: dict[str, object] = dict(
        noise_covariance=((1.0, 0.0), (0.0, 1.0)), control_low=(-1.0, -1.0), control_high=(1.0, 1.0)
    )
    base.update(kwargs)
    return MppiConfig(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(samples=0), "samples"),
        (dict(samples=-3), "samples"),
        (dict(samples=2.5), "samples"),
        (dict(samples=True), "samples"),
        (dict(horizon=0.0), "horizon"),
        (dict(horizon=-1.0), "horizon"),
        (dict(horizon=float("nan")), "horizon"),
        (dict(horizon=0.05, dt=0.02), "horizon"),
        (dict(dt=0.0), "dt"),
        (dict(temperature=0.0), "temperature"),
        (dict(noise_covariance=((1.0, 0.0), (0.0, -1.0))), "positive definite"),
        (dict(noise_covariance=((1.0, 2.0), (2.0, 1.0))), "positive definite"),
        (dict(noise_covariance=((1.0, 0.5), (0.0, 1.0))), "symmetric"),
        (dict(noise_covariance=((1.0,),)), "noise_covariance"),
        (dict(control_low=(1.0, -1.0)), "control limits contradict"),
        (dict(control_high=(1.0,)), "control_high"),
        (dict(rate_limit=(0.0, 1.0)), "rate_limit"),
        (dict(rate_limit=(1.0,)), "rate_limit"),
        (dict(safe_command=(2.0, 0.0)), "safe_command"),
        (dict(smoothing_window=4), "smoothing_window"),
        (dict(smoothing_window=3), "smoothing_window"),
        (dict(smoothing_window=201), "smoothing_window"),
        (dict(integrator="heun"), "integrator"),
        (dict(dtype="float16"), "dtype"),
        (dict(threads=0), "threads"),
        (dict(keep_samples=5000), "keep_samples"),
        (dict(workers=0), "workers"),
        (dict(samples=1500, workers=7), "multiple of workers"),
        (dict(samples=1500, workers=2, threads=2), "threads=2 with workers=2"),
    ],
)
def test_invalid_parameters_are_refused(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        _config(**kwargs)


def test_valid_config_is_normalized() -> None:
    config = _config(samples=np.int64(7), horizon=0.1, dt=0.02, keep_samples=-1, rate_limit=[1, 2])
    assert config.samples == 7 and isinstance(config.samples, int)
    assert config.steps == 5
    assert config.keep_samples == 7
    assert config.rate_limit == (1.0, 2.0)
    assert config.safe_command == (0.0, 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.samples = 3  # type: ignore[misc]


def test_from_std_builds_a_diagonal_covariance() -> None:
    config = MppiConfig.from_std((0.5, 2.0), control_low=(-1, -1), control_high=(1, 1))
    assert config.noise_covariance == ((0.25, 0.0), (0.0, 4.0))
    with pytest.raises(ConfigError, match="noise_std"):
        MppiConfig.from_std((0.0, 1.0), control_low=(-1, -1), control_high=(1, 1))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(state_weights=(1.0, -1.0)), "state_weights"),
        (dict(control_weights=(float("inf"),)), "control_weights"),
        (dict(terminal_weights=(1.0,)), "terminal_weights"),
        (dict(angle_states=(5,)), "angle_states"),
        (dict(perturbation_weight=-1.0), "perturbation_weight"),
        (dict(control_reference=(1.0, 2.0)), "control_reference"),
    ],
)
def test_invalid_cost_is_refused(kwargs: dict, field: str) -> None:
    base: dict[str, object] = dict(
        state_weights=(1.0, 1.0), control_weights=(1.0,), terminal_weights=(1.0, 1.0)
    )
    base.update(kwargs)
    with pytest.raises(ConfigError, match=field):
        CostConfig(**base)  # type: ignore[arg-type]


def test_controller_refuses_mismatched_dimensions() -> None:
    plant = make_plant("bicycle")
    with pytest.raises(ConfigError, match="states"):
        MppiController(plant, default_cost("duffing"), default_config("bicycle", samples=8))
    with pytest.raises(ConfigError, match="controls"):
        MppiController(plant, default_cost("bicycle"), default_config("duffing", samples=8))
    with pytest.raises(ConfigError, match="MppiConfig"):
        MppiController(plant, default_cost("bicycle"), {"samples": 8})  # type: ignore[arg-type]


def test_noise_has_the_requested_covariance() -> None:
    import torch

    cov = np.array([[0.5, 0.2], [0.2, 0.3]])
    noise = GaussianNoise(cov, samples=2000, steps=25, seed=3, dtype=torch.float64, zero_first=True)
    out = torch.empty(25, 2, 2000, dtype=torch.float64)  # (H, m, B)
    noise.sample(out)
    assert torch.all(out[:, :, 0] == 0) and not torch.all(out[:, :, 1] == 0)
    draws = out[:, :, 1:].permute(0, 2, 1).reshape(-1, 2).numpy()
    np.testing.assert_allclose(np.cov(draws.T), cov, atol=0.02)
    noise.reset()
    again = torch.empty_like(out)
    noise.sample(again)
    assert torch.equal(out, again)
    diagonal = GaussianNoise(np.diag([0.5, 0.3]), samples=2000, steps=25, seed=3, dtype=torch.float64)
    np.testing.assert_allclose(
        np.cov(diagonal.sample(out)[:, :, 1:].permute(0, 2, 1).reshape(-1, 2).numpy().T),
        np.diag([0.5, 0.3]),
        atol=0.02,
    )
    # independent streams per block, the single-block stream is the seed's own
    assert block_seed(3, 0, 1) == 3
    assert len({block_seed(3, i, 4) for i in range(4)} | {block_seed(4, 0, 4)}) == 5
    with pytest.raises(ConfigError, match="positive definite"):
        GaussianNoise(np.array([[1.0, 2.0], [2.0, 1.0]]), 4, 4, 0)
    with pytest.raises(ConfigError, match="samples"):
        GaussianNoise(cov, 0, 4, 0)
