r"""A Kalman filter in lifted coordinates, its error dynamics, and the residual bound the monitor checks.

Model (scaled lifted coordinates of :class:`~cert_mppi_ros.koopman.model.KoopmanModel`)::

    z_{k+1} = A z_k + B u_k + E w_k + r_k        r: the model's one-step residual (process noise, cov Q)
    y_k     = C_y z_k + v_k                       y: the measured state divided by the dictionary scale,
                                                  C_y = [I_n 0]; v: measurement noise (cov R_s)

The filter predicts with (u, w) and updates with a noisy measurement of the full state (bicycle: position,
heading, speed; Duffing: q, q_dot). Its state estimate is ``x_hat = C z_hat`` with covariance
``C Sigma C^T`` (n x n, state units). With the steady-state gain ``K`` (default) the estimation error
``e = z - z_hat`` obeys exactly

.. math:: e_{k+1} = (I - K C_y) A\, e_k + [\,I - K C_y,\ -K\,] \begin{bmatrix} r_k \\ v_{k+1} \end{bmatrix}

a linear system to which the ISS LMI of eq. (7) applies (``subject='estimator'`` certificates): its gain
``gamma_e`` bounds ``sum ||e||^2 <= gamma_e^2 sum ||d||^2 + e_0^T P e_0`` for ``d = [r; v]``.

**Residual bound.** The one-step prediction residual (innovation) is
``nu_{k+1} = y_{k+1} - C_y z_hat^-_{k+1} = C_y A e_k + C_y r_k + v_{k+1}``. Minkowski's inequality on a
window of T steps and the dissipation inequality above give

.. math:: \mathrm{RMS}_T(\nu) \le (\gamma_e \|C_y A\|_2 + \|[C_y\ I]\|_2)\, \mathrm{RMS}_T(d)
          + \|C_y A\|_2 \sqrt{e_{k_0}^T P e_{k_0} / T}.

So if the measured innovation RMS exceeds this bound evaluated at the certified residual level ``d_bar``
(the RMS of ``||d||`` on held-out data, stored in the certificate), the data have left the regime the
certificate describes: the model residual or the noise is larger than certified. ``e_{k0}^T P e_{k0}`` is
not observable; :func:`innovation_bound` uses its expectation ``tr(P Sigma)`` under the filter's covariance.
The bound is a worst-case (l2-gain) bound and so conservative: at nominal conditions the innovation RMS is
typically a small fraction of it (docs/koopman.md gives the measured ratio).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ..core.arrays import check_finite, check_shape
from ..core.errors import ConfigError
from .model import KoopmanModel


def measurement_matrix(model: KoopmanModel) -> np.ndarray:
    """``C_y = [I_n 0]`` (n, N): the scaled state is the first n lifted coordinates."""
    c = np.zeros((model.state_dim, model.lifted_dim))
    c[np.arange(model.state_dim), np.arange(model.state_dim)] = 1.0
    return c


def scaled_measurement_cov(model: KoopmanModel, measurement_cov: np.ndarray | None = None) -> np.ndarray:
    """``R_s = D^-1 R D^-1`` with ``D = diag(scale)``; ``R`` defaults to the model's (state units^2)."""
    r = model.R if measurement_cov is None else np.asarray(measurement_cov, dtype=np.float64)
    check_shape("measurement_cov", r, (model.state_dim, model.state_dim))
    inv = 1.0 / np.asarray(model.dictionary.scale)
    return r * inv[:, None] * inv[None, :]


@dataclass(frozen=True)
class SteadyStateFilter:
    """Steady-state Kalman quantities: gain K (N, n), prior and posterior covariances (N, N)."""

    gain: np.ndarray
    prior_cov: np.ndarray
    posterior_cov: np.ndarray


