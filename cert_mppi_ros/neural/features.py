r"""Benchmark-specific input features and output frames shared by the neural models.

A learned vector field sees the state through a :class:`Frame`: ``inputs`` maps (state, control) to
scaled, invariant features ``phi`` (B, p); ``extrinsic_features`` maps (time, xi) to ``s`` (B, q);
``to_derivative`` maps a network output ``r`` (B, n) in the frame's units back to ``dx/dt`` (B, n).

Bicycle (:class:`BicycleFrame`), state ``[p_x, p_y, psi, v]``:

* positions never enter (translation invariance) and heading enters only through the rotation of a
  body-frame output, so the learned term is invariant to translation and equivariant to rotation:
  ``phi = [v / 10, a_lat,cmd / 10, a / 4]`` with ``a_lat,cmd = v^2 tan(delta) / L`` [m/s^2];
* ``s = [(mu - 0.6) / 0.3, wind / 6]`` (each in [-1, 1] over the benchmark box);
* ``r = [r_long, r_lat, r_acc, r_v]`` (m/s, m/s, m/s^2, m/s^2) gives
  ``dp_x = cos(psi) r_long - sin(psi) r_lat``, ``dp_y = sin(psi) r_long + cos(psi) r_lat``,
  ``dpsi = r_acc / max(|v|, v_min)`` (a lateral-acceleration residual turned into a yaw rate the way the
  plant does) and ``dv = r_v``.

Duffing (:class:`DuffingFrame`), state ``[q, q']``:

* ``phi = [q / 2, q' / 3, u / 3]``;
* ``s = [w(t)]`` with ``w(t) = a_w cos(omega t)`` from :meth:`~cert_mppi_ros.plants.Duffing.disturbance`
  (the known harmonic whose amplitude is the extrinsic input; the same signal the Koopman ``E w`` term uses);
* ``r`` is ``dx/dt`` directly.

Latent models (CSODE, ICODE) also use

* ``coordinates(state, reference)``: the modelled coordinates ``y`` (B, n), scaled to O(1). Duffing:
  ``y = [q / 2, q' / 3]``. Bicycle: the state in the body frame of ``reference`` (the rollout's initial
  state), ``y = [R(-psi_0)(p - p_0) / 10, psi - psi_0, v / 10]``, so the prediction is exactly invariant to
  translation and equivariant to rotation; ``from_coordinates`` inverts it;
* ``control_features(y, control)``: the input the linear ``B u`` term sees. Duffing: ``u / 3``. Bicycle: the
  known input transformation ``[v tan(delta) / L, a / 4]`` (the commanded yaw rate in rad/s, which needs the
  speed, read from ``y``): the kinematic bicycle is not affine in the steering angle, and without this
  ``B u`` could not turn it;
* ``raw_inputs(state, control)``: the unstructured input of the vanilla NODE. Bicycle:
  ``[sin psi, cos psi, v / 10, delta / 0.5, a / 4]`` (positions never enter); Duffing as ``phi``.

Controls are clipped to the plant's limits first, as the plant does.
"""

from __future__ import annotations

import math

import torch

from ..core.errors import ConfigError
from ..plants import Duffing, KinematicBicycle, Plant


