r"""The Koopman model artifact: ``z+ = A z + B u + E w``, ``z = g(x)``, ``x = C z`` (paper eq. 6).

:class:`KoopmanModel` implements :class:`~cert_mppi_ros.core.dynamics.DiscreteDynamics`: ``step`` lifts the
state, applies one linear step and maps back, on numpy arrays or torch tensors (the torch copies of the
matrices are made once per dtype/device, and only the n rows of ``C [A B E]`` that the map back needs are
used, so a (1500, n) batch costs one (1500, N) lift and one small matmul).

``extrinsic -> w``: see :mod:`cert_mppi_ros.koopman.disturbance` (bicycle: normalized friction and wind
deviations; Duffing: ``a_w cos(1.2 t)``, which is why ``step`` takes the time). Controls are clipped to the
plant's limits before use, as the plant itself does.

File format (``.npz``, readable with ``numpy.load(path)`` and ``json.loads``; no pickle):

========================  ==============================================================================
``A`` (N, N), ``B`` (N, m), ``E`` (N, p)   the model, in the dictionary's scaled coordinates
``C`` (n, N)              map back to the state, ``x = C z`` (``C = [diag(scale), 0]``)
``Q`` (N, N)              covariance of the one-step lifted residual on the training data (process noise)
``R`` (n, n)              default measurement-noise covariance of the state measurement [state units^2]
``control_low/high`` (m,) control limits applied before the linear step
``dictionary``            JSON of :class:`~cert_mppi_ros.koopman.dictionary.DictionarySpec`
``disturbance``           JSON of :class:`~cert_mppi_ros.koopman.disturbance.DisturbanceMap`
``metadata``              JSON: benchmark, dt, names, training data hashes, regularization, RMSEs, command
``F`` (N, q - m - p)      (format 2) coefficients of the higher input terms ``q[m + p:]``
``K`` (N, q N)            (format 2) input-state coupling, ``q = [u, w, u (x) w, u^3, u (x) w^2]``; block k
                          is ``K_k``
``frame``                 (format 2) JSON of :class:`~cert_mppi_ros.koopman.frame.PoseFrame`
``format``, ``digest``    format tag, and sha256 of all the above (detects a modified file)
========================  ==============================================================================

Bilinear models in the pose frame (``frame`` 'pose', ``K`` not empty; issue 15) are

.. math::  z^+ = A z + B u + E w + F\, q_{m+p:} + \sum_k q_k K_k z, \qquad
           q = [u;\ w;\ u \otimes w;\ u^3;\ u \otimes w^2],\quad z = g(x \ominus x_a),

lifted in the frame of an anchor pose ``x_a`` (:mod:`~cert_mppi_ros.koopman.frame`): the steering acts
through its products with the speed observables, the friction and the wind through their products with the
state and the controls, as the physics has them. :meth:`KoopmanModel.step` anchors at the current state (one step, then
back to the world), :meth:`KoopmanModel.predict` at the initial state of the whole rollout. Both are
exactly invariant to translating and rotating the world. Format 1 files (linear, world frame) still load.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..core.arrays import check_finite, check_shape
from ..core.dynamics import Array
from ..core.errors import ArtifactError, ConfigError, ShapeError
from ..core.files import atomic_write, shipped_model
from .dictionary import DictionarySpec
from .disturbance import DisturbanceMap
from .frame import WORLD, PoseFrame

FORMAT_V1 = "cert_mppi_ros.koopman_model/1"
FORMAT = "cert_mppi_ros.koopman_model/2"
_ARRAYS = ("A", "B", "E", "C", "Q", "R", "control_low", "control_high")
_TEXTS = ("dictionary", "disturbance", "metadata", "format")
_ARRAYS_V2 = ("F", "K")
_TEXTS_V2 = ("frame",)


def _fields(version: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    if version == FORMAT_V1:
        return _ARRAYS, _TEXTS
    return _ARRAYS + _ARRAYS_V2, _TEXTS + _TEXTS_V2


def _digest(arrays: dict[str, np.ndarray], texts: dict[str, str]) -> str:
    array_names, text_names = _fields(texts["format"])
    h = hashlib.sha256()
    for name in array_names:
        a = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(f"{name}|{a.shape}|".encode())
        h.update(a.tobytes())
    for name in text_names:
        h.update(f"{name}|".encode())
        h.update(texts[name].encode())
    return h.hexdigest()


def input_feature_dim(control_dim: int, disturbance_dim: int) -> int:
    """Length of :func:`input_features`: ``m + p + m p + m + m p``."""
    m, p = int(control_dim), int(disturbance_dim)
    return m + p + m * p + m + m * p


def input_features(control: Array, disturbance: Array) -> Array:
    """``q = [u, w, u (x) w, u^3, u (x) w^2]`` (B, m + p + 2 m p + m) of controls (B, m) and disturbances
    (B, p); numpy or torch (``(u (x) w)[i p + j] = u_i w_j``, powers elementwise).

    The third-order terms are what a saturation ``tanh(x) ~ x - x^3 / 3`` of an input, scaled by a
    disturbance (the tyres' ``mu g tanh(a_cmd / (mu g))``), needs to third order."""
    if isinstance(control, np.ndarray):
        b = len(control)
        cross = (control[:, :, None] * disturbance[:, None, :]).reshape(b, -1)
        cross2 = (control[:, :, None] * disturbance[:, None, :] ** 2).reshape(b, -1)
        return np.concatenate([control, disturbance, cross, control**3, cross2], 1)
    import torch

    cross = (control.unsqueeze(-1) * disturbance.unsqueeze(-2)).flatten(-2)
    cross2 = (control.unsqueeze(-1) * disturbance.unsqueeze(-2).square()).flatten(-2)
    return torch.cat([control, disturbance, cross, control**3, cross2], -1)


def coupling_features(features: Array, lifted: Array) -> Array:
    """``q (x) z`` (B, q N) of input features (B, q) and lifted states (B, N) (index ``k N + j = q_k z_j``)."""
    if isinstance(lifted, np.ndarray):
        return (features[:, :, None] * lifted[:, None, :]).reshape(len(lifted), -1)
    return (features.unsqueeze(-1) * lifted.unsqueeze(-2)).flatten(-2)


class KoopmanModel:
    """A lifted linear (or, in the pose frame, bilinear) model; see the module docstring.

    Parameters
    ----------
    A, B, E : (N, N), (N, m), (N, p) float arrays.
    dictionary : the lifting ``g`` (its size must be N).
    disturbance : the map ``(time, extrinsic) -> w`` (its dim must be p).
    dt : sample period [s].
    process_cov : (N, N) residual covariance ``Q`` (default: zeros).
    measurement_cov : (n, n) measurement covariance ``R`` [state units^2] (default: identity * 1e-4).
    control_low, control_high : (m,) limits (default: unbounded).
    metadata : JSON-serializable dict (benchmark, names, data hashes, metrics, ...).
    cross : (N, q - m - p) coefficients ``F`` of the higher input terms (bilinear models; default none).
    coupling : (N, q N) input-state matrices ``[K_1 ... K_q]``, q = :func:`input_feature_dim` (default: none,
        a linear model).
    frame : the frame the state is lifted in (default: the world).
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        E: np.ndarray,
        dictionary: DictionarySpec,
        disturbance: DisturbanceMap,
        dt: float,
        process_cov: np.ndarray | None = None,
        measurement_cov: np.ndarray | None = None,
        control_low: np.ndarray | None = None,
        control_high: np.ndarray | None = None,
        metadata: dict[str, Any] | None = None,
        cross: np.ndarray | None = None,
        coupling: np.ndarray | None = None,
        frame: PoseFrame = WORLD,
    ) -> None:
        A, B, E = (np.array(a, dtype=np.float64) for a in (A, B, E))
        n_lift = dictionary.size
        check_shape("KoopmanModel A", A, (n_lift, n_lift))
        m = B.shape[1] if B.ndim == 2 else -1
        check_shape("KoopmanModel B", B, (n_lift, m))
        check_shape("KoopmanModel E", E, (n_lift, disturbance.dim))
        for name, a in (("A", A), ("B", B), ("E", E)):
            check_finite(f"KoopmanModel {name}", a)
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"KoopmanModel: dt={dt!r} must be a finite number > 0")
        n = dictionary.state_dim
        p = disturbance.dim
        frame.check_state_dim(n)
        self.frame = frame
        self.feature_dim = input_feature_dim(m, p)  # q = [u, w, u (x) w, u^3, u (x) w^2]
        if (cross is None) != (coupling is None):
            raise ConfigError("KoopmanModel: give both cross (F) and coupling (K), or neither")
        if coupling is None:
            cross, coupling = np.zeros((n_lift, 0)), np.zeros((n_lift, 0))
        else:
            cross, coupling = np.array(cross, dtype=np.float64), np.array(coupling, dtype=np.float64)
            check_shape("KoopmanModel cross (F)", cross, (n_lift, self.feature_dim - m - p))
            check_shape("KoopmanModel coupling (K)", coupling, (n_lift, self.feature_dim * n_lift))
            check_finite("KoopmanModel cross (F)", cross)
            check_finite("KoopmanModel coupling (K)", coupling)
        self.F, self.K = cross, coupling
        self.A, self.B, self.E = A, B, E
        self.dictionary = dictionary
        self.disturbance_map = disturbance
        self.dt = float(dt)
        self.C = dictionary.map_back()
        self.Q = (
            np.zeros((n_lift, n_lift)) if process_cov is None else np.array(process_cov, dtype=np.float64)
        )
        self.R = 1e-4 * np.eye(n) if measurement_cov is None else np.array(measurement_cov, dtype=np.float64)
        check_shape("KoopmanModel process_cov", self.Q, (n_lift, n_lift))
        check_shape("KoopmanModel measurement_cov", self.R, (n, n))
        check_finite("KoopmanModel process_cov", self.Q)
        check_finite("KoopmanModel measurement_cov", self.R)
        low = np.full(m, -np.inf) if control_low is None else np.array(control_low, dtype=np.float64)
        high = np.full(m, np.inf) if control_high is None else np.array(control_high, dtype=np.float64)
        check_shape("KoopmanModel control_low", low, (m,))
        check_shape("KoopmanModel control_high", high, (m,))
        if np.any(low > high):
            raise ConfigError(
                f"KoopmanModel: control_low {low.tolist()} exceeds control_high {high.tolist()}"
            )
        self.control_low, self.control_high = low, high
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.state_dim = n
        self.control_dim = m
        self.extrinsic_dim = disturbance.extrinsic_dim
        self.disturbance_dim = disturbance.dim
        self.lifted_dim = n_lift
        # one step in regressor form: z+ = Theta r, r = [z, u, w, q[m+p:], q (x) z] (bilinear) or [z, u, w]
        self.theta = np.concatenate([A, B, E, self.F, self.K], 1)
        self._out = self.C @ self.theta  # rows of the map back: x+ = (C Theta) r
        if self.is_bilinear:  # the same rows, arranged for x+ = Oz z + Oq q + sum_k q_k (OK_k z)
            q = self.feature_dim
            self._out_z = self._out[:, :n_lift]
            self._out_q = self._out[:, n_lift : n_lift + q]  # [u, w, q[m+p:]] = q
            coupled = self._out[:, n_lift + q :].reshape(n, q, n_lift)  # [i, k, j]
            self._out_k = coupled.transpose(2, 1, 0).reshape(n_lift, q * n)  # z @ it -> (B, q, n)
        self._torch: dict[tuple[str, ...], tuple[Any, ...]] = {}
        self._reduction: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # ---------------------------------------------------------------------------------------- properties
    @property
    def benchmark(self) -> str | None:
        return self.metadata.get("benchmark")

    @property
    def is_bilinear(self) -> bool:
        """True when the model has input-state coupling ``K`` (then A alone is not the model)."""
        return self.K.shape[1] > 0

    def require_linear(self, purpose: str) -> None:
        """Raise ConfigError unless this is a linear world-frame model ``z+ = A z + B u + E w``, the only
        kind ``purpose`` (a lifted Kalman filter, the ISS LMI on (A, E)) is correct for."""
        if self.is_bilinear or self.frame.is_pose:
            raise ConfigError(
                f"{purpose} needs a linear Koopman model in world coordinates (z+ = A z + B u + E w); this one "
                f"is {'bilinear' if self.is_bilinear else 'linear'} in {self.frame.describe()}"
            )

    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    # ---------------------------------------------------------------------------------------- evaluation
    def lift(self, state: Array, anchor: Array | None = None) -> Array:
        """``z = g(x)``: (B, N) for (B, n); a pose-frame model lifts ``x`` in the frame of ``anchor``
        (default: each state's own pose, so only its speed is seen)."""
        if self.frame.is_pose:
            state = self.frame.origin(state) if anchor is None else self.frame.to_relative(state, anchor)
        return self.dictionary.lift(state)

    def project(self, lifted: Array) -> Array:
        """``x = C z``: (B, n) for (B, N) (only the first n lifted coordinates are read; a pose-frame model
        gives the state in its anchor's frame)."""
        n = self.state_dim
        scale = self.C[np.arange(n), np.arange(n)]
        if isinstance(lifted, np.ndarray):
            return lifted[:, :n] * scale
        return lifted[:, :n] * self._tensors(lifted)[4]

    def disturbance(self, time: Array | float, extrinsic: Array) -> Array:
        """``w`` (B, p) from extrinsic (B, k) at ``time`` [s]."""
        return self.disturbance_map(time, extrinsic)

    def clip_control(self, control: Array) -> Array:
        if isinstance(control, np.ndarray):
            return np.clip(control, self.control_low, self.control_high)
        t = self._tensors(control)
        return control.clamp(t[2], t[3])

    def regressors(self, lifted: Array, control: Array, disturbance: Array) -> Array:
        """``r = [z, u, w]`` or, bilinear, ``[z, u, w, q[m+p:], q (x) z]`` (controls as given, not clipped)."""
        if isinstance(lifted, np.ndarray):
            parts = [lifted, control, disturbance]
            if self.is_bilinear:
                q = input_features(control, disturbance)
                parts += [q[:, self.control_dim + self.disturbance_dim :], coupling_features(q, lifted)]
            return np.concatenate(parts, 1)
        import torch

        parts = [lifted, control, disturbance]
        if self.is_bilinear:
            q = input_features(control, disturbance)
            parts += [q[:, self.control_dim + self.disturbance_dim :], coupling_features(q, lifted)]
        return torch.cat(parts, -1)

    def predict_lifted(self, lifted: Array, control: Array, disturbance: Array) -> Array:
        """One step ``Theta r(z, clip(u), w)`` (B, N) in lifted coordinates (``A z + B u + E w`` when linear)."""
        r = self.regressors(lifted, self.clip_control(control), disturbance)
        if isinstance(r, np.ndarray):
            return r @ self.theta.T
        return r @ self._tensors(r)[5]

    def step(self, time: Array | float, state: Array, control: Array, extrinsic: Array, dt: float) -> Array:
        """``x+ = C Theta r(g(x), clip(u), w(time, xi))``: (B, n) for state (B, n), control (B, m),
        extrinsic (B, k); numpy or torch. A pose-frame model lifts in the frame of ``state`` and maps the
        step back to the world. ``dt`` must equal the model's sample period."""
        if abs(float(dt) - self.dt) > 1e-9 * self.dt:
            raise ConfigError(
                f"KoopmanModel.step: dt={dt!r} s, but the model was identified at dt={self.dt} s"
            )
        if getattr(control, "ndim", None) != 2 or control.shape[-1] != self.control_dim:
            raise ShapeError(
                f"KoopmanModel.step: control expected shape (*, {self.control_dim}), "
                f"got {tuple(getattr(control, 'shape', ()))}"
            )
        return self.step_disturbance(state, control, self.disturbance_map(time, extrinsic))

    def step_disturbance(self, state: Array, control: Array, disturbance: Array) -> Array:
        """:meth:`step` given the disturbance ``w`` (B, p) instead of (time, xi). A bilinear model never
        forms ``q (x) z``: ``x+ = Oz z + Oq q + sum_k q_k (OK_k z)`` (the rows of ``C Theta`` rearranged)."""
        z = self.lift(state)
        control = self.clip_control(control)
        if not self.is_bilinear:
            r = self.regressors(z, control, disturbance)
            nxt = r @ self._out.T if isinstance(r, np.ndarray) else r @ self._tensors(r)[0]
        else:
            q = input_features(control, disturbance)
            n = self.state_dim
            if isinstance(z, np.ndarray):
                coupled = (z @ self._out_k).reshape(len(z), -1, n)
                nxt = z @ self._out_z.T + q @ self._out_q.T + np.einsum("bk,bki->bi", q, coupled)
            elif self.frame.is_pose:  # torch, lifted at the state's own pose: the reduced regressors
                import torch

                keep, coupled, out = self._origin_tensors(z)
                zk = z.index_select(1, keep)
                nxt = torch.cat([zk, q, coupling_features(q, zk.index_select(1, coupled))], -1) @ out
            else:  # torch: the regressor form (torch.compile makes it 5x faster than the split one)
                r = self.regressors(z, control, disturbance)
                nxt = r @ self._tensors(r)[0]
        return self.frame.to_world(nxt, state) if self.frame.is_pose else nxt

    def origin_reduction(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The step's regressors at the state's own pose, without the ones that vanish or repeat there.

        Lifted at its own pose (:meth:`step`), a state has zero relative position and heading, so many
        observables are identically zero (monomials of the pose), some equal each other (those that differ
        only in pose factors) and some are constant (``q (x) c = c q`` joins the ``q`` columns). Returns
        ``keep`` (K,), the observables kept (the first of each group of equal ones, zero ones dropped),
        ``coupled`` (K2,), the positions in ``keep`` of the non-constant ones, and ``out``
        (n, K + q + q K2), the rows of ``C Theta`` summed accordingly, for the regressors
        ``[z[keep], q, q (x) z[keep][coupled]]`` (``q`` as :func:`input_features`). The groups are found by
        evaluating the lifting at seeded probe states and checked on fresh probes against the full regressor
        form (to 1e-10 relative); a lifting they do not describe raises ArtifactError."""
        if self._reduction is not None:
            return self._reduction
        if not (self.frame.is_pose and self.is_bilinear):
            raise ConfigError("origin_reduction is for a bilinear pose-frame model")
        n, big_n, q = self.state_dim, self.lifted_dim, self.feature_dim
        scale = np.asarray(self.dictionary.scale, dtype=np.float64)
        rng = np.random.default_rng(0)
        probes = self.lift(3.0 * scale * rng.standard_normal((256, n)))
        group = np.full(big_n, -1)
        keep: list[int] = []
        for j in np.flatnonzero(~np.all(probes == 0.0, axis=0)):
            same = [g for g, k in enumerate(keep) if np.array_equal(probes[:, k], probes[:, j])]
            group[j] = same[0] if same else len(keep)
            if not same:
                keep.append(int(j))
        constant = [bool(np.all(probes[:, k] == probes[0, k])) for k in keep]
        coupled = [g for g, c in enumerate(constant) if not c]
        size, size2 = len(keep), len(coupled)
        out = np.zeros((n, size + q + q * size2))
        couplings = self._out[:, big_n + q :].reshape(n, q, big_n)  # [i, k, j]: q_k z_j
        out[:, size : size + q] = self._out[:, big_n : big_n + q]
        for j in np.flatnonzero(group >= 0):
            g = int(group[j])
            out[:, g] += self._out[:, j]
            if constant[g]:
                out[:, size : size + q] += probes[0, j] * couplings[:, :, j]
            else:
                out[:, size + q + coupled.index(g) :: size2] += couplings[:, :, j]
        # checked against the full regressor form on fresh probes
        states = 3.0 * scale * rng.standard_normal((256, n))
        low = np.where(np.isfinite(self.control_low), self.control_low, -3.0)
        high = np.where(np.isfinite(self.control_high), self.control_high, 3.0)
        controls = rng.uniform(low, high, (256, self.control_dim))
        disturbances = rng.standard_normal((256, self.disturbance_dim))
        z = self.lift(states)
        full = self.regressors(z, controls, disturbances) @ self._out.T
        features = input_features(controls, disturbances)
        zk = z[:, keep]
        reduced = np.concatenate([zk, features, coupling_features(features, zk[:, coupled])], 1) @ out.T
        if not np.allclose(reduced, full, rtol=1e-10, atol=1e-10 * float(np.abs(full).max())):
            raise ArtifactError(
                "KoopmanModel: the lifting at a state's own pose is not described by its probes (reduced step "
                f"differs by {float(np.abs(reduced - full).max()):.3g})"
            )
        self._reduction = (np.asarray(keep), np.asarray(coupled, dtype=int), out)
        return self._reduction

    def _origin_tensors(self, like: Any) -> tuple[Any, Any, Any]:
        """:meth:`origin_reduction` as tensors of ``like``'s dtype and device: (keep, coupled, out.T)."""
        key = ("origin", str(like.dtype), str(like.device))
        cached = self._torch.get(key)
        if cached is None:
            import torch

            keep, coupled, out = self.origin_reduction()
            cached = (
                torch.as_tensor(keep, dtype=torch.long, device=like.device),
                torch.as_tensor(coupled, dtype=torch.long, device=like.device),
                torch.as_tensor(np.ascontiguousarray(out.T), dtype=like.dtype, device=like.device),
            )
            self._torch[key] = cached
        return cached

    def predict(self, x0: np.ndarray, controls: np.ndarray, xi: np.ndarray, time0: float = 0.0) -> np.ndarray:
        """Open-loop prediction by the lifted recursion (lift once, never re-lift), numpy float64.

        Parameters
        ----------
        x0 : (B, n) initial states in the plant's coordinates (a pose-frame model anchors at each).
        controls : (B, T, m) controls, held for one sample period each (clipped to the limits).
        xi : (B, T, k) extrinsic inputs (bicycle: friction coefficient, wind [m/s]).
        time0 : time of ``x0`` [s] (the Duffing forcing's phase; the bicycle ignores it).

        Returns
        -------
        (B, T+1, n) states, ``[:, 0] = x0``.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        controls = np.asarray(controls, dtype=np.float64)
        xi = np.asarray(xi, dtype=np.float64)
        if x0.ndim != 2 or x0.shape[1] != self.state_dim:
            raise ShapeError(f"KoopmanModel.predict: x0 expected shape (B, {self.state_dim}), got {x0.shape}")
        batch = len(x0)
        if controls.ndim != 3 or controls.shape[0] != batch or controls.shape[2] != self.control_dim:
            raise ShapeError(
                f"KoopmanModel.predict: controls expected shape ({batch}, T, {self.control_dim}), "
                f"got {controls.shape}"
            )
        horizon = controls.shape[1]
        if xi.shape != (batch, horizon, self.extrinsic_dim):
            raise ShapeError(
                f"KoopmanModel.predict: xi expected shape ({batch}, {horizon}, {self.extrinsic_dim}), "
                f"got {xi.shape}"
            )
        for name, a in (("x0", x0), ("controls", controls), ("xi", xi)):
            check_finite(f"KoopmanModel.predict {name}", a)
        out = np.empty((batch, horizon + 1, self.state_dim))
        out[:, 0] = x0
        z = self.lift(x0)
        for k in range(horizon):
            w = self.disturbance_map(np.full(batch, time0 + k * self.dt), xi[:, k])
            z = self.predict_lifted(z, controls[:, k], w)
            x = self.project(z)
            out[:, k + 1] = self.frame.to_world(x, x0) if self.frame.is_pose else x
        return out

    def _tensors(self, like: Any) -> tuple[Any, ...]:
        key = (str(like.dtype), str(like.device))
        cached = self._torch.get(key)
        if cached is None:
            import torch

            def tt(a: np.ndarray) -> Any:
                return torch.as_tensor(np.ascontiguousarray(a), dtype=like.dtype, device=like.device)

            scale = self.C[np.arange(self.state_dim), np.arange(self.state_dim)]
            cached = (
                tt(self._out.T),  # 0: (d, n), d = regressor dim
                None,
                tt(self.control_low),  # 2
                tt(self.control_high),  # 3
                tt(scale),  # 4
                tt(self.theta.T),  # 5: (d, N)
            )
            if self.is_bilinear:
                cached += (tt(self._out_z.T), tt(self._out_k), tt(self._out_q.T))  # 6: (N, n), 7, 8: (q, n)
            self._torch[key] = cached
        return cached

    # ---------------------------------------------------------------------------------------- I/O
    def _payload(self) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        arrays = {
            "A": self.A,
            "B": self.B,
            "E": self.E,
            "C": self.C,
            "Q": self.Q,
            "R": self.R,
            "control_low": self.control_low,
            "control_high": self.control_high,
            "F": self.F,
            "K": self.K,
        }
        meta = dict(self.metadata)
        meta.setdefault("dt", self.dt)
        meta["dt"] = self.dt
        texts = {
            "dictionary": self.dictionary.to_json(),
            "disturbance": json.dumps(self.disturbance_map.to_dict(), sort_keys=True),
            "metadata": json.dumps(meta, sort_keys=True, default=_json_default),
            "format": FORMAT,
            "frame": self.frame.to_json(),
        }
        return arrays, texts

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` atomically (temporary file, then rename). Returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ConfigError(f"KoopmanModel.save: {str(path)!r} must end in .npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays, texts = self._payload()
        payload: dict[str, np.ndarray] = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
        payload.update({k: np.array(v) for k, v in texts.items()})
        payload["digest"] = np.array(_digest(arrays, texts))
        # numpy's stub lets mypy match **payload against savez's allow_pickle: bool (no key is named so)
        return atomic_write(path, lambda handle: np.savez(handle, **payload), binary=True)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path) -> KoopmanModel:
        """Read a model written by :meth:`save` (format 2, or a linear world-frame format 1 file).

        Raises
        ------
        ArtifactError
            if the file is missing, not an npz, lacks a field, has a wrong format tag, fails its digest
            (modified), or holds inconsistent shapes / non-finite values.
        """
        path = Path(path)
        if not path.is_file():
            raise ArtifactError(f"Koopman model {str(path)!r} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                if "format" not in data.files:
                    raise ArtifactError(f"{path}: not a Koopman model, missing field 'format'")
                version = str(data["format"][()])
                if version not in (FORMAT, FORMAT_V1):
                    raise ArtifactError(f"{path}: format={version!r}, expected {FORMAT!r} (or {FORMAT_V1!r})")
                array_names, text_names = _fields(version)
                missing = [k for k in (*array_names, *text_names, "digest") if k not in data.files]
                if missing:
                    raise ArtifactError(f"{path}: not a Koopman model, missing fields {missing}")
                arrays = {k: np.array(data[k], dtype=np.float64) for k in array_names}
                texts = {k: str(data[k][()]) for k in text_names}
                digest = str(data["digest"][()])
        except ArtifactError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise ArtifactError(f"{path}: unreadable Koopman model ({type(exc).__name__}: {exc})") from None
        if _digest(arrays, texts) != digest:
            raise ArtifactError(
                f"{path}: content digest does not match (the file was modified or is corrupt)"
            )
        try:
            dictionary = DictionarySpec.from_json(texts["dictionary"])
            disturbance = DisturbanceMap.from_dict(json.loads(texts["disturbance"]))
            metadata = json.loads(texts["metadata"])
            frame = PoseFrame.from_json(texts["frame"]) if "frame" in texts else WORLD
            bilinear = "K" in arrays and arrays["K"].shape[1] > 0
            model = cls(
                arrays["A"],
                arrays["B"],
                arrays["E"],
                dictionary,
                disturbance,
                dt=float(metadata["dt"]),
                process_cov=arrays["Q"],
                measurement_cov=arrays["R"],
                control_low=arrays["control_low"],
                control_high=arrays["control_high"],
                metadata=metadata,
                cross=arrays["F"] if bilinear else None,
                coupling=arrays["K"] if bilinear else None,
                frame=frame,
            )
        except (ConfigError, ShapeError, ValueError, KeyError, TypeError) as exc:
            raise ArtifactError(f"{path}: inconsistent Koopman model ({exc})") from None
        if not np.array_equal(model.C, arrays["C"]):
            raise ArtifactError(f"{path}: stored map back C disagrees with the dictionary's scale")
        return model


SHIPPED_ESTIMATOR_MODELS = {"bicycle": "koopman_bicycle_pose.npz", "duffing": "koopman_duffing.npz"}


def shipped_estimator_model(benchmark: str) -> Path:
    """The shipped Koopman model the estimator filters with and the monitor certifies, by default:
    bicycle ``koopman_bicycle_pose.npz`` (pose frame, bilinear: friction and wind in the prediction, the
    state EKF), Duffing ``koopman_duffing.npz`` (world frame, the lifted Kalman filter)."""
    if benchmark not in SHIPPED_ESTIMATOR_MODELS:
        raise ConfigError(
            f"benchmark={benchmark!r} is unknown; expected one of {sorted(SHIPPED_ESTIMATOR_MODELS)}"
        )
    return shipped_model(SHIPPED_ESTIMATOR_MODELS[benchmark])


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")
