r"""A Kalman filter in lifted coordinates, its error dynamics, and the residual bound the monitor checks.

Model (scaled lifted coordinates of :class:`~cert_mppi_ros.koopman.model.KoopmanModel`)::

    z_{k+1} = A z_k + B u_k + E w_k + r_k      z_k = g(x_k); r: the model's one-step residual (cov Q)
    m_k     = C z_k + v_k                      the filter's measurement, built from the noisy state y_k

Two measurements (``measurement=``):

``'lifted'`` (default)
    ``m = g(y)``: the measured state is lifted through the dictionary, so every observable is measured
    and ``C = I_N``. The noise ``v = g(y) - g(x)`` is exact (no linearization enters the error dynamics);
    its covariance, which only the gain design needs, is propagated through the Jacobian of g,
    ``R_L = mean_x J(x) R J(x)^T`` over reference states ``x`` drawn from the model's training
    distribution (:func:`reference_states`).
``'state'``
    ``m = y / scale``: only the physical state is measured, ``C = [I_n 0]``, ``v`` = the scaled state
    noise (cov ``R_s``). The higher observables are then nearly unobservable and the error dynamics slow
    (docs/koopman.md compares the two).

The filter predicts with (u, w) and updates with m. Its state estimate is ``x_hat = [diag(scale) 0] z_hat``
with covariance ``(scale scale^T) * Sigma[:n, :n]`` (n x n, state units). With the steady-state gain ``K``
(default), the innovation ``nu_{k+1} = m_{k+1} - C (A z_hat_k + B u_k + E w_k) = C A e_k + C r_k + v_{k+1}``
and the estimation error ``e = z - z_hat`` obey exactly

.. math:: e_{k+1} = (I - K C) A\, e_k + [\,I - K C,\ -K\,] \begin{bmatrix} r_k \\ v_{k+1} \end{bmatrix},

a linear system to which the ISS LMI of eq. (7) applies (``subject='estimator'`` certificates): its gain
``gamma_e`` bounds ``sum ||e||^2 <= gamma_e^2 sum ||d||^2 + e_0^T P e_0`` for ``d = [r; v]``. The
equation holds for any K; the Kalman choice only decides how fast (I - K C) A is.

**Residual bound.** Minkowski's inequality on ``nu = C A e + [C I] d`` over a window of T updates and the
dissipation inequality above give

.. math:: \mathrm{RMS}_T(\nu) \le (\gamma_e \|C A\|_2 + \|[C\ I]\|_2)\, \mathrm{RMS}_T(d)
          + \|C A\|_2 \sqrt{e_{k_0}^T P e_{k_0} / T}.

So if the measured innovation RMS exceeds this bound evaluated at the certified residual level ``d_bar``
(stored in the certificate), the model residual or the noise is larger than certified: the data have left
the regime the certificate describes. ``e_{k0}^T P e_{k0}`` is not observable; :func:`innovation_bound`
uses its expectation ``tr(P Sigma)`` under the filter's covariance. The bound is a worst-case (l2-gain)
bound and so conservative (docs/koopman.md gives the measured ratio).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.linalg as sla

from ..core.arrays import check_finite, check_shape
from ..core.errors import ConfigError
from .model import KoopmanModel

MEASUREMENTS = ("lifted", "state")
REFERENCE_SHARD = 1 << 20  # shard index of the reference trajectories: no dataset has that many shards
REFERENCE_TRAJECTORIES = 128
REFERENCE_STRIDE = 5  # keep every 5th state of each reference trajectory
JACOBIAN_STEP = 1e-5  # central-difference step, in units of each state's scale


def check_measurement(measurement: str) -> str:
    if measurement not in MEASUREMENTS:
        raise ConfigError(f"measurement={measurement!r} is unknown; expected one of {MEASUREMENTS}")
    return measurement


def measurement_matrix(model: KoopmanModel, measurement: str = "lifted") -> np.ndarray:
    """``C``: ``I_N`` (N, N) for 'lifted', ``[I_n 0]`` (n, N) for 'state' (the first n observables are
    the scaled state)."""
    if check_measurement(measurement) == "lifted":
        return np.eye(model.lifted_dim)
    c = np.zeros((model.state_dim, model.lifted_dim))
    c[np.arange(model.state_dim), np.arange(model.state_dim)] = 1.0
    return c


def scaled_measurement_cov(model: KoopmanModel, measurement_cov: np.ndarray | None = None) -> np.ndarray:
    """``R_s = D^-1 R D^-1`` with ``D = diag(scale)``; ``R`` defaults to the model's (state units^2)."""
    r = model.R if measurement_cov is None else np.asarray(measurement_cov, dtype=np.float64)
    check_shape("measurement_cov", r, (model.state_dim, model.state_dim))
    check_finite("measurement_cov", r)
    inv = 1.0 / np.asarray(model.dictionary.scale)
    return r * inv[:, None] * inv[None, :]


