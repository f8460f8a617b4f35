"""The rollout-model certificate (nominal bicycle + ICODE residual): soundness, tube, verification."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from cert_mppi_ros.certify.rollout_model import (
    Region,
    RolloutModelCertificate,
    certify_rollout_model,
    nominal_lipschitz,
    prediction_tube,
    residual_lipschitz,
    verify_rollout_certificate,
)
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.neural.residual import ResidualDynamics, ResidualNet, load_residual

DT, HORIZON = 0.02, 2.0


@pytest.fixture(scope="module")
def shipped() -> ResidualDynamics:
    return load_residual(None, "bicycle")


def random_model(seed: int = 3, init_scale: float = 0.3) -> ResidualDynamics:
    net = ResidualNet("bicycle", hidden=(16, 16), seed=seed, init_scale=init_scale)
    return ResidualDynamics(net.plant, net)


def sample_pairs(rng: np.random.Generator, region: Region, count: int) -> tuple[np.ndarray, ...]:
    """Pairs of states in the region (same u, xi), at distances from 1e-4 to ~10, half of them at low speed."""
    v1 = np.where(
        rng.random(count) < 0.5,
        rng.uniform(region.speed_low, region.speed_high, count),
        rng.uniform(region.speed_low, 2.0, count),
    )
    x1 = np.stack(
        [rng.uniform(-500, 500, count), rng.uniform(-500, 500, count), rng.uniform(-10, 10, count), v1], -1
    )
    size = 10.0 ** rng.uniform(-4, 1, (count, 1))
    x2 = x1 + size * rng.standard_normal((count, 4))
    x2[:, 3] = np.clip(x2[:, 3], region.speed_low, region.speed_high)
    low, high = np.array(region.control_low), np.array(region.control_high)
    u = rng.uniform(low - 0.2 * (high - low), high + 0.2 * (high - low), (count, 2))  # some get clipped
    xi = rng.uniform(region.extrinsic_low, region.extrinsic_high, (count, 2))
    return x1, x2, u, xi


def residual64(net: ResidualNet):
    net64 = copy.deepcopy(net).double()

    def evaluate(x: np.ndarray, u: np.ndarray, xi: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net64(0.0, torch.as_tensor(x), torch.as_tensor(u), torch.as_tensor(xi)).numpy()

    return net64, evaluate


def max_jacobian_norm(net64: ResidualNet, x: np.ndarray, u: np.ndarray, xi: np.ndarray) -> float:
    """max over the points of ||d r / d x||_2 by autograd (a LOWER bound of the Lipschitz constant)."""
    xs = torch.as_tensor(x).requires_grad_(True)
    out = net64(0.0, xs, torch.as_tensor(u), torch.as_tensor(xi))
    rows = [torch.autograd.grad(out[:, i].sum(), xs, retain_graph=True)[0] for i in range(out.shape[1])]
    jac = torch.stack(rows, 1).numpy()  # (B, n, n)
    return float(np.linalg.norm(jac, 2, axis=(1, 2)).max())


@pytest.mark.parametrize("which", ["shipped", "random"])
def test_residual_bound_is_sound_and_reported(which: str, shipped: ResidualDynamics) -> None:
    model = shipped if which == "shipped" else random_model()
    region = Region.for_plant(model.plant)
    pieces, refinements = (50, 3000) if which == "shipped" else (20, 800)
    bound = residual_lipschitz(model.net, region, pieces=pieces, refinements=refinements)
    assert math.isfinite(bound.total) and bound.total > 0
    rng = np.random.default_rng(0)
    x1, x2, u, xi = sample_pairs(rng, region, 20000)
    net64, evaluate = residual64(model.net)
    ratio = np.linalg.norm(evaluate(x1, u, xi) - evaluate(x2, u, xi), axis=1) / np.linalg.norm(
        x1 - x2, axis=1
    )
    jac = max_jacobian_norm(net64, x1[:4000], u[:4000], xi[:4000])
    observed = max(float(ratio.max()), jac)
    print(
        f"\n{which}: L_residual={bound.total:.4g}, max observed={observed:.4g}, ratio={observed / bound.total:.3g}"
    )
    assert observed <= bound.total  # the soundness check proper
    assert observed / bound.total > 1e-3  # and not absurdly loose
    # refining never loosens the bound (each term is monotone under box inclusion)
    coarse = [residual_lipschitz(model.net, region, pieces=k).total for k in (1, 4, pieces)]
    assert coarse[0] >= coarse[1] >= coarse[2] >= bound.total
    print(f"{which}: unrefined L_residual {coarse} -> {bound.total:.4g}")


def test_nominal_bound_is_sound_and_tight() -> None:
    model = random_model()
    region = Region.for_plant(model.plant)
    rng = np.random.default_rng(1)
    x1, x2, u, xi = sample_pairs(rng, region, 20000)
    for extrinsic in (model.nominal_extrinsic, None):
        bound = nominal_lipschitz(model.plant, region, extrinsic)
        xi_eval = np.broadcast_to(model.nominal_extrinsic, xi.shape) if extrinsic is not None else xi
        f1 = model.plant.derivative(0.0, x1, u, xi_eval)
        f2 = model.plant.derivative(0.0, x2, u, xi_eval)
        ratio = float((np.linalg.norm(f1 - f2, axis=1) / np.linalg.norm(x1 - x2, axis=1)).max())
        print(
            f"\nnominal (xi={extrinsic}): L={bound.total:.4g}, observed={ratio:.4g}, ratio={ratio / bound.total:.3g}"
        )
        assert math.isfinite(bound.total)
        assert ratio <= bound.total
        assert ratio / bound.total > 0.5  # |d f / d psi| = v reaches 20 at the top speed


def test_scaled_weights_scale_the_bound(shipped: ResidualDynamics) -> None:
    base = residual_lipschitz(shipped.net, pieces=50)
    doubled = copy.deepcopy(shipped.net)
    with torch.no_grad():
        for layer in doubled.layers:
            layer.weight.mul_(2.0)
        doubled.out.weight.mul_(2.0)
    scaled = residual_lipschitz(doubled, pieces=50)
    assert scaled.terms["mlp"] >= 1.99 * base.terms["mlp"]  # three layers: 8x the product
    assert scaled.layer_norms["W2"] == pytest.approx(2 * base.layer_norms["W2"], rel=1e-6)
    # doubling the output (last layer and ICODE matrices) doubles the whole residual, hence its bound
    output = copy.deepcopy(shipped.net)
    with torch.no_grad():
        for param in (output.out.weight, output.out.bias, output.coupling.weight, output.coupling.bias):
            param.mul_(2.0)
    assert residual_lipschitz(output, pieces=50).total == pytest.approx(2 * base.total, rel=1e-6)


def euler_pair(model: ResidualDynamics, field: str, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Euler rollouts at MPPI's dt of the rolled-out field and of the field plus a perturbation of norm delta."""
    steps = round(HORIZON / DT)
    x = np.array([[3.0, -2.0, 0.3, 8.0]])
    y = x.copy()
    xi = np.array([[0.5, 3.0]])
    xs, ys = [x], [y]

    def rolled(state: np.ndarray, u: np.ndarray) -> np.ndarray:
        if field == "nominal":
            return model.nominal_derivative(0.0, state, u)
        return model.nominal_derivative(0.0, state, u) + model.residual(0.0, state, u, xi)

    for k in range(steps):
        u = np.array([[0.3 * math.sin(0.5 * k * DT), 0.5]])
        theta = 0.3 * y[0, 3] + y[0, 2]
        perturbation = delta * np.array([[math.cos(theta), math.sin(theta), 0.0, 0.0]])  # norm exactly delta
        x = x + DT * rolled(x, u)
        y = y + DT * (rolled(y, u) + perturbation)
        xs.append(x)
        ys.append(y)
    return np.concatenate(xs), np.concatenate(ys)