class Frame:
    """Feature map and output frame of one benchmark (see the module docstring)."""

    benchmark: str
    feature_dim: int
    extrinsic_feature_dim: int
    state_dim: int

    def __init__(self, plant: Plant) -> None:
        self.plant = plant

    def inputs(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def extrinsic_features(self, time: torch.Tensor | float, extrinsic: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError  # pragma: no cover

    def to_derivative(self, state: torch.Tensor, out: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    raw_input_dim: int
    coordinate_low: tuple[float, ...]
    coordinate_high: tuple[float, ...]
    control_feature_dim: int
    node_output_scale: tuple[float, ...]

    def raw_inputs(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def coordinates(self, state: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def from_coordinates(self, coords: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError  # pragma: no cover

    def control_features(self, coords: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError  # pragma: no cover

    def environment(self, extrinsic: torch.Tensor) -> torch.Tensor:
        """The extrinsic input scaled affinely to [-1, 1]^k over the plant's box (the bundle's base point)."""
        low = torch.as_tensor(self.plant.extrinsic_low, dtype=extrinsic.dtype, device=extrinsic.device)
        high = torch.as_tensor(self.plant.extrinsic_high, dtype=extrinsic.dtype, device=extrinsic.device)
        return (2.0 * extrinsic - (low + high)) / (high - low)


class BicycleFrame(Frame):
    benchmark = "bicycle"
    feature_dim = 3
    extrinsic_feature_dim = 2
    state_dim = 4

    def __init__(self, plant: KinematicBicycle) -> None:
        super().__init__(plant)
        p = plant.params
        self._inv_wheelbase = 1.0 / p.wheelbase
        self._steer = p.steer_limit
        self._accel = (p.accel_min, p.accel_max)
        self._min_speed = p.min_speed
        low, high = plant.extrinsic_low, plant.extrinsic_high
        self._xi_center = [0.5 * (lo + hi) for lo, hi in zip(low.tolist(), high.tolist(), strict=True)]
        self._xi_scale = [0.5 * (hi - lo) for lo, hi in zip(low.tolist(), high.tolist(), strict=True)]

    def inputs(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        v = state[..., 3]
        delta = control[..., 0].clamp(-self._steer, self._steer)
        accel = control[..., 1].clamp(*self._accel)
        lateral_cmd = v * v * torch.tan(delta) * self._inv_wheelbase
        return torch.stack([v * 0.1, lateral_cmd * 0.1, accel * 0.25], -1)

    def extrinsic_features(self, time: torch.Tensor | float, extrinsic: torch.Tensor) -> torch.Tensor:
        del time
        mu = (extrinsic[..., 0] - self._xi_center[0]) / self._xi_scale[0]
        wind = (extrinsic[..., 1] - self._xi_center[1]) / self._xi_scale[1]
        return torch.stack([mu, wind], -1)

    def to_derivative(self, state: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        psi, v = state[..., 2], state[..., 3]
        c, s = torch.cos(psi), torch.sin(psi)
        r_long, r_lat, r_acc, r_v = out.unbind(-1)
        yaw = r_acc / v.abs().clamp_min(self._min_speed)
        return torch.stack([c * r_long - s * r_lat, s * r_long + c * r_lat, yaw, r_v], -1)

    raw_input_dim = 5
    # box of the modelled coordinates y used by the dense sector check (|p| <= 20 m, any heading, 0-16 m/s)
    coordinate_low = (-2.0, -2.0, -math.pi, 0.0)
    coordinate_high = (2.0, 2.0, math.pi, 1.6)
    control_feature_dim = 2
    node_output_scale = (10.0, 10.0, 2.0, 4.0)

    def raw_inputs(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        psi, v = state[..., 2], state[..., 3]
        delta = control[..., 0].clamp(-self._steer, self._steer)
        accel = control[..., 1].clamp(*self._accel)
        return torch.stack([torch.sin(psi), torch.cos(psi), v * 0.1, delta / self._steer, accel * 0.25], -1)

    def coordinates(self, state: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        psi0 = reference[..., 2:3]
        c, s = torch.cos(psi0), torch.sin(psi0)
        dx = state[..., 0:1] - reference[..., 0:1]
        dy = state[..., 1:2] - reference[..., 1:2]
        return torch.cat(
            [(c * dx + s * dy) * 0.1, (c * dy - s * dx) * 0.1, state[..., 2:3] - psi0, state[..., 3:4] * 0.1],
            -1,
        )

    def from_coordinates(self, coords: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        psi0 = reference[..., 2:3]
        c, s = torch.cos(psi0), torch.sin(psi0)
        ex, ey = coords[..., 0:1] * 10.0, coords[..., 1:2] * 10.0
        return torch.cat(
            [
                reference[..., 0:1] + c * ex - s * ey,
                reference[..., 1:2] + s * ex + c * ey,
                coords[..., 2:3] + psi0,
                coords[..., 3:4] * 10.0,
            ],
            -1,
        )

    def control_features(self, coords: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        v = coords[..., 3] * 10.0
        delta = control[..., 0].clamp(-self._steer, self._steer)
        accel = control[..., 1].clamp(*self._accel)
        yaw_rate_cmd = v * torch.tan(delta) * self._inv_wheelbase
        return torch.stack([yaw_rate_cmd, accel * 0.25], -1)


class DuffingFrame(Frame):
    benchmark = "duffing"
    feature_dim = 3
    extrinsic_feature_dim = 1
    state_dim = 2

    def __init__(self, plant: Duffing) -> None:
        super().__init__(plant)
        self._limit = plant.params.control_limit
        self._omega = plant.params.omega

    def inputs(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        u = control[..., 0].clamp(-self._limit, self._limit)
        return torch.stack([state[..., 0] * 0.5, state[..., 1] * (1.0 / 3.0), u * (1.0 / 3.0)], -1)

    def extrinsic_features(self, time: torch.Tensor | float, extrinsic: torch.Tensor) -> torch.Tensor:
        if isinstance(time, torch.Tensor):
            phase = torch.cos(self._omega * time.to(extrinsic.dtype))
            return extrinsic[..., :1] * phase.reshape(phase.shape + (1,) * (extrinsic.dim() - phase.dim()))
        return extrinsic[..., :1] * math.cos(self._omega * float(time))

    def to_derivative(self, state: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        del state
        return out

    raw_input_dim = 3
    # box of y: |q| <= 3 m, |q'| <= 6 m/s
    coordinate_low = (-1.5, -2.0)
    coordinate_high = (1.5, 2.0)
    control_feature_dim = 1
    node_output_scale = (3.0, 5.0)

    def raw_inputs(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        return self.inputs(state, control)

    def coordinates(self, state: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        del reference
        return torch.stack([state[..., 0] * 0.5, state[..., 1] * (1.0 / 3.0)], -1)

    def from_coordinates(self, coords: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        del reference
        return torch.stack([coords[..., 0] * 2.0, coords[..., 1] * 3.0], -1)

    def control_features(self, coords: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        del coords
        return control[..., :1].clamp(-self._limit, self._limit) * (1.0 / 3.0)


def make_frame(plant: Plant) -> Frame:
    """Return the :class:`Frame` of ``plant``."""
    if isinstance(plant, KinematicBicycle):
        return BicycleFrame(plant)
    if isinstance(plant, Duffing):
        return DuffingFrame(plant)
    raise ConfigError(f"plant {type(plant).__name__!r} has no feature frame; expected a benchmark plant")