def _has_constant_jacobian(model: KoopmanModel) -> bool:
    """Only degree-1 monomials of the scaled states (no cos/sin, no RBF): ``g`` is linear."""
    spec, n = model.dictionary, model.state_dim
    return not spec.rbf_centers and all(sum(row) == 1 and not any(row[n:]) for row in spec.monomials)


def reference_states(model: KoopmanModel, trajectories: int = REFERENCE_TRAJECTORIES) -> np.ndarray:
    """States (S, n) from the model's training distribution, over which ``R_L`` is averaged.

    ``trajectories`` fresh trajectories are simulated with the dataset generator and the model's recorded
    :class:`~cert_mppi_ros.data.dataset.DatasetSpec` (its seed, shard index :data:`REFERENCE_SHARD`, which
    no training or test shard uses) and every :data:`REFERENCE_STRIDE`-th state is kept: deterministic, and
    without needing the dataset files (0.3-0.8 s). A dictionary of only linear observables has a constant
    Jacobian, so it needs no data: one zero state is returned.

    A model identified on bags (no generator to simulate) keeps states of its data (strided) in its
    metadata (``reference_states``, covered by the model's digest); those are returned.

    Raises ConfigError when the observables are nonlinear and the metadata records neither.
    """
    if _has_constant_jacobian(model):
        return np.zeros((1, model.state_dim))
    spec_dict = (model.metadata.get("data") or {}).get("spec")
    if not spec_dict:
        raise ConfigError(
            "lifted measurement: the model's metadata has no data spec to draw reference states from; "
            "pass reference_states (S, n) or use measurement='state'"
        )
    if spec_dict.get("source") == "bags":
        recorded = model.metadata.get("reference_states")
        if not recorded:
            raise ConfigError(
                "lifted measurement: the model was identified on a dataset converted from bags and its "
                "metadata keeps no reference_states (re-train it with this version); pass reference_states "
                "(S, n) or use measurement='state'"
            )
        states = np.asarray(recorded, dtype=np.float64)
        check_shape("metadata reference_states", states, (None, model.state_dim))
        check_finite("metadata reference_states", states)
        return states
    from ..data.dataset import DatasetSpec, _generate_shard
    from ..plants import make_plant

    # the recorded spec's values are untyped JSON (lists made tuples); DatasetSpec's per-field types do not fit
    spec = DatasetSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in spec_dict.items()})  # type: ignore[arg-type]
    shard = _generate_shard(spec, make_plant(spec.benchmark), REFERENCE_SHARD, int(trajectories))
    return shard.states[:, ::REFERENCE_STRIDE].reshape(-1, model.state_dim).astype(np.float64)


def lifted_jacobian(model: KoopmanModel, states: np.ndarray) -> np.ndarray:
    """``J(x) = dg/dx`` (S, N, n) [lifted units per state unit] by central differences with step
    ``JACOBIAN_STEP * scale`` (exact for linear observables; relative error ~1e-10 for cubic ones)."""
    states = np.asarray(states, dtype=np.float64)
    check_shape("reference_states", states, (None, model.state_dim))
    check_finite("reference_states", states)
    scale = np.asarray(model.dictionary.scale)
    jac = np.empty((len(states), model.lifted_dim, model.state_dim))
    for i in range(model.state_dim):
        step = np.zeros(model.state_dim)
        step[i] = JACOBIAN_STEP * scale[i]
        jac[:, :, i] = (model.lift(states + step) - model.lift(states - step)) / (2.0 * step[i])
    return jac


