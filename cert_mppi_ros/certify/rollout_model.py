r"""A certificate for the model MPPI rolls out: nominal bicycle at ``xi_nom`` + ICODE residual, without ROS.

MPPI rolls out (explicit Euler, step ``dt``) the vector field of
:class:`~cert_mppi_ros.neural.residual.ResidualDynamics`,

.. math::

    F(x, u, \xi) = f(x, u, \xi_{\mathrm{nom}}) + r(x, u, \xi),

with ``f`` the kinematic bicycle (:mod:`cert_mppi_ros.plants.bicycle`) and ``r`` the ICODE residual
network (:class:`~cert_mppi_ros.neural.residual.ResidualNet`). This module bounds, over a stated
:class:`Region` of states, controls and extrinsic inputs,

* ``L_residual``: a SOUND upper bound on the Lipschitz constant of ``x -> r(x, u, xi)`` (2-norm, same ``u``
  and ``xi``), from the network's weights (:func:`residual_lipschitz`);
* ``L_nominal``: a sound analytic bound for ``x -> f(x, u, xi_nom)`` (:func:`nominal_lipschitz`);
* ``L_total = L_nominal + L_residual`` (triangle inequality), the Lipschitz bound of ``F``;

and turns ``L_total`` and a model-error bound ``delta`` (an INPUT: how far the true vector field may be
from ``F``, in state units per second) into the finite-horizon prediction-error tube over the MPPI horizon
(:func:`prediction_tube`). :class:`RolloutModelCertificate` records all of it with the weights' sha256;
:func:`verify_rollout_certificate` recomputes every number in numpy from the loaded model and refuses a
certificate that differs (beyond 1e-9 relative) or names other weights.

What it does NOT say: nothing here measures ``delta`` (the model's accuracy); the bounds are worst-case over
the region and, for the 2-norm Groenwall tube with ``L_total`` dominated by ``v dpsi`` (|d f / d psi| = v),
grow like ``e^{L t}``. Nothing is sampled: every number is an upper bound proved in the docstrings below
(the tests sample to check them, and a sampled maximum is a lower bound, never a certificate).

Only the bicycle benchmark is handled (the Duffing residual would need a state box for the cubic term).
"""

from __future__ import annotations

import dataclasses
import hashlib
import heapq
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cert_mppi_ros.core.errors import ConfigError

if TYPE_CHECKING:
    from cert_mppi_ros.neural.residual import ResidualDynamics, ResidualNet
    from cert_mppi_ros.plants import Plant

CREATED_BY = "cert_mppi_ros.certify.rollout_model"
FORMAT = "cert_mppi_ros.rollout_model_certificate/1"
TUBE_TIMES = (0.5, 1.0, 2.0)
RELATIVE_TOLERANCE = 1e-9
SPEED_PIECES = 50  # speed sub-intervals of the residual bound (0.4 m/s each over [0, 20] m/s)
REFINEMENTS = 3000  # box splits of the residual bound after the speed pieces (about 3 s of numpy)
STATEMENT = (
    "System: explicit-Euler rollouts (step dt) of the nominal kinematic bicycle at xi_nom plus the ICODE "
    "residual network, F(x, u, xi) = f(x, u, xi_nom) + r(x, u, xi). Input: state x = [p_x, p_y, psi, v] "
    "(2-norm), with the control u and the extrinsic input xi held fixed. Output: dx/dt. Region: {region}. "
    "Claims: ||r(x1)-r(x2)|| <= L_residual ||x1-x2||, ||f(x1)-f(x2)|| <= L_nominal ||x1-x2||, "
    "L_total = L_nominal + L_residual; if the true vector field is within delta = {delta:g} (state units/s) "
    "of F along the rollout and both rollouts stay in the region, the Euler prediction error after k steps is "
    "<= (delta/L)((1 + L dt)^k - 1). It bounds the model's sensitivity, not its accuracy: delta is assumed."
)


# ---------------------------------------------------------------------------------------------------------
# region


