"""NODE, CSODE, ICODE and the residual: each trains below its initial validation loss on a tiny set, the
sector penalty drives violations down, the bundle lifting starts on its fibers, and every artifact
round-trips exactly while a tampered one is refused."""

import json

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.errors import ArtifactError, ConfigError
from cert_mppi_ros.data.dataset import Dataset, DatasetSpec, generate_dataset
from cert_mppi_ros.neural.bundle import BundleLift
from cert_mppi_ros.neural.csode import CSODE, sector_check
from cert_mppi_ros.neural.icode import ICODE
from cert_mppi_ros.neural.models import build_model, load_model, save_model
from cert_mppi_ros.neural.rollout import cut_windows, split_trajectories
from cert_mppi_ros.neural.training import (
    PHASES,
    TrainConfig,
    epoch_batches,
    evaluate_loss,
    fit,
    load_config,
    state_scale,
    validation_subset,
)


@pytest.fixture(scope="module")
def duffing_windows(tmp_path_factory):
    root = tmp_path_factory.mktemp("neural")
    spec = DatasetSpec("duffing", trajectories=12, duration=3.0, seed=7)
    data = Dataset(generate_dataset(spec, root / "duffing", progress=False))
    train, val = split_trajectories(data.load(), 0.25, seed=0)
    return cut_windows(train, 8, 8, data.dt), cut_windows(val, 8, 8, data.dt), data.dt


@pytest.fixture(scope="module")
def bicycle_windows(tmp_path_factory):
    root = tmp_path_factory.mktemp("neural_bicycle")
    spec = DatasetSpec("bicycle", trajectories=8, duration=3.0, seed=7)
    data = Dataset(generate_dataset(spec, root / "bicycle", progress=False))
    train, val = split_trajectories(data.load(), 0.25, seed=0)
    return cut_windows(train, 8, 8, data.dt), cut_windows(val, 8, 8, data.dt), data.dt


QUICK = TrainConfig(
    epochs=10, batch_size=32, learning_rate=5e-3, patience=10, hidden=(16, 16), latent_dim=4, lift_hidden=(8,)
)