@pytest.mark.parametrize("field", ["nominal", "model"])
def test_euler_rollouts_stay_in_the_tube(field: str, shipped: ResidualDynamics) -> None:
    delta = 0.1
    region = Region.for_plant(shipped.plant)
    lip = nominal_lipschitz(shipped.plant, region, shipped.nominal_extrinsic).total
    if field == "model":
        lip += residual_lipschitz(shipped.net, region, pieces=20, refinements=200).total
    tube = prediction_tube(lip, delta, HORIZON, DT)
    xs, ys = euler_pair(shipped, field, delta)
    assert len(tube.euler) == len(xs) == 101
    assert ((xs[:, 3] >= 0) & (xs[:, 3] <= 20) & (ys[:, 3] >= 0) & (ys[:, 3] <= 20)).all()  # in the region
    error = np.linalg.norm(xs - ys, axis=1)
    bound = np.asarray(tube.euler)
    assert (error <= bound * (1 + 1e-12) + 1e-15).all()
    assert error[1] == pytest.approx(bound[1], rel=1e-9)  # e_1 = delta dt: the first step is tight
    assert (bound <= np.asarray(tube.continuous) * (1 + 1e-12)).all()  # Euler tube inside Groenwall's
    print(f"\n{field}: L={lip:.4g}, error at 2 s {error[-1]:.4g} m, Euler tube {bound[-1]:.4g}")


