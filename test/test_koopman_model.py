"""KoopmanModel: step on numpy and torch, disturbance maps, save/load round trip, tampered files."""

import json
import zipfile

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.errors import ArtifactError, ConfigError, ShapeError
from cert_mppi_ros.koopman.dictionary import default_base, polynomial_dictionary
from cert_mppi_ros.koopman.disturbance import default_disturbance
from cert_mppi_ros.koopman.model import KoopmanModel


def make_model(benchmark="duffing", seed=0):
    rng = np.random.default_rng(seed)
    scale = (1.0, 2.0) if benchmark == "duffing" else (20.0, 20.0, 2.0, 8.0)
    spec = polynomial_dictionary(default_base(benchmark, scale), 2)
    dist = default_disturbance(benchmark)
    n_lift, m = spec.size, 1 if benchmark == "duffing" else 2
    a = 0.9 * np.eye(n_lift) + 0.01 * rng.normal(size=(n_lift, n_lift))
    return KoopmanModel(
        a,
        rng.normal(size=(n_lift, m)),
        rng.normal(size=(n_lift, dist.dim)),
        spec,
        dist,
        dt=0.02,
        control_low=-np.ones(m),
        control_high=np.ones(m),
        metadata={"benchmark": benchmark},
    )


def test_disturbance_maps():
    bike = default_disturbance("bicycle")
    np.testing.assert_allclose(
        bike(0.0, np.array([[0.3, -6.0], [0.9, 6.0], [0.6, 0.0]])), [[-1, -1], [1, 1], [0, 0]]
    )
    duff = default_disturbance("duffing")
    t = np.array([0.0, 1.0])
    np.testing.assert_allclose(duff(t, np.array([[0.5], [0.5]]))[:, 0], 0.5 * np.cos(1.2 * t))
    assert duff(2.0, np.array([[1.0]]))[0, 0] == pytest.approx(np.cos(2.4))


@pytest.mark.parametrize("benchmark", ["duffing", "bicycle"])
def test_step_matches_lifted_recursion_numpy_and_torch(benchmark):
    model = make_model(benchmark)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(6, model.state_dim))
    u = rng.normal(size=(6, model.control_dim)) * 2  # beyond the limits: clipped like the plant
    xi = np.column_stack([rng.uniform(0.3, 0.9, 6), rng.uniform(-6, 6, 6)])[:, : model.extrinsic_dim]
    t = 0.7
    z_next = model.predict_lifted(model.lift(x), u, model.disturbance(t, xi))
    expected = model.project(z_next)
    np.testing.assert_allclose(model.step(t, x, u, xi, 0.02), expected, rtol=1e-12)
    u_clip = np.clip(u, -1, 1)
    manual = (
        model.lift(x) @ model.A.T + u_clip @ model.B.T + model.disturbance(t, xi) @ model.E.T
    ) @ model.C.T
    np.testing.assert_allclose(expected, manual, rtol=1e-12)
    out = model.step(torch.tensor(t, dtype=torch.float64), *(torch.as_tensor(a) for a in (x, u, xi)), 0.02)
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-10)
    out32 = model.step(t, *(torch.as_tensor(a, dtype=torch.float32) for a in (x, u, xi)), 0.02)
    assert out32.dtype == torch.float32 and out32.shape == (6, model.state_dim)
    np.testing.assert_allclose(out32.numpy(), expected, rtol=1e-4, atol=1e-4)


def test_step_argument_errors():
    model = make_model()
    x, u, xi = np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 1))
    with pytest.raises(ConfigError, match=r"dt=0\.05"):
        model.step(0.0, x, u, xi, 0.05)
    with pytest.raises(ShapeError, match="control"):
        model.step(0.0, x, np.zeros((3, 2)), xi, 0.02)
    with pytest.raises(ShapeError, match="extrinsic"):
        model.step(0.0, x, u, np.zeros((3, 2)), 0.02)
    with pytest.raises(ShapeError, match="state"):
        model.step(0.0, np.zeros((3, 4)), u, xi, 0.02)


def test_save_load_round_trip_readable_by_numpy(tmp_path):
    model = make_model("bicycle")
    path = model.save(tmp_path / "k.npz")
    again = KoopmanModel.load(path)
    for name in ("A", "B", "E", "C", "Q", "R", "control_low", "control_high"):
        np.testing.assert_array_equal(getattr(again, name), getattr(model, name))
    assert again.dictionary == model.dictionary and again.metadata["benchmark"] == "bicycle"
    with np.load(path, allow_pickle=False) as raw:  # plain numpy, no project code needed
        assert raw["A"].shape == (model.lifted_dim, model.lifted_dim)
        assert json.loads(str(raw["dictionary"]))["size"] == model.lifted_dim


def test_tampered_and_corrupt_files_are_refused(tmp_path):
    path = make_model().save(tmp_path / "k.npz")
    with np.load(path) as raw:
        arrays = {k: raw[k] for k in raw.files}
    arrays["A"] = arrays["A"] * 1.01
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(ArtifactError, match="digest"):
        KoopmanModel.load(tmp_path / "tampered.npz")
    (tmp_path / "corrupt.npz").write_bytes(path.read_bytes()[:200])
    with pytest.raises(ArtifactError, match="unreadable"):
        KoopmanModel.load(tmp_path / "corrupt.npz")
    with zipfile.ZipFile(tmp_path / "partial.npz", "w") as zf:
        zf.writestr("A.npy", b"")
    with pytest.raises(ArtifactError):
        KoopmanModel.load(tmp_path / "partial.npz")
    with pytest.raises(ArtifactError, match="does not exist"):
        KoopmanModel.load(tmp_path / "missing.npz")


def test_constructor_checks():
    model = make_model()
    with pytest.raises(ShapeError, match="KoopmanModel E"):
        KoopmanModel(
            model.A, model.B, np.zeros((model.lifted_dim, 2)), model.dictionary, model.disturbance_map, 0.02
        )
    bad = model.A.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        KoopmanModel(bad, model.B, model.E, model.dictionary, model.disturbance_map, 0.02)