@pytest.mark.parametrize("kind", ["node", "csode", "icode", "residual"])
def test_each_model_trains_below_its_initial_validation_loss(kind, duffing_windows):
    train, val, dt = duffing_windows
    model = build_model(kind, "duffing", QUICK)
    module = model.net if kind == "residual" else model
    result = fit(model, train, val, QUICK, dt, module=module, progress=False)
    assert result.best_val_loss < 0.5 * result.initial_val_loss, (
        kind,
        result.initial_val_loss,
        result.best_val_loss,
    )
    assert 1 <= result.best_epoch <= result.epochs_run <= QUICK.epochs
    assert len(result.history) == result.epochs_run
    # where the time went (issue 19): every phase timed, the training ones nonzero, within the total
    phases = result.phase_seconds
    assert phases is not None and set(phases) == set(PHASES), phases
    assert phases["forward"] > 0 and phases["backward"] > 0 and phases["validation"] > 0, phases
    assert phases["checkpoint"] == 0.0  # no checkpoint file was asked for
    assert sum(phases.values()) <= result.seconds + 1e-3, (phases, result.seconds)
    assert result.batches_per_epoch == -(-len(train) // QUICK.batch_size)


def test_training_is_seeded(duffing_windows):
    train, val, dt = duffing_windows
    cfg = TrainConfig(epochs=2, batch_size=32, hidden=(8,), seed=3)
    losses = []
    for _ in range(2):
        model = build_model("node", "duffing", cfg)
        losses.append(fit(model, train, val, cfg, dt, progress=False).best_val_loss)
    assert losses[0] == losses[1]


def test_sector_penalty_drives_violations_down(bicycle_windows):
    train, val, dt = bicycle_windows
    results = {}
    for weight in (0.0, 100.0):
        cfg = TrainConfig(
            epochs=6,
            batch_size=32,
            learning_rate=1e-2,
            hidden=(16,),
            latent_dim=5,
            lift_hidden=(8,),
            sector_weight=weight,
        )
        model = build_model("csode", "bicycle", cfg)
        fit(model, train, val, cfg, dt, progress=False)
        check = sector_check(model, val, dt, box_samples=4000)
        results[weight] = check
    # without the penalty most of the state/xi box violates Assumption 1; with it, (almost) none does
    off, on = results[0.0], results[100.0]
    assert off["box_violation_fraction"] > 0.3 and off["box_worst_margin"] < 0
    assert on["box_violation_fraction"] < 0.1 * off["box_violation_fraction"]
    assert on["box_worst_margin"] > off["box_worst_margin"]
    assert on["heldout_violation_fraction"] <= off["heldout_violation_fraction"]


def test_sector_margin_and_nonlinearity_vanishes_at_zero():
    model = CSODE("duffing", latent_dim=3, hidden=(8,), lift_hidden=(4,), kappa=2.0)
    z = torch.randn(20, 3)
    s = torch.rand(20, 1)
    with torch.no_grad():
        phi = model.nonlinearity(z, s)
        torch.testing.assert_close(model.nonlinearity(torch.zeros_like(z), s), torch.zeros_like(z))
        torch.testing.assert_close(model.sector_margin(z, s), (phi * (z - phi / 2.0)).sum(-1))


def test_bundle_lift_starts_as_an_exact_embedding_and_measures_fiber_distance():
    lift = BundleLift(2, 1, 5, (8,), torch.Generator().manual_seed(0))
    y, e = torch.randn(10, 2), torch.rand(10, 1) * 2 - 1
    with torch.no_grad():
        z = lift.encode(y, e)
        torch.testing.assert_close(z, torch.cat([y, torch.zeros(10, 3)], -1))
        assert float(lift.reconstruction_error(y, e).max()) == 0.0
        assert float(lift.fiber_distance(z, e).max()) == 0.0  # encoded points lie on their fiber
        off = z + torch.tensor([0.0, 0.0, 0.3, 0.0, -0.4])
        torch.testing.assert_close(lift.fiber_distance(off, e), torch.full((10,), 0.5))


def test_icode_certificate_uses_vertices_and_lipschitz_bound():
    model = ICODE("bicycle", latent_dim=4, hidden=(8,), lift_hidden=(4,))
    with torch.no_grad():
        model.A0.copy_(-3.0 * torch.eye(4))
        model.N.zero_()
        for m in model.g_net:
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(0.1)
        bound = float(model.lipschitz_bound())
    assert model.vertex_matrices().shape == (4, 4, 4)
    cert = model.certificate()
    assert cert.contracting
    assert cert.max_rate == pytest.approx(3.0 - bound, abs=5e-3)


def test_latent_step_is_consistent_with_rollout():
    model = ICODE("duffing", latent_dim=3, hidden=(8,), lift_hidden=(4,))
    x0 = torch.randn(5, 2)
    u = torch.randn(5, 1, 1)
    xi = torch.rand(5, 1, 1)
    t0 = torch.zeros(5)
    with torch.no_grad():
        one = model.step(t0, x0, u[:, 0], xi[:, 0], 0.02)
        roll = model.rollout(t0, x0, u, xi, 0.02)
    torch.testing.assert_close(one, roll[:, 1])


@pytest.mark.parametrize("kind", ["node", "csode", "icode", "residual"])
def test_artifacts_round_trip_exactly_and_refuse_tampering(kind, tmp_path):
    model = build_model(kind, "bicycle", TrainConfig(hidden=(8, 8), latent_dim=5, lift_hidden=(4,), seed=2))
    path = save_model(tmp_path / kind, model, {"metrics": {"x": 1.0}})
    loaded = load_model(path, kind)
    assert loaded.metadata["metrics"] == {"x": 1.0}
    src = (model.net if kind == "residual" else model).state_dict()
    dst = (loaded.net if kind == "residual" else loaded).state_dict()
    assert src.keys() == dst.keys()
    for name in src:
        assert torch.equal(src[name], dst[name]), name
    x0 = torch.tensor([[1.0, 2.0, 0.3, 8.0]])
    u = torch.tensor([[[0.1, 0.5]]] * 1).expand(1, 3, 2)
    xi = torch.tensor([[[0.5, 2.0]]]).expand(1, 3, 2)
    with torch.no_grad():
        assert torch.equal(
            model.rollout(torch.zeros(1), x0, u, xi, 0.02), loaded.rollout(torch.zeros(1), x0, u, xi, 0.02)
        )
    weights = tmp_path / f"{kind}.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    weights.write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match="sha256"):
        load_model(path)
    with pytest.raises(ArtifactError, match="expected"):
        load_model(path, "node" if kind != "node" else "csode")


def test_metadata_with_a_different_tensor_record_is_refused(tmp_path):
    model = build_model("node", "duffing", TrainConfig(hidden=(8,)))
    path = save_model(tmp_path / "m", model)
    meta = json.loads(path.read_text())
    meta["architecture"]["hidden"] = [9]  # metadata now disagrees with the weights
    path.write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=r"do not fit|shape"):
        load_model(path)


