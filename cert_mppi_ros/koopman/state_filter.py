r"""Extended Kalman filter on the plant state with a pose-frame (bilinear) Koopman model.

The lifted Kalman filter (:mod:`cert_mppi_ros.koopman.estimator`) needs ``z+ = A z + B u + E w`` with a
constant A in world coordinates. A pose-frame model is not that: it is lifted in the frame of the current
pose, and its bilinear terms make the step depend on the inputs. This filter keeps the state ``x`` (n,)
[state units] and its covariance, and uses the model's one-step map exactly as MPPI does,

    x+ = f(x, u, w) = model step from x (lifted at its own pose, mapped back to the world),

with the Jacobian ``F = df/dx`` by central differences (one batched call of 2n + 1 states), so friction and
wind enter the prediction through the model (``w``) and the filter is invariant to translating and rotating
the world (the model is). The measurement is the state, ``y = x + v``, ``v ~ N(0, R)`` (heading innovations
wrapped to (-pi, pi]).

Process noise: the model's training residual covariance projected on the state,
``Q_x = c diag(s) Q[:n, :n] diag(s)`` (positions in the anchor frame), rotated into the world by the current
heading; ``c`` is calibrated at training so that the filter's mean NIS on held-out data is its consistent
value n (the one-step training residual alone under-states the error of stepping from an estimate: with
``c = 1`` the shipped model's mean NIS is 4.6 for n = 4 and the estimates are worse).

It has the interface of :class:`~cert_mppi_ros.koopman.estimator.LiftedKalmanFilter` (``reset``,
``predict(control, disturbance)``, ``update(measurement, gate)``, ``estimate``), so
:class:`~cert_mppi_ros.koopman.online.OnlineEstimator` and the estimator node drive either.
"""

from __future__ import annotations

import numpy as np

from ..core.arrays import check_finite, check_shape
from ..core.errors import ConfigError
from .estimator import Estimate
from .model import KoopmanModel

JACOBIAN_STEP = 1e-6  # relative central-difference step (times max(1, |x_i|))


PROCESS_SCALE_KEY = "state_filter_process_noise_scale"


def state_process_cov(model: KoopmanModel) -> np.ndarray:
    """``Q_x = c diag(s) Q[:n, :n] diag(s)`` (n, n) [state units^2], in the model's (anchor) frame, with
    ``c`` the model's calibrated ``metadata['state_filter_process_noise_scale']`` (1 when absent; chosen at
    training for a consistent NIS on held-out data, :func:`~cert_mppi_ros.certify.state_filter.calibrate_process_noise`)."""
    n = model.state_dim
    scale = np.asarray(model.dictionary.scale)
    factor = float(model.metadata.get(PROCESS_SCALE_KEY, 1.0))
    if not (np.isfinite(factor) and factor > 0):
        raise ConfigError(f"model metadata {PROCESS_SCALE_KEY}={factor!r} must be a finite number > 0")
    q = factor * model.Q[:n, :n] * scale[:, None] * scale[None, :]
    return 0.5 * (q + q.T)