def lifted_measurement_cov(
    model: KoopmanModel, measurement_cov: np.ndarray | None = None, states: np.ndarray | None = None
) -> np.ndarray:
    """``R_L = mean_x J(x) R J(x)^T`` (N, N): the covariance of ``g(y) - g(x)`` to first order in the noise,
    averaged over ``states`` (default :func:`reference_states`). ``R`` in state units^2 (default the model's)."""
    r = model.R if measurement_cov is None else np.asarray(measurement_cov, dtype=np.float64)
    check_shape("measurement_cov", r, (model.state_dim, model.state_dim))
    check_finite("measurement_cov", r)
    jac = lifted_jacobian(model, reference_states(model) if states is None else states)
    eig, vec = np.linalg.eigh(0.5 * (r + r.T))
    root = jac @ (vec * np.sqrt(np.clip(eig, 0.0, None)))  # (S, N, n): J R^1/2
    flat = root.transpose(1, 0, 2).reshape(model.lifted_dim, -1)
    cov = flat @ flat.T / len(jac)
    return 0.5 * (cov + cov.T)


@dataclass(frozen=True)
class MeasurementModel:
    """``m = C z + v``: the kind ('lifted' or 'state'), ``C`` (M, N) and ``R`` (M, M) in scaled units."""

    kind: str
    C: np.ndarray
    R: np.ndarray


def measurement_model(
    model: KoopmanModel,
    measurement: str = "lifted",
    measurement_cov: np.ndarray | None = None,
    states: np.ndarray | None = None,
) -> MeasurementModel:
    """The filter's measurement (module docstring) for a state-noise covariance ``measurement_cov``
    (n, n) [state units^2, default the model's]; ``states`` are the reference states for 'lifted'.

    Raises ConfigError unless R is positive definite.
    """
    c = measurement_matrix(model, measurement)
    r = scaled_measurement_cov(model, measurement_cov)
    if np.linalg.eigvalsh(0.5 * (r + r.T))[0] <= 0:
        raise ConfigError(
            f"measurement_cov must be positive definite, got eigenvalues {np.linalg.eigvalsh(r)}"
        )
    if measurement == "lifted":
        r = lifted_measurement_cov(model, measurement_cov, states)
        if np.linalg.eigvalsh(r)[0] <= 0:
            raise ConfigError(
                "lifted measurement: R_L = mean J R J^T is singular (an observable does not vary with the "
                "state over the reference states); use measurement='state' or other reference_states"
            )
    return MeasurementModel(measurement, c, r)


@dataclass(frozen=True)
class SteadyStateFilter:
    """Steady-state Kalman quantities: gain K (N, M), prior and posterior covariances (N, N)."""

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
    label: ClassVar[str] = "the ISS bound"  # how the monitor names it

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


def chi_square_gate(probability: float, dof: int) -> float:
    """The innovation gate: the ``probability`` quantile of the chi-square distribution with ``dof``
    degrees of freedom (a consistent filter's NIS exceeds it with probability ``1 - probability``)."""
    from scipy.stats import chi2

    if not (0.0 < float(probability) < 1.0):
        raise ConfigError(f"gate_probability={probability!r} must be in (0, 1)")
    if int(dof) < 1:
        raise ConfigError(f"dof={dof!r} must be an integer >= 1")
    return float(chi2.ppf(float(probability), int(dof)))