def test_config_files_parse_for_every_model_and_unknown_keys_are_refused(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "config"
    for name in ("train_quick.yaml", "train_quick_accuracy.yaml", "train_paper.yaml"):
        for kind in ("node", "csode", "icode", "residual"):
            cfg = load_config(root / name, kind)
            assert isinstance(cfg, TrainConfig)
    quick = load_config(root / "train_quick.yaml", "residual", {"epochs": 3})
    assert quick.epochs == 3 and len(quick.hidden) <= 2 and max(quick.hidden) <= 32
    bad = tmp_path / "bad.yaml"
    bad.write_text("common:\n  epochz: 3\n")
    with pytest.raises(ConfigError, match="epochz"):
        load_config(bad, "node")
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)
    assert np.isfinite(quick.learning_rate)


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
@pytest.mark.parametrize("kind", ["node", "csode", "icode", "residual"])
def test_shipped_defaults_load_and_their_recorded_certificates_recheck(kind, benchmark):
    from cert_mppi_ros.certify.neural_lmi import contraction_residuals, omega_matrix
    from cert_mppi_ros.neural.models import load_default

    model = load_default(kind, benchmark)
    meta = model.metadata
    assert meta["model"] == kind and meta["benchmark"] == benchmark
    assert meta["validation"]["best_loss"] < meta["validation"]["initial_loss"]
    assert meta["training"]["command"][:3] == ["cert-mppi", "train", kind]
    cert = meta["metrics"].get("certificate")
    if kind == "csode":
        omega = cert["omega"]
        if omega["feasible"]:  # re-verify from the weights, not from the stored eigenvalue
            A = model.A.detach().double().numpy()
            P = np.asarray(omega["P"])
            assert np.linalg.eigvalsh(omega_matrix(A, P, omega["lam"], model.kappa)).max() < 0
            assert np.linalg.eigvalsh(P).min() > 0
            ratio = np.linalg.eigvalsh(P)
            overshoot = float(np.sqrt(ratio.max() / ratio.min()))
            if "overshoot_sqrt_cond_p" in omega:  # models trained since gamma_nn is the true L2 gain
                assert omega["overshoot_sqrt_cond_p"] == pytest.approx(overshoot, rel=1e-6)
                assert omega["gamma_nn"] == pytest.approx(cert["gamma_l2"], rel=1e-12)
            else:  # the shipped models, trained when gamma_nn was sqrt(cond P)
                assert omega["gamma_nn"] == pytest.approx(overshoot, rel=1e-6)
    elif kind == "icode":
        if cert["contracting"]:
            with torch.no_grad():
                A0, N = model.A0.double().numpy(), model.N.double().numpy()
                lip = float(model.lipschitz_bound())
            assert lip == pytest.approx(cert["lipschitz"], rel=1e-5)
            assert max(contraction_residuals(A0, N, lip, cert["rate"], np.asarray(cert["P"]))) < 0
    else:
        assert cert is None


@pytest.mark.parametrize("kind", ["node", "csode", "icode"])
def test_an_architecture_record_without_a_constructor_argument_is_refused(kind, tmp_path):
    """build_model and load_model share one constructor table: every argument it names is recorded, and a
    record without one is refused by name."""
    from cert_mppi_ros.neural.models import CONSTRUCTORS

    model = build_model(kind, "duffing", TrainConfig(hidden=(8,), latent_dim=3, lift_hidden=(4,), seed=1))
    path = save_model(tmp_path / kind, model)
    meta = json.loads(path.read_text())
    _, names = CONSTRUCTORS[kind]
    assert set(names) <= set(meta["architecture"])
    del meta["architecture"][names[-1]]
    path.write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=f"metadata is incomplete or invalid.*{names[-1]}"):
        load_model(path)