def test_tube_formulas_are_exact_where_they_should_be() -> None:
    # x' = L x with a constant push delta: the Euler recursion holds with equality
    lip, delta = 1.5, 0.2
    tube = prediction_tube(lip, delta, HORIZON, DT)
    e = [0.0]
    for _ in range(100):
        e.append((1 + lip * DT) * e[-1] + delta * DT)
    assert np.allclose(tube.euler, e, rtol=1e-12, atol=0)
    assert tube.continuous[-1] == pytest.approx(delta / lip * math.expm1(lip * HORIZON))
    assert prediction_tube(0.0, delta, HORIZON, DT).euler[-1] == pytest.approx(delta * HORIZON)
    assert tube.applies_to_mppi == "euler"
    with pytest.raises(ConfigError):
        prediction_tube(lip, delta, 2.01, DT)
    with pytest.raises(ConfigError):
        prediction_tube(-1.0, delta, HORIZON, DT)


def test_verify_accepts_fresh_and_refuses_tampered(shipped: ResidualDynamics) -> None:
    cert = certify_rollout_model(shipped, delta=0.1, speed_pieces=10, refinements=50)
    assert verify_rollout_certificate(cert, shipped).ok
    again = RolloutModelCertificate.from_dict(json.loads(json.dumps(cert.to_dict())))
    assert again == cert
    assert verify_rollout_certificate(again, shipped).ok

    def tampered(**changes: object) -> RolloutModelCertificate:
        data = json.loads(json.dumps(cert.to_dict()))
        for key, value in changes.items():
            if "." in key:
                outer, inner = key.split(".")
                data[outer][inner] = value
            else:
                data[key] = value
        return RolloutModelCertificate.from_dict(data)

    cases = {
        "L_residual": tampered(L_residual=cert.L_residual * (1 + 1e-6)),
        "L_total": tampered(L_total=cert.L_total * 0.5),
        "layer_norms": tampered(**{"layer_norms.W2": cert.layer_norms["W2"] * 0.9}),
        "tube_euler": tampered(**{"tube_euler.2": 1.0}),
        "sha256": tampered(model_sha256="0" * 64),
    }
    for name, bad in cases.items():
        result = verify_rollout_certificate(bad, shipped)
        assert not result.ok, name
        assert (name if name != "sha256" else "sha256") in result.message, result.message
    # a certificate of another network is refused for its hash even with its own consistent numbers
    other = random_model(seed=5)
    assert not verify_rollout_certificate(
        certify_rollout_model(other, speed_pieces=10, refinements=0), shipped
    ).ok
    # and a model whose weights were changed after loading fails on the numbers
    changed = load_residual(None, "bicycle")
    with torch.no_grad():
        changed.net.out.weight.mul_(1.01)
    result = verify_rollout_certificate(cert, changed)
    assert not result.ok and "differs" in result.message


