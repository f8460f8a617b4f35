"""Dataset generation: determinism, manifests, integrity, bounded validation, no partial datasets."""

import json

import numpy as np
import pytest

from cert_mppi_ros.core.dynamics import rk4_step
from cert_mppi_ros.core.errors import ConfigError, DatasetError
from cert_mppi_ros.data import dataset as dataset_module
from cert_mppi_ros.data.dataset import Dataset, DatasetSpec, generate_dataset
from cert_mppi_ros.plants import make_plant


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_same_seed_gives_bit_identical_shards(tmp_path, benchmark):
    spec = DatasetSpec(benchmark, trajectories=9, duration=2.0, seed=7, shard_size=4)
    a = Dataset(generate_dataset(spec, tmp_path / "a", progress=False))
    b = Dataset(generate_dataset(spec, tmp_path / "b", progress=False))
    assert a.content_hash == b.content_hash
    for name in [s["file"] for s in a.manifest["shards"]]:
        assert (a.path / name).read_bytes() == (b.path / name).read_bytes()
    other = Dataset(
        generate_dataset(DatasetSpec(benchmark, 9, 2.0, seed=8, shard_size=4), tmp_path / "c", progress=False)
    )
    assert other.content_hash != a.content_hash


def test_manifest_shapes_and_dynamics_consistency(tmp_path):
    spec = DatasetSpec("bicycle", trajectories=5, duration=1.0, seed=1, shard_size=2)
    ds = Dataset(generate_dataset(spec, tmp_path / "d", progress=False))
    assert ds.manifest["shapes"]["states"] == [5, 51, 4]
    assert [s["trajectories"] for s in ds.manifest["shards"]] == [2, 2, 1]
    data = ds.load()
    assert data.states.shape == (5, 51, 4) and data.controls.shape == (5, 50, 2)
    # the stored transitions are the plant's RK4 steps (up to float32 storage)
    plant = make_plant("bicycle")
    x = data.states[:, :-1].reshape(-1, 4).astype(float)
    u = data.controls.reshape(-1, 2).astype(float)
    xi = data.extrinsic.reshape(-1, 2).astype(float)
    nxt = rk4_step(plant, 0.0, x, u, xi, ds.dt)
    np.testing.assert_allclose(nxt, data.states[:, 1:].reshape(-1, 4), atol=2e-4)
    assert data.extrinsic[..., 0].min() >= 0.3 and data.extrinsic[..., 0].max() <= 0.9
    assert np.abs(data.extrinsic[..., 1]).max() <= 6.0


def test_extrinsic_schedules_have_steps(tmp_path):
    spec = DatasetSpec("duffing", trajectories=40, duration=30.0, seed=2)
    data = Dataset(generate_dataset(spec, tmp_path / "d", progress=False)).load()
    switches = np.count_nonzero(np.diff(data.extrinsic[..., 0], axis=1), axis=1)
    assert switches.mean() > 1.0  # piecewise constant with steps, as in the paper


def test_corrupt_shard_is_detected(tmp_path):
    out = generate_dataset(DatasetSpec("duffing", 3, 1.0, seed=0), tmp_path / "d", progress=False)
    shard = out / "shard_00000.npz"
    raw = bytearray(shard.read_bytes())
    raw[-100] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="sha256"):
        list(Dataset(out).shards())


def test_failed_generation_leaves_no_dataset(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = dataset_module._generate_shard

    def failing(spec, plant, index, size):
        calls["n"] += 1
        if index == 1:
            raise RuntimeError("simulated crash")
        return real(spec, plant, index, size)

    monkeypatch.setattr(dataset_module, "_generate_shard", failing)
    with pytest.raises(RuntimeError):
        generate_dataset(DatasetSpec("duffing", 6, 1.0, shard_size=2), tmp_path / "d", progress=False)
    assert not (tmp_path / "d").exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetError, match=r"manifest\.json is missing"):
        Dataset(tmp_path / "d")


def test_existing_output_needs_force(tmp_path):
    generate_dataset(DatasetSpec("duffing", 2, 1.0), tmp_path / "d", progress=False)
    with pytest.raises(DatasetError, match="already exists"):
        generate_dataset(DatasetSpec("duffing", 2, 1.0), tmp_path / "d", progress=False)
    generate_dataset(DatasetSpec("duffing", 3, 1.0), tmp_path / "d", overwrite=True, progress=False)
    assert json.loads((tmp_path / "d" / "manifest.json").read_text())["trajectories"] == 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"benchmark": "car"}, "benchmark='car'"),
        ({"trajectories": 0}, "trajectories=0"),
        ({"trajectories": -3}, "trajectories=-3"),
        ({"duration": -1.0}, "duration=-1.0"),
        ({"mu_range": (0.1, 0.9)}, "mu_range"),
        ({"wind_max": 9.0}, "wind_max=9.0"),
        ({"seed": -1}, "seed=-1"),
    ],
)
def test_bad_spec_is_named(kwargs, message):
    args = {"benchmark": "bicycle", "trajectories": 4, "duration": 1.0} | kwargs
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        DatasetSpec(**args)


@pytest.mark.parametrize(
    ("benchmark", "ranges"),
    [("bicycle", {"mu_range": (0.4, 0.7), "wind_max": 2.5}), ("duffing", {"amplitude_range": (0.2, 0.6)})],
)
def test_a_models_metadata_regenerates_a_non_default_dataset_bit_for_bit(tmp_path, benchmark, ranges):
    """Issue 18: one provenance function; the Koopman model's record names every option of its dataset."""
    import shlex

    from cert_mppi_ros.cli.main import main
    from cert_mppi_ros.koopman.training import KoopmanConfig, KoopmanFitter

    spec = DatasetSpec(benchmark, 6, 1.0, seed=3, shard_size=4, **ranges)
    generate_dataset(spec, tmp_path / "data", progress=False)
    fitter = KoopmanFitter(
        tmp_path / "data",
        KoopmanConfig(dictionary="polynomial", degree=1, eval_trajectories=2),
        progress=False,
    )
    model = fitter.fit(regularization=1e-6)
    command = model.metadata["data"]["generated_by"]
    argv = shlex.split(command.replace("DIR", str(tmp_path / "again")))
    assert argv[:2] == ["cert-mppi", "dataset"]
    assert main([*argv[1:], "--quiet"]) == 0
    assert Dataset(tmp_path / "again").content_hash == Dataset(tmp_path / "data").content_hash