@dataclass(frozen=True)
class Region:
    """The set the bounds hold on (bicycle). Positions are unbounded and the heading is free (the residual
    and the plant are translation invariant and enter the heading only through sin/cos, so no box is
    needed); the speed lies in ``[speed_low, speed_high]`` [m/s]; the control in the box
    ``[control_low, control_high]`` (intersected with the plant's limits, since both models clip); the
    extrinsic input ``xi = [mu, wind]`` in ``[extrinsic_low, extrinsic_high]``. Defaults: speed [0, 20] m/s
    and the default plant's control and xi boxes; :meth:`for_plant` takes another vehicle's."""

    speed_low: float = 0.0
    speed_high: float = 20.0
    control_low: tuple[float, ...] = (-0.5, -4.0)
    control_high: tuple[float, ...] = (0.5, 3.0)
    extrinsic_low: tuple[float, ...] = (0.3, -6.0)
    extrinsic_high: tuple[float, ...] = (0.9, 6.0)

    def __post_init__(self) -> None:
        values = [self.speed_low, self.speed_high, *self.control_low, *self.control_high]
        values += [*self.extrinsic_low, *self.extrinsic_high]
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise ConfigError(f"region {self!r}: every bound must be a finite number")
        if not self.speed_low <= self.speed_high:
            raise ConfigError(f"region speed [{self.speed_low}, {self.speed_high}] is empty")
        for name in ("control", "extrinsic"):
            low, high = getattr(self, f"{name}_low"), getattr(self, f"{name}_high")
            if len(low) != len(high) or any(a > b for a, b in zip(low, high, strict=True)):
                raise ConfigError(f"region {name} box [{low}, {high}] is empty or malformed")

    @classmethod
    def for_plant(cls, plant: Plant, speed: tuple[float, float] = (0.0, 20.0)) -> Region:
        """The default region of ``plant``: ``speed`` and the plant's own control and xi boxes."""
        return cls(
            float(speed[0]),
            float(speed[1]),
            tuple(float(v) for v in plant.control_low),
            tuple(float(v) for v in plant.control_high),
            tuple(float(v) for v in plant.extrinsic_low),
            tuple(float(v) for v in plant.extrinsic_high),
        )

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Region:
        return cls(
            float(data["speed_low"]),
            float(data["speed_high"]),
            tuple(float(v) for v in data["control_low"]),
            tuple(float(v) for v in data["control_high"]),
            tuple(float(v) for v in data["extrinsic_low"]),
            tuple(float(v) for v in data["extrinsic_high"]),
        )

    def describe(self) -> str:
        return (
            f"p_x, p_y unbounded, psi free, v in [{self.speed_low:g}, {self.speed_high:g}] m/s, "
            f"u in [{list(self.control_low)}, {list(self.control_high)}] (clipped to the plant's limits), "
            f"xi in [{list(self.extrinsic_low)}, {list(self.extrinsic_high)}]"
        )


def _bicycle_params(plant: Plant) -> Any:
    from cert_mppi_ros.plants import KinematicBicycle

    if not isinstance(plant, KinematicBicycle):
        raise ConfigError(
            f"rollout-model certificate: only the bicycle is handled, got {type(plant).__name__!r}"
        )
    return plant.params


def _speed_facts(region: Region, min_speed: float) -> tuple[float, float, float]:
    """``(max |v|, min v^2, min max(|v|, v_min))`` over the speed interval."""
    lo, hi = region.speed_low, region.speed_high
    vmax = max(abs(lo), abs(hi))
    v2min = 0.0 if lo <= 0.0 <= hi else min(lo * lo, hi * hi)
    return vmax, v2min, max(min_speed, math.sqrt(v2min))