def test_shipped_certificate(shipped: ResidualDynamics) -> None:
    cert = certify_rollout_model(shipped, delta=0.1)
    result = verify_rollout_certificate(cert, shipped)
    assert result.ok, result.message
    assert cert.model_sha256 == shipped.metadata["weights"]["sha256"]
    assert cert.L_total == pytest.approx(cert.L_nominal + cert.L_residual)
    assert cert.L_nominal == pytest.approx(20.0, rel=1e-3)  # v_max at the default region
    assert set(cert.tube_euler) == {"0.5", "1", "2"}
    norms = ", ".join(f"{k}={v:.4g}" for k, v in cert.layer_norms.items())
    print(
        f"\nshipped residual_bicycle ({cert.model_sha256[:12]}): L_residual={cert.L_residual:.4g}, "
        f"L_nominal={cert.L_nominal:.4g}, L_total={cert.L_total:.4g} 1/s; norms {norms}; "
        f"Euler tube (delta=0.1) {cert.tube_euler}; continuous {cert.tube_continuous}"
    )
    with pytest.raises(ConfigError):
        Region(speed_low=5.0, speed_high=1.0)


@pytest.mark.parametrize("hidden", [(), (8,), (32, 32)])
def test_bound_is_sound_for_other_architectures(hidden: tuple[int, ...]) -> None:
    net = ResidualNet("bicycle", hidden=hidden, seed=11, init_scale=0.5)
    region = Region(speed_low=0.0, speed_high=12.0, extrinsic_low=(0.4, -3.0), extrinsic_high=(0.9, 6.0))
    bound = residual_lipschitz(net, region, pieces=12, refinements=300)
    rng = np.random.default_rng(7)
    x1, x2, u, xi = sample_pairs(rng, region, 8000)
    net64, evaluate = residual64(net)
    ratio = np.linalg.norm(evaluate(x1, u, xi) - evaluate(x2, u, xi), axis=1) / np.linalg.norm(
        x1 - x2, axis=1
    )
    observed = max(float(ratio.max()), max_jacobian_norm(net64, x1[:2000], u[:2000], xi[:2000]))
    print(
        f"\nhidden={hidden}: L_residual={bound.total:.4g}, observed={observed:.4g}, ratio={observed / bound.total:.3g}"
    )
    assert math.isfinite(bound.total) and observed <= bound.total


def test_region_and_benchmark_checks() -> None:
    model = random_model()
    assert Region.for_plant(model.plant) == Region()
    assert Region.from_dict(json.loads(json.dumps(Region().to_dict()))) == Region()
    with pytest.raises(ConfigError):
        Region(control_low=(0.5, -4.0), control_high=(-0.5, 3.0))
    with pytest.raises(ConfigError):
        residual_lipschitz(model.net, pieces=0)
    duffing = ResidualNet("duffing", hidden=(4,))
    with pytest.raises(ConfigError, match="only the bicycle"):
        residual_lipschitz(duffing)


def test_the_monitor_publishes_the_shipped_rollout_certificate_and_refuses_it_for_other_weights(
    tmp_path,
) -> None:
    """The certificate file beside the shipped residual is re-derived from the loaded weights by the monitor's
    check (issue 15, item 4); an edited file, or the same file beside other weights, is refused."""
    import json
    import shutil

    from cert_mppi_ros.certify.checks import RolloutCheck, load_checks
    from cert_mppi_ros.certify.rollout_model import certificate_path, load_rollout_certificate
    from cert_mppi_ros.core.errors import ArtifactError
    from cert_mppi_ros.neural.residual import default_residual_path, save_residual

    shipped_path = default_residual_path("bicycle")
    (check,) = load_checks(shipped_path)
    result = check.verify()
    assert isinstance(check, RolloutCheck) and result.ok, result.message
    assert result.gamma == pytest.approx(check.certificate.L_total) and "re-derived" in result.message
    other = save_residual(tmp_path / "residual_bicycle", random_model())
    shutil.copy(certificate_path(shipped_path), certificate_path(other))
    (refused,) = load_checks(other)
    outcome = refused.verify()
    assert not outcome.ok and "sha256" in outcome.message, outcome.message
    data = json.loads(certificate_path(other).read_text())
    data["L_residual"] = 1.0
    certificate_path(other).write_text(json.dumps(data))
    with pytest.raises(ArtifactError, match="modified"):
        load_rollout_certificate(certificate_path(other))
    (failed,) = load_checks(other)
    assert not failed.verify().ok