class StateKalmanFilter:
    """EKF on the state with a Koopman model's one-step map (module docstring).

    Parameters
    ----------
    model : a Koopman model (any frame; built for the pose-frame bilinear ones).
    process_cov : (n, n) Q in the anchor frame [state units^2] (default :func:`state_process_cov`).
    measurement_cov : (n, n) R [state units^2] (default ``model.R``).
    process_floor : relative floor added to Q's diagonal (keeps P positive definite).
    """

    def __init__(
        self,
        model: KoopmanModel,
        process_cov: np.ndarray | None = None,
        measurement_cov: np.ndarray | None = None,
        process_floor: float = 1e-9,
    ) -> None:
        self.model = model
        n = model.state_dim
        q = state_process_cov(model) if process_cov is None else np.asarray(process_cov, dtype=np.float64)
        r = model.R if measurement_cov is None else np.asarray(measurement_cov, dtype=np.float64)
        check_shape("process_cov", q, (n, n))
        check_shape("measurement_cov", r, (n, n))
        check_finite("process_cov", q)
        check_finite("measurement_cov", r)
        try:
            definite = np.min(np.linalg.eigvalsh(0.5 * (r + r.T))) > 0
        except np.linalg.LinAlgError:  # e.g. entries near the float range: not a usable covariance
            definite = False
        if not definite:
            raise ConfigError(f"measurement_cov must be positive definite, got {r.tolist()}")
        self.Q = 0.5 * (q + q.T) + process_floor * max(np.trace(q) / n, 1e-300) * np.eye(n)
        self.R = 0.5 * (r + r.T)
        self.measurement = "state"
        self._scale = np.asarray(model.dictionary.scale)
        self._angles = np.asarray(model.dictionary.angles, dtype=int)
        self._x = np.zeros(n)
        self._cov = self.R.copy()
        self._clear()

    def _clear(self) -> None:
        n = self.model.state_dim
        self._innovation = np.full(n, np.nan)
        self._residual = float("nan")
        self._nis = float("nan")
        self._rejected = False

    def reset(self, state: np.ndarray, covariance: np.ndarray | None = None) -> Estimate:
        """Start from ``state`` (n,); ``covariance`` (n, n) (default: R, the measurement's)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        n = self.model.state_dim
        check_shape("state", state, (n,))
        check_finite("state", state)
        self._x = state.copy()
        cov = self.R if covariance is None else np.asarray(covariance, dtype=np.float64)
        check_shape("covariance", cov, (n, n))
        check_finite("covariance", cov)
        self._cov = 0.5 * (cov + cov.T)
        self._clear()
        return self.estimate()

    def _rotated_q(self) -> np.ndarray:
        frame = self.model.frame
        if not frame.is_pose:
            return self.Q
        psi = self._x[frame.heading]
        t = np.eye(self.model.state_dim)
        c, s = np.cos(psi), np.sin(psi)
        t[np.ix_([frame.x, frame.y], [frame.x, frame.y])] = [[c, -s], [s, c]]
        return t @ self.Q @ t.T

    def predict(self, control: np.ndarray, disturbance: np.ndarray) -> Estimate:
        """Time update with control u (m,) and disturbance w (p,) (``model.disturbance(t, xi)``)."""
        model = self.model
        u = np.asarray(control, dtype=np.float64).reshape(-1)
        w = np.asarray(disturbance, dtype=np.float64).reshape(-1)
        check_shape("control", u, (model.control_dim,))
        check_shape("disturbance", w, (model.disturbance_dim,))
        check_finite("control", u)
        check_finite("disturbance", w)
        n = model.state_dim
        h = JACOBIAN_STEP * np.maximum(1.0, np.abs(self._x))
        points = np.concatenate([self._x[None], self._x + np.diag(h), self._x - np.diag(h)])
        out = model.step_disturbance(points, np.tile(u, (len(points), 1)), np.tile(w, (len(points), 1)))
        jac = (out[1 : n + 1] - out[n + 1 :]).T / (2.0 * h[None, :])
        q = self._rotated_q()
        self._x = out[0]
        cov = jac @ self._cov @ jac.T + q
        self._cov = 0.5 * (cov + cov.T)
        return self.estimate()

    def innovation_cov(self) -> np.ndarray:
        """``S = P + R`` (n, n) [state units^2] for the current (prior) covariance."""
        s_cov = self._cov + self.R
        return 0.5 * (s_cov + s_cov.T)

    def update(self, measurement: np.ndarray, gate: float | None = None) -> Estimate:
        """Measurement update with y (n,) [state units]; ``gate``: reject when the NIS exceeds it. A diverged
        prediction (non-finite) rejects every measurement (NIS inf) rather than raising."""
        y = np.asarray(measurement, dtype=np.float64).reshape(-1)
        n = self.model.state_dim
        check_shape("measurement", y, (n,))
        check_finite("measurement", y)
        nu = y - self._x
        if len(self._angles):
            nu[self._angles] = (nu[self._angles] + np.pi) % (2 * np.pi) - np.pi
        s_cov = self.innovation_cov()
        usable = bool(np.isfinite(s_cov).all() and np.isfinite(nu).all())
        try:
            nis = float(nu @ np.linalg.solve(s_cov, nu)) if usable else float("inf")
        except np.linalg.LinAlgError:
            nis, usable = float("inf"), False
        self._nis = nis if np.isfinite(nis) else float("inf")
        self._innovation = nu.copy()
        self._residual = float(np.linalg.norm(nu / self._scale))
        # a diverged prediction (non-finite state or covariance) cannot absorb a measurement: rejected
        self._rejected = not usable or (gate is not None and not self._nis <= float(gate))
        if not self._rejected:
            try:
                gain = np.linalg.solve(s_cov, self._cov).T
            except np.linalg.LinAlgError:  # a singular innovation covariance cannot absorb it either
                self._rejected = True
        if self._rejected:
            return self.estimate()
        ikc = np.eye(n) - gain
        cov = ikc @ self._cov @ ikc.T + gain @ self.R @ gain.T
        self._cov = 0.5 * (cov + cov.T)
        self._x = self._x + gain @ nu
        return self.estimate()

    def estimate(self) -> Estimate:
        return Estimate(
            self._x.copy(),
            self._cov.copy(),
            self._innovation.copy(),
            self._residual,
            self._nis,
            self._rejected,
        )