def steady_state_filter(
    A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, process_floor: float = 1e-9
) -> SteadyStateFilter:
    """Solve the filter DARE ``S = A S A^T - A S C^T (C S C^T + R)^-1 C S A^T + Q_f`` for the prior
    covariance S and return ``K = S C^T (C S C^T + R)^-1``. ``Q_f = Q + process_floor * tr(Q)/N * I`` keeps
    (A, Q_f^1/2) stabilizable (an explicit, documented floor).

    Raises ConfigError when the DARE has no stabilizing solution ((A, C) not detectable).
    """
    n = A.shape[0]
    qf = 0.5 * (Q + Q.T) + process_floor * max(np.trace(Q) / n, 1e-300) * np.eye(n)
    try:
        s = sla.solve_discrete_are(A.T, C.T, qf, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(
            f"steady-state Kalman filter: the DARE has no stabilizing solution ({exc})"
        ) from None
    s = 0.5 * (s + s.T)
    gain = s @ C.T @ np.linalg.inv(C @ s @ C.T + R)
    ikc = np.eye(n) - gain @ C
    post = ikc @ s @ ikc.T + gain @ R @ gain.T
    return SteadyStateFilter(gain, s, 0.5 * (post + post.T))


def error_system(A: np.ndarray, C: np.ndarray, gain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A_e, E_e) = ((I - K C) A, [I - K C, -K])`` of the estimation error (module docstring)."""
    ikc = np.eye(A.shape[0]) - gain @ C
    return ikc @ A, np.concatenate([ikc, -gain], 1)


@dataclass(frozen=True)
class ResidualBound:
    r"""``bound(T) = (gamma ||C A|| + ||[C I]||) d_bar + ||C A|| sqrt(trace_p_sigma / T)`` (scaled units)."""

    gamma: float
    ca_norm: float
    direct_norm: float
    disturbance_rms: float
    trace_p_sigma: float

    def bound(self, window: int) -> float:
        """Bound on the RMS of ``||nu||`` over ``window`` consecutive updates."""
        if int(window) < 1:
            raise ConfigError(f"window={window!r} must be an integer >= 1")
        steady = (self.gamma * self.ca_norm + self.direct_norm) * self.disturbance_rms
        return float(steady + self.ca_norm * np.sqrt(max(self.trace_p_sigma, 0.0) / int(window)))


def innovation_bound(
    gamma: float,
    A: np.ndarray,
    C: np.ndarray,
    disturbance_rms: float,
    P: np.ndarray,
    posterior_cov: np.ndarray,
) -> ResidualBound:
    """The :class:`ResidualBound` of the module docstring for an estimator certificate ``(P, gamma)``."""
    if not (np.isfinite(gamma) and gamma > 0):
        raise ConfigError(f"gamma={gamma!r} must be a finite number > 0 (a feasible estimator certificate)")
    ca = float(np.linalg.norm(C @ A, 2))
    direct = float(np.linalg.norm(np.concatenate([C, np.eye(C.shape[0])], 1), 2))
    return ResidualBound(float(gamma), ca, direct, float(disturbance_rms), float(np.trace(P @ posterior_cov)))


@dataclass(frozen=True)
class Estimate:
    """Filter output: ``state`` (n,) and ``covariance`` (n, n) in state units, the innovation (n,) in state
    units (angles wrapped to (-pi, pi]), and ``residual_norm`` = ||innovation / scale||, the quantity the
    :class:`ResidualBound` is about. ``innovation``/``residual_norm`` are NaN before the first update."""

    state: np.ndarray
    covariance: np.ndarray
    innovation: np.ndarray
    residual_norm: float


class LiftedKalmanFilter:
    """Kalman filter on the lifted linear model (module docstring).

    Parameters
    ----------
    model : the Koopman model.
    process_cov : (N, N) Q in scaled lifted units (default ``model.Q``, the training residual covariance).
    measurement_cov : (n, n) R in state units^2 (default ``model.R``).
    steady_state : use the constant steady-state gain (the system an 'estimator' certificate is about);
        False runs the time-varying filter, which converges to it.
    process_floor : relative floor added to Q (see :func:`steady_state_filter`).
    """

    def __init__(
        self,
        model: KoopmanModel,
        process_cov: np.ndarray | None = None,
        measurement_cov: np.ndarray | None = None,
        steady_state: bool = True,
        process_floor: float = 1e-9,
    ) -> None:
        self.model = model
        n_lift, n = model.lifted_dim, model.state_dim
        q = model.Q if process_cov is None else np.asarray(process_cov, dtype=np.float64)
        check_shape("process_cov", q, (n_lift, n_lift))
        check_finite("process_cov", q)
        self.C = measurement_matrix(model)
        self.R = scaled_measurement_cov(model, measurement_cov)
        check_finite("measurement_cov", self.R)
        if np.linalg.eigvalsh(0.5 * (self.R + self.R.T))[0] <= 0:
            raise ConfigError("measurement_cov must be positive definite")
        self.Q = 0.5 * (q + q.T) + process_floor * max(np.trace(q) / n_lift, 1e-300) * np.eye(n_lift)
        self.steady = steady_state_filter(model.A, self.C, q, self.R, process_floor)
        self.steady_state = bool(steady_state)
        self._scale = np.asarray(model.dictionary.scale)
        self._angles = np.asarray(model.dictionary.angles, dtype=int)
        self._z = np.zeros(n_lift)
        self._cov = self.steady.posterior_cov.copy()
        self._innovation = np.full(n, np.nan)
        self._residual = float("nan")

    def reset(self, state: np.ndarray, covariance: np.ndarray | None = None) -> Estimate:
        """Start from ``state`` (n,) [state units]; ``covariance`` (N, N) lifted (default: steady posterior)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        check_shape("state", state, (self.model.state_dim,))
        check_finite("state", state)
        self._z = self.model.lift(state[None])[0]
        if covariance is None:
            self._cov = self.steady.posterior_cov.copy()
        else:
            cov = np.asarray(covariance, dtype=np.float64)
            check_shape("covariance", cov, (self.model.lifted_dim, self.model.lifted_dim))
            check_finite("covariance", cov)
            self._cov = 0.5 * (cov + cov.T)
        self._innovation = np.full(self.model.state_dim, np.nan)
        self._residual = float("nan")
        return self.estimate()

    def predict(self, control: np.ndarray, disturbance: np.ndarray) -> Estimate:
        """Time update with control u (m,) and disturbance w (p,) (see ``model.disturbance``)."""
        u = np.asarray(control, dtype=np.float64).reshape(-1)
        w = np.asarray(disturbance, dtype=np.float64).reshape(-1)
        check_shape("control", u, (self.model.control_dim,))
        check_shape("disturbance", w, (self.model.disturbance_dim,))
        check_finite("control", u)
        check_finite("disturbance", w)
        self._z = self.model.predict_lifted(self._z[None], u[None], w[None])[0]
        if self.steady_state:
            self._cov = self.steady.prior_cov.copy()
        else:
            a = self.model.A
            self._cov = a @ self._cov @ a.T + self.Q
        return self.estimate()

    def update(self, measurement: np.ndarray) -> Estimate:
        """Measurement update with the measured state (n,) [state units]; returns the estimate, whose
        ``innovation``/``residual_norm`` are this step's one-step prediction residual."""
        y = np.asarray(measurement, dtype=np.float64).reshape(-1)
        check_shape("measurement", y, (self.model.state_dim,))
        check_finite("measurement", y)
        predicted = self._z[: self.model.state_dim] * self._scale
        innov = y - predicted
        if len(self._angles):
            innov[self._angles] = (innov[self._angles] + np.pi) % (2 * np.pi) - np.pi
        nu = innov / self._scale
        if self.steady_state:
            gain = self.steady.gain
            self._cov = self.steady.posterior_cov.copy()
        else:
            s = self.C @ self._cov @ self.C.T + self.R
            gain = np.linalg.solve(s, self.C @ self._cov).T
            ikc = np.eye(self.model.lifted_dim) - gain @ self.C
            cov = ikc @ self._cov @ ikc.T + gain @ self.R @ gain.T
            self._cov = 0.5 * (cov + cov.T)
        self._z = self._z + gain @ nu
        self._innovation = innov
        self._residual = float(np.linalg.norm(nu))
        return self.estimate()

    def estimate(self) -> Estimate:
        state = self._z[: self.model.state_dim] * self._scale
        n = self.model.state_dim
        cov = self._cov[:n, :n] * self._scale[:, None] * self._scale[None, :]
        return Estimate(state, cov, self._innovation.copy(), self._residual)

    @property
    def lifted_state(self) -> np.ndarray:
        return self._z.copy()

    @property
    def lifted_covariance(self) -> np.ndarray:
        return self._cov.copy()