@dataclass(frozen=True)
class Estimate:
    """Filter output: ``state`` (n,) and ``covariance`` (n, n) in state units, the state part of the
    innovation (n,) in state units (angles wrapped to (-pi, pi]), and ``residual_norm`` = ``||nu||``, the
    norm of the whole innovation in scaled units (N components for the lifted measurement, n for 'state'):
    the quantity the :class:`ResidualBound` is about. ``nis`` = ``nu_x^T S_x^-1 nu_x``, the normalized
    innovation squared of the state part ``nu_x`` (n,) of the innovation (scaled units) with its
    covariance ``S_x`` (:meth:`LiftedKalmanFilter.innovation_cov`): dimensionless, chi-square with n
    degrees of freedom for a consistent filter with Gaussian noise; ``rejected``: the update was refused by the innovation gate (the estimate is the
    prediction). ``innovation``/``residual_norm``/``nis`` are NaN before the first update."""

    state: np.ndarray
    covariance: np.ndarray
    innovation: np.ndarray
    residual_norm: float
    nis: float = float("nan")
    rejected: bool = False


class LiftedKalmanFilter:
    """Kalman filter on the lifted linear model (module docstring).

    Parameters
    ----------
    model : the Koopman model.
    process_cov : (N, N) Q in scaled lifted units (default ``model.Q``, the training residual covariance).
    measurement_cov : (n, n) covariance of the state measurement noise [state units^2] (default ``model.R``).
    steady_state : use the constant steady-state gain (the system an 'estimator' certificate is about);
        False runs the time-varying filter, which converges to it.
    process_floor : relative floor added to Q (see :func:`steady_state_filter`).
    measurement : 'lifted' (default, ``g(y)`` measured, C = I) or 'state' (``y`` only, C = [I 0]).
    reference_states : (S, n) states over which the lifted noise covariance is averaged (default
        :func:`reference_states`, simulated from the model's recorded dataset spec).
    """

    def __init__(
        self,
        model: KoopmanModel,
        process_cov: np.ndarray | None = None,
        measurement_cov: np.ndarray | None = None,
        steady_state: bool = True,
        process_floor: float = 1e-9,
        measurement: str = "lifted",
        reference_states: np.ndarray | None = None,
    ) -> None:
        model.require_linear("the lifted Kalman filter (use koopman.state_filter.StateKalmanFilter)")
        self.model = model
        n_lift, n = model.lifted_dim, model.state_dim
        q = model.Q if process_cov is None else np.asarray(process_cov, dtype=np.float64)
        check_shape("process_cov", q, (n_lift, n_lift))
        check_finite("process_cov", q)
        self.measurement = measurement_model(model, measurement, measurement_cov, reference_states)
        self.C, self.R = self.measurement.C, self.measurement.R
        self.Q = 0.5 * (q + q.T) + process_floor * max(np.trace(q) / n_lift, 1e-300) * np.eye(n_lift)
        self.steady = steady_state_filter(model.A, self.C, q, self.R, process_floor)
        self.steady_state = bool(steady_state)
        self._scale = np.asarray(model.dictionary.scale)
        self._angles = np.asarray(model.dictionary.angles, dtype=int)
        self._z = np.zeros(n_lift)
        self._cov = self.steady.posterior_cov.copy()
        self._innovation = np.full(n, np.nan)
        self._residual = float("nan")
        self._nis = float("nan")
        self._rejected = False

    def innovation_cov(self) -> np.ndarray:
        """``S_x = C_x Sigma C_x^T + R_x`` (n, n, scaled units): the covariance of the state part of the
        innovation (the first n measured components, the scaled state ``y / scale``, for both measurement
        kinds) for the current (prior) covariance Sigma; ``C_x``/``R_x`` are those rows of C and R."""
        n = self.model.state_dim
        c = self.C[:n]
        s_cov = c @ self._cov @ c.T + self.R[:n, :n]
        return 0.5 * (s_cov + s_cov.T)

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
        self._nis = float("nan")
        self._rejected = False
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

    def update(self, measurement: np.ndarray, gate: float | None = None) -> Estimate:
        """Measurement update with the measured state y (n,) [state units]; returns the estimate, whose
        ``innovation``/``residual_norm``/``nis`` are this step's one-step prediction residual.

        ``gate``: an NIS threshold (e.g. :func:`chi_square_gate`); a measurement whose NIS exceeds it is
        rejected: the state and covariance stay the prediction and ``Estimate.rejected`` is True. Without
        a gate (None) or below it the update is the plain Kalman update (the same arithmetic)."""
        y = np.asarray(measurement, dtype=np.float64).reshape(-1)
        check_shape("measurement", y, (self.model.state_dim,))
        check_finite("measurement", y)
        n = self.model.state_dim
        if self.measurement.kind == "lifted":
            nu = self.model.lift(y[None])[0] - self._z
        else:
            nu = y / self._scale - self._z[:n]
        if len(self._angles):  # the raw angle observables: innovation modulo 2 pi
            a, s = self._angles, self._scale[self._angles]
            nu[a] = ((nu[a] * s + np.pi) % (2 * np.pi) - np.pi) / s
        try:  # NIS of the state part: its noise is the Gaussian state noise (g(y) of it is not Gaussian)
            nis = float(nu[:n] @ np.linalg.solve(self.innovation_cov(), nu[:n]))
        except np.linalg.LinAlgError:
            nis = float("inf")
        self._nis = nis if np.isfinite(nis) else float("inf")
        self._rejected = gate is not None and not self._nis <= float(gate)
        if self._rejected:  # predict-only step: the measurement is not absorbed into the estimate
            self._innovation = nu[:n] * self._scale
            self._residual = float(np.linalg.norm(nu))
            return self.estimate()
        if self.steady_state:
            gain = self.steady.gain
            self._cov = self.steady.posterior_cov.copy()
        else:
            c = self.C
            s_cov = c @ self._cov @ c.T + self.R
            gain = np.linalg.solve(s_cov, c @ self._cov).T
            ikc = np.eye(self.model.lifted_dim) - gain @ c
            cov = ikc @ self._cov @ ikc.T + gain @ self.R @ gain.T
            self._cov = 0.5 * (cov + cov.T)
        self._z = self._z + gain @ nu
        self._innovation = nu[:n] * self._scale
        self._residual = float(np.linalg.norm(nu))
        return self.estimate()

    def estimate(self) -> Estimate:
        state = self._z[: self.model.state_dim] * self._scale
        n = self.model.state_dim
        cov = self._cov[:n, :n] * self._scale[:, None] * self._scale[None, :]
        return Estimate(state, cov, self._innovation.copy(), self._residual, self._nis, self._rejected)

    @property
    def lifted_state(self) -> np.ndarray:
        return self._z.copy()

    @property
    def lifted_covariance(self) -> np.ndarray:
        return self._cov.copy()