def _clipped(region: Region, params: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """Steering and acceleration intervals after the models' clipping."""
    d_lo = min(max(region.control_low[0], -params.steer_limit), params.steer_limit)
    d_hi = min(max(region.control_high[0], -params.steer_limit), params.steer_limit)
    a_lo = min(max(region.control_low[1], params.accel_min), params.accel_max)
    a_hi = min(max(region.control_high[1], params.accel_min), params.accel_max)
    return (d_lo, d_hi), (a_lo, a_hi)


# ---------------------------------------------------------------------------------------------------------
# Lipschitz bounds


@dataclass(frozen=True)
class LipschitzBound:
    """A sound upper bound ``total`` on a Lipschitz constant, with the terms it is composed of."""

    total: float
    terms: dict[str, float] = field(default_factory=dict)
    layer_norms: dict[str, float] = field(default_factory=dict)


def net_weights(net: ResidualNet) -> dict[str, np.ndarray]:
    """The network's tensors as float64 numpy arrays (``hidden{i}.weight`` etc., ``out.*``, ``coupling.*``,
    ``scale``)."""
    out: dict[str, np.ndarray] = {}
    for i, layer in enumerate(net.layers):
        out[f"hidden{i}.weight"] = layer.weight.detach().cpu().double().numpy()
        out[f"hidden{i}.bias"] = layer.bias.detach().cpu().double().numpy()
    out["out.weight"] = net.out.weight.detach().cpu().double().numpy()
    out["out.bias"] = net.out.bias.detach().cpu().double().numpy()
    out["coupling.weight"] = net.coupling.weight.detach().cpu().double().numpy()
    out["coupling.bias"] = net.coupling.bias.detach().cpu().double().numpy()
    out["scale"] = net.scale.detach().cpu().double().numpy()
    return out


def _interval_linear(w: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """Exact interval hull of ``W x + b`` for ``x`` in the box ``[lo, hi]`` (center/radius form)."""
    center, radius = 0.5 * (lo + hi), 0.5 * (hi - lo)
    mid = w @ center + b
    spread = np.abs(w) @ radius
    return mid - spread, mid + spread


def residual_lipschitz(
    net: ResidualNet, region: Region | None = None, pieces: int = 1, refinements: int = 0
) -> LipschitzBound:
    r"""Sound upper bound on the Lipschitz constant of ``x -> r(x, u, xi)`` (2-norm) over ``region``.

    ``refinements``: after the speed pieces, the box with the largest bound is split in two (along its
    widest side relative to the region's: speed, steering, acceleration, mu or wind) that many times, in a
    fixed order (so a re-verification recomputes the same number). The result is the largest bound over
    the final boxes, which cover the region: for a fixed ``(u, xi)`` the pair ``x1, x2`` and the segment
    between them lie in the boxes containing that ``(u, xi)``, which cover the speed interval, and the
    piece argument below applies to them.

    ``pieces``: the speed interval is cut into that many equal pieces and the bound below is computed on
    each (its own ``m_lo``, ``c`` interval and output box); the result is the largest. This is still a
    Lipschitz bound over the whole region: the segment from ``x1`` to ``x2`` crosses the pieces in
    consecutive sub-segments ``[y_i, y_{i+1}]`` (the region is convex in ``(psi, v)``, each piece too), so
    ``||r(x1) - r(x2)|| <= sum_i L_i ||y_{i+1} - y_i|| <= max_i L_i ||x1 - x2||`` (collinear points).

    Notation (bicycle, :mod:`cert_mppi_ros.neural.features`): ``r = T(psi, v) o(v)`` with
    ``o = S (g(phi, s) + sum_j s_j (C_j phi + c_j))`` (``S = diag(scale)``, ``g`` the tanh MLP with weights
    ``W_1 .. W_L``, ``C_j, c_j`` the ICODE matrices ``N_j = [C_j, c_j]``) and
    ``T = blockdiag(R(psi), 1 / m(v), 1)``, ``m(v) = max(|v|, v_min)``. ``phi`` depends on ``x`` only through
    ``v`` (``u`` is fixed and clipped): ``phi(v) = [v/10, v^2 tan(delta)/(10 L), a/4]``, and ``s`` not at all.
    Positions never enter. For ``x1, x2`` in the region (convex in ``(psi, v)``):

    1. ``r(x1) - r(x2) = T(x1) (o(v1) - o(v2)) + (T(x1) - T(x2)) o(v2)`` (add and subtract).
    2. ``R(psi)`` is orthogonal and ``1/m(v1) <= 1/m_lo`` with ``m_lo = min m`` over the speed interval, so
       ``||T(x1) w|| <= ||D w||`` for ``D = diag(1, 1, 1/m_lo, 1)`` (componentwise monotone).
    3. MLP part: ``||D S (g(v1) - g(v2))|| <= ||D S W_L|| prod_{1<i<L} ||W_i|| sup_v ||W_1^phi phi'(v)||
       |v1 - v2|`` (tanh is 1-Lipschitz, ``||A z|| <= ||A||_2 ||z||``, and the mean value inequality
       ``||W_1^phi (phi(v1) - phi(v2))|| <= sup_v ||W_1^phi phi'(v)|| |v1 - v2|`` for the phi columns
       ``W_1^phi`` of ``W_1`` -- the s columns cancel since xi is the same). ``phi'(v) = [0.1, c, 0]`` with
       ``c = v tan(delta) / (5 L)`` in an interval ``[c_lo, c_hi]`` (corners of the speed x tan-steering box);
       ``||A [0.1, c, 0]||`` is convex in ``c`` so its sup is at ``c_lo`` or ``c_hi`` (exact, no sampling).
       This is <= the plain ``||W_1^phi|| Lip(phi)`` product, also reported.
    3'. Local slopes: with the pre-activation box ``[z_lo, z_hi]`` of each hidden layer from (5),
       ``tanh(z_i(v1)) - tanh(z_i(v2)) = theta_i (z_i(v1) - z_i(v2))`` with ``0 <= theta_i <= sigma_i =
       max tanh'`` over ``[z_lo_i, z_hi_i]`` (mean value theorem; the segment's pre-activations stay in the
       box). Writing ``diag(theta) = diag(sigma) diag(theta / sigma)`` with the second factor a contraction,
       ``||A diag(theta)|| <= ||A diag(sigma)||``, so the chain of (3) also holds with ``||W_{i+1}
       diag(sigma_i)||`` in place of ``||W_{i+1}||`` (and ``||D S W_L diag(sigma_L)||`` last); the smaller
       of the two chains is used.
    4. Bilinear part: ``||D S sum_j s_j C_j (phi(v1) - phi(v2))|| <= sup ||D S sum_j s_j C_j [0.1, c, 0]||
       |v1 - v2|`` over ``s`` in the xi box's image and ``c`` in ``[c_lo, c_hi]``; the function is convex in
       ``s`` for fixed ``c`` and in ``c`` for fixed ``s``, so its sup over the box is at a vertex
       (``<= sum_j max|s_j| ||S C_j|| Lip(phi)``, also reported). ``L_o`` = (3) + (4).
    5. Output bound: interval bound propagation (the exact hull of each affine layer over a box, tanh
       monotone) over the box of ``[phi; s]`` gives ``|o_k| <= B_k``; ``||o_{12}|| <= B_12 = hypot(B_1, B_2)``.
    6. Frame term: ``||R(psi1) - R(psi2)||_2 = 2 |sin((psi1 - psi2)/2)| <= |psi1 - psi2|`` and
       ``|1/m(v1) - 1/m(v2)| <= |v1 - v2| / m_lo^2`` (``m`` is 1-Lipschitz, ``m >= m_lo``; 0 when the speed
       interval lies within ``|v| <= v_min``, where ``m`` is constant), so
       ``||(T(x1) - T(x2)) o(v2)|| <= sqrt(B_12^2 dpsi^2 + (B_3/m_lo^2)^2 dv^2)``.
    7. With ``dpsi^2 + dv^2 <= ||x1 - x2||^2``: ``L = min(L_o + max(B_12, B_3/m_lo^2),
       sqrt(B_12^2 + (L_o + B_3/m_lo^2)^2))`` (the first by (6) directly, the second by Cauchy-Schwarz on
       ``B_12 |dpsi| + (L_o + B_3/m_lo^2) |dv|``). Both are upper bounds, hence so is the min.

    All of it is computed in float64 from the (float32) weights; it bounds the exact-arithmetic network.
    """
    if region is None:
        region = Region.for_plant(net.plant)
    if isinstance(pieces, bool) or not isinstance(pieces, int) or pieces < 1:
        raise ConfigError(f"pieces={pieces!r} must be an integer >= 1")
    if isinstance(refinements, bool) or not isinstance(refinements, int) or refinements < 0:
        raise ConfigError(f"refinements={refinements!r} must be an integer >= 0")
    w = net_weights(net)
    edges = np.linspace(region.speed_low, region.speed_high, pieces + 1)
    heap: list[tuple[float, int, Region, LipschitzBound]] = []
    for k in range(pieces):
        lo, hi = float(edges[k]), float(edges[k + 1]) if k + 1 < pieces else region.speed_high
        piece = dataclasses.replace(region, speed_low=lo if k else region.speed_low, speed_high=hi)
        bound = _residual_lipschitz_piece(net, w, piece)
        heapq.heappush(heap, (-bound.total, k, piece, bound))
    width = np.array(_box(region)[1]) - np.array(_box(region)[0])
    width[width == 0] = 1.0
    counter = pieces
    for _ in range(refinements):
        _, _, box, _ = heapq.heappop(heap)
        low, high = (np.array(b) for b in _box(box))
        axis = int(np.argmax((high - low) / width))
        middle = 0.5 * (low[axis] + high[axis])
        for new_low, new_high in ((low[axis], middle), (middle, high[axis])):
            a, b = low.copy(), high.copy()
            a[axis], b[axis] = new_low, new_high
            child = _from_box(a, b)
            bound = _residual_lipschitz_piece(net, w, child)
            heapq.heappush(heap, (-bound.total, counter, child, bound))
            counter += 1
    best = heap[0][3]
    terms = dict(best.terms, pieces=float(pieces), refinements=float(refinements))
    return LipschitzBound(best.total, terms, best.layer_norms)


def _box(region: Region) -> tuple[list[float], list[float]]:
    """``(low, high)`` of ``[v, delta, a, mu, wind]``."""
    low = [region.speed_low, *region.control_low, *region.extrinsic_low]
    high = [region.speed_high, *region.control_high, *region.extrinsic_high]
    return low, high


def _from_box(low: np.ndarray, high: np.ndarray) -> Region:
    return Region(
        float(low[0]),
        float(high[0]),
        (float(low[1]), float(low[2])),
        (float(high[1]), float(high[2])),
        (float(low[3]), float(low[4])),
        (float(high[3]), float(high[4])),
    )


def _residual_lipschitz_piece(net: ResidualNet, w: dict[str, np.ndarray], region: Region) -> LipschitzBound:
    params = _bicycle_params(net.plant)
    p = net.frame.feature_dim
    wheelbase = params.wheelbase
    vmax, v2min, m_lo = _speed_facts(region, params.min_speed)
    (d_lo, d_hi), (a_lo, a_hi) = _clipped(region, params)
    t_lo, t_hi = math.tan(d_lo), math.tan(d_hi)
    corners = [v * t / (5.0 * wheelbase) for v in (region.speed_low, region.speed_high) for t in (t_lo, t_hi)]
    c_lo, c_hi = min(corners), max(corners)
    dphi = [np.array([0.1, c, 0.0]) for c in (c_lo, c_hi)]
    lip_phi = max(float(np.linalg.norm(d)) for d in dphi)  # sup ||phi'(v)||, convex in c

    scale = w["scale"]
    d_diag = np.array([1.0, 1.0, 1.0 / m_lo, 1.0])
    ds = d_diag * scale  # D S as a vector
    hidden = [(w[f"hidden{i}.weight"], w[f"hidden{i}.bias"]) for i in range(len(net.layers))]
    w_out, b_out = w["out.weight"], w["out.bias"]

    # boxes of s, phi and (interval bound propagation) of every hidden layer's pre-activation
    xi_lo, xi_hi = np.array(region.extrinsic_low), np.array(region.extrinsic_high)
    plant_lo = np.asarray(net.plant.extrinsic_low, float)
    plant_hi = np.asarray(net.plant.extrinsic_high, float)
    s_lo = (2.0 * xi_lo - (plant_lo + plant_hi)) / (plant_hi - plant_lo)  # s is affine increasing in xi
    s_hi = (2.0 * xi_hi - (plant_lo + plant_hi)) / (plant_hi - plant_lo)
    phi_lo = np.array([region.speed_low / 10.0, 0.0, a_lo / 4.0])
    phi_hi = np.array([region.speed_high / 10.0, 0.0, a_hi / 4.0])
    lat = [v2 * t / (10.0 * wheelbase) for v2 in (v2min, vmax * vmax) for t in (t_lo, t_hi)]
    phi_lo[1], phi_hi[1] = min(lat), max(lat)
    lo, hi = np.concatenate([phi_lo, s_lo]), np.concatenate([phi_hi, s_hi])
    slopes = []  # sigma_i = max tanh' over each unit's pre-activation interval
    for wi, bi in hidden:
        z_lo, z_hi = _interval_linear(wi, bi, lo, hi)
        nearest = np.where((z_lo <= 0) & (z_hi >= 0), 0.0, np.minimum(np.abs(z_lo), np.abs(z_hi)))
        slopes.append(1.0 - np.tanh(nearest) ** 2)
        lo, hi = np.tanh(z_lo), np.tanh(z_hi)

    # (3) the MLP part
    layer_norms: dict[str, float] = {}
    for i, (wi, _) in enumerate(hidden):
        layer_norms[f"W{i + 1}"] = float(np.linalg.norm(wi, 2))
    layer_norms[f"W{len(hidden) + 1}"] = float(np.linalg.norm(w_out, 2))
    first = hidden[0][0] if hidden else ds[:, None] * w_out
    first_phi = first[:, :p]
    layer_norms["W1_phi"] = float(np.linalg.norm(first_phi, 2))
    head = max(float(np.linalg.norm(first_phi @ d)) for d in dphi)
    if hidden:
        middle = math.prod(float(np.linalg.norm(wi, 2)) for wi, _ in hidden[1:])
        last = float(np.linalg.norm(ds[:, None] * w_out, 2))
        layer_norms["DS_Wout"] = last
        mlp_plain = layer_norms["W1_phi"] * lip_phi * middle * last
        # (3') the same chain with the local tanh slopes: ||DS W_L diag(sigma_L)|| ... ||W_2 diag(sigma_1)||
        local = math.prod(
            float(np.linalg.norm(wi * slopes[i - 1][None, :], 2)) for i, (wi, _) in enumerate(hidden) if i
        )
        local *= float(np.linalg.norm((ds[:, None] * w_out) * slopes[-1][None, :], 2))
        mlp = min(head * middle * last, head * local)
    else:
        mlp = head
        mlp_plain = layer_norms["W1_phi"] * lip_phi

    # (4) the bilinear part
    q, n = net.frame.extrinsic_feature_dim, net.frame.state_dim
    cw = w["coupling.weight"].reshape(q, n, p)
    cb = w["coupling.bias"].reshape(q, n)
    bilinear = 0.0
    for s_vertex in itertools.product(*zip(s_lo.tolist(), s_hi.tolist(), strict=True)):
        mat = ds[:, None] * np.tensordot(np.asarray(s_vertex), cw, axes=1)
        bilinear = max(bilinear, *(float(np.linalg.norm(mat @ d)) for d in dphi))
    s_abs = np.maximum(np.abs(s_lo), np.abs(s_hi))
    bilinear_plain = float(sum(s_abs[j] * np.linalg.norm(ds[:, None] * cw[j], 2) for j in range(q)) * lip_phi)
    layer_norms.update({f"N{j + 1}": float(np.linalg.norm(cw[j], 2)) for j in range(q)})
    lip_o = mlp + bilinear

    # (5) output magnitude by interval bound propagation (the hidden layers' boxes come from above)
    g_lo, g_hi = _interval_linear(w_out, b_out, lo, hi)
    for j in range(q):
        y_lo, y_hi = _interval_linear(cw[j], cb[j], phi_lo, phi_hi)
        prods = np.stack([y_lo * s_lo[j], y_lo * s_hi[j], y_hi * s_lo[j], y_hi * s_hi[j]])
        g_lo, g_hi = g_lo + prods.min(0), g_hi + prods.max(0)
    bound_o = scale * np.maximum(np.abs(g_lo), np.abs(g_hi))
    b12, b3 = float(math.hypot(bound_o[0], bound_o[1])), float(bound_o[2])

    # (6)-(7) the frame term and the total; 1/m is constant where |v| <= v_min (Lipschitz 0 there)
    yaw_gain = 0.0 if vmax <= params.min_speed else b3 / (m_lo * m_lo)
    total_a = lip_o + max(b12, yaw_gain)
    total_b = math.sqrt(b12 * b12 + (lip_o + yaw_gain) ** 2)
    total = min(total_a, total_b)
    terms = {
        "lip_phi": lip_phi,
        "mlp": mlp,
        "mlp_plain_product": mlp_plain,
        "bilinear": bilinear,
        "bilinear_plain": bilinear_plain,
        "lip_output": lip_o,
        "bound_o1": float(bound_o[0]),
        "bound_o2": float(bound_o[1]),
        "bound_o3": float(bound_o[2]),
        "bound_o4": float(bound_o[3]),
        "rotation": b12,
        "yaw_division": yaw_gain,
        "min_speed_effective": m_lo,
        "worst_speed_low": region.speed_low,
        "worst_speed_high": region.speed_high,
    }
    return LipschitzBound(float(total), terms, layer_norms)


def nominal_lipschitz(
    plant: Plant, region: Region | None = None, extrinsic: Sequence[float] | np.ndarray | None = None
) -> LipschitzBound:
    r"""Sound analytic bound on the Lipschitz constant of ``x -> f(x, u, xi)`` (bicycle, 2-norm).

    ``extrinsic``: the xi the plant is evaluated at (MPPI's nominal model: ``xi_nom``); None: sup over the
    region's xi box. ``f`` depends on ``x`` through ``(psi, v)`` only; its Jacobian columns are
    ``d f / d psi = [-(v sin psi + d cos psi), v cos psi - d sin psi, 0, 0]`` (``d = k_w wind``, norm
    ``sqrt(v^2 + d^2)``) and ``d f / d v = [cos psi, sin psi, y'(v), -c_d]`` with their inner product
    ``-d``. The yaw rate ``y(v) = sgn(v) G tanh(v^2 t / (L G)) / max(|v|, v_min)`` (``G = mu g``,
    ``t = tan(delta)``, clipped) is continuous and piecewise C^1 with ``|y'| <= 2 |t| / L``: for
    ``|v| <= v_min``, ``|y'| = 2 |v| |t| sech^2(.) / (L v_min) <= 2|t|/L``; for ``|v| > v_min``,
    ``y' = 2 t sech^2(w) / L - G tanh(w) / v^2`` (``w = v^2 t / (L G)``), a difference of two terms of the
    same sign, so ``|y'| <= max(2|t|/L, G |w| / v^2 = |t|/L)`` (``|tanh w| <= |w|``). ``a_lon`` gives
    ``-c_d`` (the tanh saturation does not depend on v). Hence ``J^T J = [[v^2 + d^2, -d], [-d,
    1 + y'^2 + c_d^2]]``, whose largest eigenvalue ``(A + B)/2 + sqrt(((A - B)/2)^2 + d^2)`` increases in
    ``A``, ``B`` and ``|d|``: evaluate it at ``A = v_max^2 + d_max^2``, ``B = 1 + (2 t_max / L)^2 + c_d^2``.
    The mean value inequality along the segment (the region is convex in ``(psi, v)``) makes
    ``sup ||J||_2`` a Lipschitz bound.
    """
    params = _bicycle_params(plant)
    if region is None:
        region = Region.for_plant(plant)
    vmax, _, _ = _speed_facts(region, params.min_speed)
    (d_lo, d_hi), _ = _clipped(region, params)
    t_max = max(abs(math.tan(d_lo)), abs(math.tan(d_hi)))
    if extrinsic is None:
        wind_max = max(abs(region.extrinsic_low[1]), abs(region.extrinsic_high[1]))
    else:
        wind_max = abs(float(extrinsic[1]))
    drift = params.wind_gain * wind_max
    yaw_slope = 2.0 * t_max / params.wheelbase
    a = vmax * vmax + drift * drift
    b = 1.0 + yaw_slope * yaw_slope + params.drag * params.drag
    lam = 0.5 * (a + b) + math.sqrt(0.25 * (a - b) ** 2 + drift * drift)
    terms = {"speed_max": vmax, "drift_max": drift, "yaw_slope": yaw_slope, "heading_column": math.sqrt(a)}
    return LipschitzBound(math.sqrt(lam), terms, {})


# ---------------------------------------------------------------------------------------------------------
# prediction tube


@dataclass(frozen=True)
class PredictionTube:
    """Prediction-error bounds on the grid ``times = k dt``, ``k = 0..H``.

    ``continuous``: Groenwall, ``||e(t)|| <= (delta/L)(e^{L t} - 1)`` for two continuous-time flows whose
    vector fields differ by at most ``delta`` while one of them is ``L``-Lipschitz. ``euler``: the exact
    recursion for two explicit-Euler rollouts with the same step, ``e_{k+1} <= (1 + L dt) e_k + delta dt``,
    ``e_0 = 0``, i.e. ``e_k <= (delta/L)((1 + L dt)^k - 1)`` (<= the continuous one, since
    ``1 + L dt <= e^{L dt}``). ``applies_to_mppi`` names the one for MPPI's Euler rollouts: ``euler`` --
    it compares the model's Euler rollout with an Euler rollout of the true vector field (or any system whose
    Euler step moves at most ``delta dt`` away from the model's); the Euler discretization error of the true
    continuous-time plant is not included and must be folded into ``delta`` if that is the comparison.
    Both assume both trajectories stay in the certificate's region.
    """

    times: tuple[float, ...]
    continuous: tuple[float, ...]
    euler: tuple[float, ...]
    applies_to_mppi: str = "euler"

    def at(self, t: float, kind: str = "euler") -> float:
        """The bound at the grid time nearest ``t``."""
        k = int(np.argmin(np.abs(np.asarray(self.times) - t)))
        return (self.euler if kind == "euler" else self.continuous)[k]


def prediction_tube(lipschitz_total: float, model_error: float, horizon: float, dt: float) -> PredictionTube:
    """The tube of :class:`PredictionTube` for Lipschitz ``L`` [1/s], model error ``delta`` [state units /
    s], over ``horizon`` [s] at MPPI's step ``dt`` [s] (``horizon`` must be a whole number of steps)."""
    lip, delta = float(lipschitz_total), float(model_error)
    if not (math.isfinite(lip) and lip >= 0 and math.isfinite(delta) and delta >= 0):
        raise ConfigError(f"prediction_tube: L={lip!r} and delta={delta!r} must be finite and >= 0")
    if not (dt > 0 and horizon > 0):
        raise ConfigError(f"prediction_tube: horizon={horizon!r} and dt={dt!r} must be > 0")
    steps = round(horizon / dt)
    if steps < 1 or abs(steps * dt - horizon) > 1e-9 * max(1.0, horizon):
        raise ConfigError(f"horizon={horizon!r} s is not a whole number of dt={dt!r} s steps")
    times = tuple(k * dt for k in range(steps + 1))
    if lip == 0.0:
        cont = tuple(delta * t for t in times)
        euler = cont
    else:
        cont = tuple(delta / lip * math.expm1(lip * t) for t in times)
        growth = math.log1p(lip * dt)
        euler = tuple(delta / lip * math.expm1(k * growth) for k in range(steps + 1))
    return PredictionTube(times, cont, euler, "euler")


# ---------------------------------------------------------------------------------------------------------
# certificate


def weights_sha256(model: ResidualDynamics) -> str:
    """The artifact's weights sha256 (recorded in its metadata and checked at load); for a model that was not
    loaded from an artifact, the sha256 of its tensors (name, dtype, shape and bytes, in name order)."""
    recorded = (model.metadata or {}).get("weights", {}).get("sha256")
    if isinstance(recorded, str) and recorded:
        return recorded
    digest = hashlib.sha256(b"cert_mppi_ros.rollout_model.tensors/1")
    for name, tensor in sorted(model.net.state_dict().items()):
        arr = tensor.detach().cpu().contiguous().numpy()
        digest.update(f"{name}:{arr.dtype}:{list(arr.shape)}".encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class RolloutModelCertificate:
    """What :func:`certify_rollout_model` proves about one residual model (see :data:`STATEMENT`)."""

    model_sha256: str
    benchmark: str
    region: Region
    nominal_extrinsic: tuple[float, ...]
    L_residual: float
    L_nominal: float
    L_total: float
    layer_norms: dict[str, float]
    residual_terms: dict[str, float]
    delta: float
    horizon: float
    dt: float
    speed_pieces: int
    refinements: int
    tube_euler: dict[str, float]
    tube_continuous: dict[str, float]
    statement: str
    created_by: str = CREATED_BY
    content_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["format"] = FORMAT
        out["region"] = self.region.to_dict()
        out["nominal_extrinsic"] = list(self.nominal_extrinsic)
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RolloutModelCertificate:
        fields = {k: v for k, v in data.items() if k != "format"}
        fields["region"] = Region.from_dict(data["region"])
        fields["nominal_extrinsic"] = tuple(float(v) for v in data["nominal_extrinsic"])
        for name in ("layer_norms", "residual_terms", "tube_euler", "tube_continuous"):
            fields[name] = {str(k): float(v) for k, v in data[name].items()}
        for name in ("L_residual", "L_nominal", "L_total", "delta", "horizon", "dt"):
            fields[name] = float(data[name])
        fields["speed_pieces"] = int(data["speed_pieces"])
        fields["refinements"] = int(data["refinements"])
        return cls(**fields)


def _default_timing() -> tuple[float, float]:
    from cert_mppi_ros.mppi.config import default_config

    config = default_config("bicycle")
    return float(config.horizon), float(config.dt)


def certify_rollout_model(
    model: ResidualDynamics,
    region: Region | None = None,
    delta: float = 0.1,
    horizon: float | None = None,
    dt: float | None = None,
    speed_pieces: int = SPEED_PIECES,
    refinements: int = REFINEMENTS,
) -> RolloutModelCertificate:
    """Build the certificate of ``model`` over ``region`` (default :meth:`Region.for_plant`) for a model
    error ``delta`` [state units / s]; ``horizon`` and ``dt`` default to MPPI's (``default_config``: 2 s,
    0.02 s). The tube is recorded at 0.5, 1 and 2 s (those within the horizon). ``speed_pieces`` and
    ``refinements``: see :func:`residual_lipschitz` (more, a tighter bound and a longer computation;
    recorded so verification recomputes the same number)."""
    if region is None:
        region = Region.for_plant(model.plant)
    default_horizon, default_dt = _default_timing()
    horizon = default_horizon if horizon is None else float(horizon)
    dt = default_dt if dt is None else float(dt)
    residual = residual_lipschitz(model.net, region, pieces=speed_pieces, refinements=refinements)
    nominal = nominal_lipschitz(model.plant, region, extrinsic=model.nominal_extrinsic)
    total = nominal.total + residual.total
    tube = prediction_tube(total, delta, horizon, dt)
    times = [t for t in TUBE_TIMES if t <= horizon + 1e-12]
    return RolloutModelCertificate(
        model_sha256=weights_sha256(model),
        benchmark=model.net.benchmark,
        region=region,
        nominal_extrinsic=tuple(float(v) for v in model.nominal_extrinsic),
        L_residual=residual.total,
        L_nominal=nominal.total,
        L_total=total,
        layer_norms=dict(residual.layer_norms),
        residual_terms=dict(residual.terms),
        delta=float(delta),
        horizon=horizon,
        dt=dt,
        speed_pieces=int(speed_pieces),
        refinements=int(refinements),
        tube_euler={f"{t:g}": tube.at(t, "euler") for t in times},
        tube_continuous={f"{t:g}": tube.at(t, "continuous") for t in times},
        statement=STATEMENT.format(region=region.describe(), delta=float(delta)),
    )


@dataclass(frozen=True)
class RolloutVerification:
    """Outcome of :func:`verify_rollout_certificate`: ``ok`` and the reason."""

    ok: bool
    message: str

    def __bool__(self) -> bool:
        return self.ok


def _differs(a: float, b: float) -> bool:
    if a == b:  # also equal infinities
        return False
    if not (math.isfinite(a) and math.isfinite(b)):
        return True
    return abs(a - b) > RELATIVE_TOLERANCE * max(abs(a), abs(b))


def verify_rollout_certificate(cert: RolloutModelCertificate, model: ResidualDynamics) -> RolloutVerification:
    """Recompute ``cert`` from the LOADED ``model`` in numpy (spectral norms by ``numpy.linalg.norm(W, 2)``)
    and refuse it (``ok`` False with the reason) when the weights' sha256, the benchmark or the nominal xi
    differ, or any recorded number differs from the recomputed one by more than 1e-9 relative."""
    try:
        sha = weights_sha256(model)
        if cert.model_sha256 != sha:
            return RolloutVerification(
                False, f"model sha256 {cert.model_sha256[:16]}... does not match the loaded {sha[:16]}..."
            )
        if cert.benchmark != model.net.benchmark:
            return RolloutVerification(False, f"benchmark {cert.benchmark!r} != {model.net.benchmark!r}")
        fresh = certify_rollout_model(
            model,
            cert.region,
            cert.delta,
            cert.horizon,
            cert.dt,
            speed_pieces=cert.speed_pieces,
            refinements=cert.refinements,
        )
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        return RolloutVerification(False, f"cannot recompute the certificate: {exc}")
    if fresh.nominal_extrinsic != cert.nominal_extrinsic:
        return RolloutVerification(
            False, f"nominal xi {list(cert.nominal_extrinsic)} != the model's {list(fresh.nominal_extrinsic)}"
        )
    for name in ("L_residual", "L_nominal", "L_total"):
        if _differs(getattr(cert, name), getattr(fresh, name)):
            return RolloutVerification(
                False,
                f"{name} = {getattr(cert, name)!r} differs from the recomputed {getattr(fresh, name)!r}",
            )
    for name in ("layer_norms", "residual_terms", "tube_euler", "tube_continuous"):
        got, want = getattr(cert, name), getattr(fresh, name)
        if set(got) != set(want):
            return RolloutVerification(False, f"{name} keys {sorted(got)} != {sorted(want)}")
        for key, value in want.items():
            if _differs(got[key], value):
                return RolloutVerification(
                    False, f"{name}[{key!r}] = {got[key]!r} differs from the recomputed {value!r}"
                )
    if cert.statement != fresh.statement:
        return RolloutVerification(False, "the statement differs from the one these numbers support")
    return RolloutVerification(
        True,
        f"L_residual={fresh.L_residual:.6g}, L_nominal={fresh.L_nominal:.6g}, L_total={fresh.L_total:.6g} 1/s; "
        f"Euler tube at {cert.horizon:g} s: {fresh.tube_euler.get(f'{cert.horizon:g}', float('nan')):.6g}",
    )


def certificate_path(model_path: str | Path) -> Path:
    """``residual_bicycle.json`` -> ``residual_bicycle.rollout.cert.json`` (beside the model)."""
    from cert_mppi_ros.certify.certificate import sidecar_path

    return sidecar_path(model_path, "rollout")


def write_rollout_certificate(cert: RolloutModelCertificate, model_path: str | Path) -> Path:
    """Write ``cert`` beside the model with its content sha256 (its ``model_sha256`` is the weights')."""
    from cert_mppi_ros.certify.certificate import content_hash
    from cert_mppi_ros.core.files import atomic_write

    cert = dataclasses.replace(cert, content_sha256=None)
    cert = dataclasses.replace(cert, content_sha256=content_hash(json.loads(cert.to_json())))
    target = certificate_path(model_path)
    return atomic_write(target, lambda handle: handle.write(cert.to_json()))


def load_rollout_certificate(path: str | Path) -> RolloutModelCertificate:
    """Read a certificate written by :func:`write_rollout_certificate`; ArtifactError if unreadable,
    of another format, or edited after it was written (content sha256). Whether it is about a model is
    :func:`verify_rollout_certificate`'s question (the weights' sha256 and every number)."""
    from cert_mppi_ros.certify.certificate import content_hash
    from cert_mppi_ros.core.errors import ArtifactError

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: unreadable rollout-model certificate ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ArtifactError(f"{path}: format={got!r}, expected {FORMAT!r}")
    if data.get("content_sha256") is None or data["content_sha256"] != content_hash(data):
        raise ArtifactError(f"{path}: certificate content was modified after it was written (content_sha256)")
    try:
        return RolloutModelCertificate.from_dict(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{path}: malformed rollout-model certificate ({exc})") from None