@pytest.mark.slow
def test_a_compiled_training_step_trains_as_the_eager_one(duffing_windows):
    """TrainConfig.compile (issue 19): the residual's RK4 step compiled for the training rollouts gives the
    eager fit's losses to float rounding (one batch shape: one compilation); a model without a compiled
    step is refused by name."""
    from dataclasses import replace

    train, val, dt = duffing_windows
    config = replace(QUICK, epochs=3, batch_size=len(train))
    results = {}
    for compiled in (False, True):
        model = build_model("residual", "duffing", config)
        results[compiled] = fit(
            model, train, val, replace(config, compile=compiled), dt, module=model.net, progress=False
        )
        assert (model._training_step is not None) == compiled
    eager, fast = results[False], results[True]
    assert fast.best_val_loss == pytest.approx(eager.best_val_loss, rel=1e-4)
    assert [h["train_rollout"] for h in fast.history] == pytest.approx(
        [h["train_rollout"] for h in eager.history], rel=1e-4
    )
    with pytest.raises(ConfigError, match="compile=true: CSODE has no compiled training step"):
        fit(
            build_model("csode", "duffing", QUICK),
            train,
            val,
            replace(QUICK, compile=True),
            dt,
            progress=False,
        )
    with pytest.raises(ConfigError, match="compile='yes' must be true or false"):
        replace(QUICK, compile="yes")


def test_a_step_budget_and_a_validation_subset_are_seeded_and_sized(duffing_windows, tmp_path):
    """steps_per_epoch and val_max_windows (issue 19): N full batches per epoch drawn with replacement, a
    fixed seeded validation subset that fit's initial loss is measured on, the same numbers twice; unset,
    an epoch is still one shuffled pass over every window."""
    from dataclasses import replace

    train, val, dt = duffing_windows
    config = replace(QUICK, epochs=2, batch_size=16, steps_per_epoch=3, val_max_windows=5)
    batches = epoch_batches(len(train), config, torch.Generator().manual_seed(0))
    assert len(batches) == 3 and all(b.shape == (16,) for b in batches)
    assert all(0 <= int(b.min()) and int(b.max()) < len(train) for b in batches)
    full = epoch_batches(len(train), replace(config, steps_per_epoch=None), torch.Generator().manual_seed(0))
    assert sorted(torch.cat(full).tolist()) == list(range(len(train)))
    assert [len(b) for b in full[:-1]] == [16] * (len(full) - 1)

    subset = validation_subset(val, config)
    again = validation_subset(val, config)
    assert len(subset) == 5 < len(val)
    assert torch.equal(subset.states, again.states)
    assert validation_subset(val, replace(config, val_max_windows=None)) is val
    assert validation_subset(val, replace(config, val_max_windows=len(val) + 1)) is val

    results = []
    for _ in range(2):
        model = build_model("node", "duffing", config)
        initial = evaluate_loss(model, subset, dt, state_scale(train))["rollout"]
        results.append(fit(model, train, val, config, dt, progress=False))
        assert results[-1].initial_val_loss == pytest.approx(initial, rel=1e-6)
        assert results[-1].batches_per_epoch == 3
    assert results[0].best_val_loss == results[1].best_val_loss
    # a configured budget is unset by an explicit null (--set steps_per_epoch=null); other Nones are "not given"
    path = tmp_path / "budget.yaml"
    path.write_text("common: {steps_per_epoch: 7, val_max_windows: 9, batch_size: 64}\n")
    assert load_config(path, "node").steps_per_epoch == 7
    unset = load_config(path, "node", {"steps_per_epoch": None, "batch_size": None})
    assert (unset.steps_per_epoch, unset.val_max_windows, unset.batch_size) == (None, 9, 64)
    for name, value in (("steps_per_epoch", 0), ("val_max_windows", True), ("steps_per_epoch", 2.5)):
        with pytest.raises(ConfigError, match=f"TrainConfig.{name}={value!r} must be null or an integer"):
            replace(QUICK, **{name: value})