@dataclass(frozen=True)
class FilterRun:
    """Output of :func:`run_filter`: estimates (T+1, n) [state units] and residual norms (T,) [scaled]."""

    states: np.ndarray
    residual_norms: np.ndarray


def run_filter(
    kf: LiftedKalmanFilter, measurements: np.ndarray, controls: np.ndarray, disturbances: np.ndarray
) -> FilterRun:
    """Run ``kf`` over one trajectory: reset at ``measurements[0]``, then ``predict(u_k, w_k)`` and
    ``update(y_{k+1})`` for k < T. ``measurements`` (T+1, n), ``controls`` (T, m), ``disturbances`` (T, p)."""
    y = np.asarray(measurements, dtype=np.float64)
    steps = len(y) - 1
    check_shape("measurements", y, (steps + 1, kf.model.state_dim))
    check_shape("controls", controls, (steps, kf.model.control_dim))
    check_shape("disturbances", disturbances, (steps, kf.model.disturbance_dim))
    states = np.empty_like(y)
    norms = np.empty(steps)
    states[0] = kf.reset(y[0]).state
    for k in range(steps):
        kf.predict(controls[k], disturbances[k])
        est = kf.update(y[k + 1])
        states[k + 1], norms[k] = est.state, est.residual_norm
    return FilterRun(states, norms)
