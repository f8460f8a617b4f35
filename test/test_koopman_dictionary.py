"""Koopman dictionaries: spec round trips, counts, lifting values on numpy and torch, STLSQ."""

import json

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.errors import ConfigError, ShapeError
from cert_mppi_ros.koopman.dictionary import (
    DictionarySpec,
    candidate_monomials,
    default_base,
    estimate_scale,
    farthest_point_centers,
    polynomial_dictionary,
    stlsq,
)


def test_polynomial_counts_and_angle_rule():
    duffing = polynomial_dictionary(default_base("duffing", (1.0, 2.0)), 3)
    assert duffing.size == 9  # all monomials of degree 1..3 in two variables
    bicycle = polynomial_dictionary(default_base("bicycle", (50.0, 50.0, 3.0, 8.0)), 3)
    # 4 states + monomials of (v, cos, sin) of degree 1..3 with sin exponent <= 1, minus the duplicate v
    assert bicycle.size == 4 + 15 - 1
    names = bicycle.feature_names()
    assert not any("sin(psi)^2" in n or "sin(psi)^3" in n for n in names)
    assert not any("p_x/s^" in n or "p_x/s*" in n for n in names)  # positions only enter linearly


def test_lift_values_numpy_and_torch_agree():
    spec = polynomial_dictionary(default_base("bicycle", (10.0, 10.0, 2.0, 5.0)), 3)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 4)) * [20, 20, 3, 5]
    z = spec.lift(x)
    base = np.column_stack([x / [10, 10, 2, 5], np.cos(x[:, 2]), np.sin(x[:, 2])])
    expected = np.column_stack([np.prod(base ** np.array(e), axis=1) for e in spec.monomials])
    np.testing.assert_allclose(z, expected, rtol=1e-12)
    np.testing.assert_allclose(z[:, :4] * spec.scale, x, rtol=1e-12)  # the map back is linear
    np.testing.assert_allclose(x, z @ spec.map_back().T, rtol=1e-12)
    zt = spec.lift(torch.as_tensor(x))
    np.testing.assert_allclose(zt.numpy(), z, rtol=1e-12)


def test_rbf_features():
    spec = DictionarySpec(
        state_names=("q", "qd"),
        scale=(2.0, 1.0),
        monomials=((1, 0), (0, 1)),
        rbf_variables=(0, 1),
        rbf_centers=((0.0, 0.0), (1.0, -1.0)),
        rbf_width=0.5,
    )
    x = np.array([[2.0, -1.0], [0.0, 0.0]])
    z = spec.lift(x)
    b = x / [2.0, 1.0]
    for j, c in enumerate(spec.rbf_centers):
        np.testing.assert_allclose(z[:, 2 + j], np.exp(-np.sum((b - c) ** 2, 1) / (2 * 0.25)), rtol=1e-12)
    np.testing.assert_allclose(spec.lift(torch.as_tensor(x, dtype=torch.float32)).numpy(), z, rtol=1e-6)


def test_json_round_trip_and_hash():
    spec = polynomial_dictionary(default_base("duffing", (1.0, 2.0)), 2)
    again = DictionarySpec.from_json(spec.to_json())
    assert again == spec and again.sha256 == spec.sha256
    data = json.loads(spec.to_json())
    data["scale"] = [1.0, 2.5]
    assert DictionarySpec.from_dict(data).sha256 != spec.sha256


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d.update(scale=[1.0, -1.0]), "scale"),
        (lambda d: d["monomials"].__setitem__(0, [0, 1]), "unit vectors"),
        (lambda d: d["monomials"].append([1, 0]), "duplicate"),
        (lambda d: d.update(size=99), "size"),
        (lambda d: d["monomials"].append([0, 0]), "degree"),
    ],
)
def test_bad_spec_is_refused(mutate, match):
    data = json.loads(polynomial_dictionary(default_base("duffing", (1.0, 2.0)), 2).to_json())
    mutate(data)
    with pytest.raises(ConfigError, match=match):
        DictionarySpec.from_dict(data)


def test_lift_shape_error():
    spec = polynomial_dictionary(default_base("duffing", (1.0, 1.0)), 2)
    with pytest.raises(ShapeError, match=r"expected shape \(\*, 2\), got \(3, 3\)"):
        spec.lift(np.zeros((3, 3)))


def test_farthest_point_is_nested_and_seeded():
    pts = np.random.default_rng(1).normal(size=(300, 3))
    a = farthest_point_centers(pts, 10, seed=4)
    b = farthest_point_centers(pts, 4, seed=4)
    np.testing.assert_array_equal(a[:4], b)
    np.testing.assert_array_equal(a, farthest_point_centers(pts, 10, seed=4))


def test_stlsq_recovers_sparse_coefficients():
    rng = np.random.default_rng(2)
    lib = rng.normal(size=(2000, 6))
    xi_true = np.zeros((6, 2))
    xi_true[1, 0], xi_true[4, 0], xi_true[2, 1] = 1.5, -0.7, 2.0
    y = lib @ xi_true + 1e-4 * rng.normal(size=(2000, 2))
    xi = stlsq(lib.T @ lib, lib.T @ y, threshold=0.05)
    np.testing.assert_array_equal(xi != 0, xi_true != 0)
    np.testing.assert_allclose(xi, xi_true, atol=1e-4)


def test_estimate_scale_and_candidates():
    assert estimate_scale(np.array([[3.0, 0.0], [-3.0, 0.0]])) == (3.0, 1e-3)
    base = default_base("duffing", (1.0, 1.0))
    mono = candidate_monomials(base, 2)
    assert mono[:2] == [(1, 0), (0, 1)] and len(mono) == 5
    with pytest.raises(ConfigError, match="degree"):
        candidate_monomials(base, 0)
