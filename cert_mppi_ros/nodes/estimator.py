"""``estimator`` node: the certified Koopman predictor as a Kalman filter in lifted coordinates.

Inputs, synchronized by stamp (:class:`~cert_mppi_ros.ros.gate.StampSync`): ``/plant/odom_measured``
(the noisy state y_k, nav_msgs/Odometry), ``/plant/control_applied`` (u over [t_k-1, t_k)) and
``/plant/extrinsic`` (xi over [t_k, t_k+1)). Step k predicts with u and the disturbance
``w = model.disturbance(t_k-1, xi_k-1)`` of the previous step, then updates with y_k
(:class:`cert_mppi_ros.koopman.estimator.LiftedKalmanFilter`, with the steady-state gain and the
measurement kind, lifted ``g(y)`` or the state ``y``, of the model's estimator certificate: the filter
the monitor's certificate is about; a pose-frame bilinear model, ``cert-mppi train koopman --frame pose
--bilinear``, is filtered by the EKF on the state, :class:`cert_mppi_ros.koopman.state_filter.StateKalmanFilter`,
the filter of its state-filter certificate); the first step (or one after a gap) initializes the filter at the
measurement. Stamps (:mod:`cert_mppi_ros.koopman.online`): a stamp within ``period_tolerance`` of n
periods after the previous one is n model steps (jitter; n = 2 bridges one lost measurement with a
prediction at the held control), a gap beyond ``max_gap`` re-initializes (WARN), a measurement within half
a period of the previous is dropped (``dropped_early``). The innovation gate rejects a measurement whose
NIS exceeds ``nis_gate`` (predict-only step, ``gated_measurements``, WARN naming the stamp and the NIS for
1 s); after ``reinit_after`` consecutive rejections the filter re-initializes at the measurement.

Outputs, stamped t_k: ``/estimator/odom`` (nav_msgs/Odometry, the estimate with its n x n covariance,
layout in :mod:`cert_mppi_ros.ros.conversions`) and ``/estimator/residual`` (Vector3Stamped: x = the
one-step prediction residual ``||nu / scale||`` in the filter's scaled units, the quantity the ISS
residual bound is about; y = ``||nu||`` in state units; z = 1 if the filter was re-initialized at this
step, 2 if the innovation gate rejected the measurement (then x and y are those of the rejected
innovation), else 0) and ``/estimator/innovation`` (Vector3Stamped: x = the NIS of the state part of the
innovation, y = the gate (0: none), z = consecutive rejected measurements). A missing or corrupt model file leaves the node up with ERROR on ``/diagnostics`` and no
estimate (so the controller's inputs go stale and it stops).

A managed (lifecycle) node (:mod:`cert_mppi_ros.ros.managed`): ``configure`` loads the model and builds
the filter (a missing or corrupt model, or timing parameters the model cannot run at, fail it: ERROR
"no model: ..." on ``/diagnostics``, back to ``unconfigured``, a later configure retries); ``activate``
enables the outputs with a fresh input state (the next measurement initializes the filter);
``deactivate`` disables them. The node is subscribed in every state, as an unmanaged one was, but uses
its inputs only while active (``ignored_while_inactive`` counts the others): nothing is published while
not active and ``/diagnostics`` says so. ``cleanup`` drops the model. With ``autostart`` (default true)
the node configures and activates itself at start-up.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from nav_msgs.msg import Odometry

from cert_mppi_ros.core.errors import CertMppiError
from cert_mppi_ros.plants import NOMINAL_EXTRINSIC, get_benchmark
from cert_mppi_ros.plants.benchmark import BENCHMARKS
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import (
    array_from_vector,
    covariance_from_odometry,
    odometry_from_state,
    seconds_to_ns,
    stamp_to_ns,
    state_from_odometry,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import TASKS, DiagnosticsReporter
from cert_mppi_ros.ros.gate import InputGate, StampSync, reason_kind
from cert_mppi_ros.ros.lifecycle import AUTOSTART
from cert_mppi_ros.ros.managed import ManagedNode
from cert_mppi_ros.ros.params import SCHEDULING_SPECS, ParamSpec, declare
from cert_mppi_ros.ros.runtime import code_hash

if TYPE_CHECKING:
    from cert_mppi_ros.koopman.estimator import LiftedKalmanFilter
    from cert_mppi_ros.koopman.model import KoopmanModel
    from cert_mppi_ros.koopman.online import OnlineEstimator
    from cert_mppi_ros.koopman.state_filter import StateKalmanFilter

CODE = ("cert_mppi_ros.koopman", "cert_mppi_ros.nodes.estimator", "cert_mppi_ros.ros.conversions")

NIS_WINDOW = 250  # steps of the reported NIS median (5 s at 50 Hz)
WARN_HOLD_NS = 1_000_000_000  # a gap or gate WARN is held this long (stamp time) after its last event

DESCRIPTION = """State estimator: a Kalman filter on the certified Koopman model (lifted coordinates), fed with the
noisy measured odometry, the applied control and xi. Publishes the estimate as nav_msgs/Odometry with
covariance on /estimator/odom and the one-step prediction residual on /estimator/residual (watched by
the certificate monitor)."""

SPECS = (
    ParamSpec("benchmark", "bicycle", "plant being estimated", choices=BENCHMARKS),
    ParamSpec(
        "model_path",
        "",
        "Koopman model .npz; empty: the shipped one (bicycle koopman_bicycle_pose.npz, duffing koopman_duffing.npz)",
    ),
    ParamSpec(
        "steady_state", True, "constant steady-state gain (the system the estimator certificate is about)"
    ),
    ParamSpec(
        "measurement",
        "",
        "filter measurement: lifted (g(y)) or state (y); empty: as the model's estimator certificate says",
        choices=("", "lifted", "state"),
    ),
    ParamSpec(
        "use_message_covariance",
        False,
        "R from the measured odometry's covariance instead of the model's R (the certified filter uses the model's)",
    ),
    ParamSpec(
        "process_noise_scale",
        1.0,
        "Q = this x the model's training residual covariance; > 1 on a vehicle the model was not identified "
        "on (trust the measurements more; the certified filter uses 1)",
        low=1e-3,
        high=1e6,
    ),
    ParamSpec("plant_rate", 50.0, "measurement rate [Hz]; 1/plant_rate must be the model's dt", low=1.0),
    ParamSpec(
        "period_tolerance",
        0.5,
        "a stamp gap within this fraction of a period of n periods is n model steps [1]",
        low=0.0,
        high=0.5,
    ),
    ParamSpec(
        "max_gap", 0.05, "a larger stamp gap re-initializes the filter (WARN) [s]; >= 1/plant_rate", low=0.0
    ),
    ParamSpec(
        "nis_gate",
        100.0,
        "reject a measurement whose state-innovation NIS exceeds this (chi-square, n dof) [1]; 0: no gate",
        low=0.0,
    ),
    ParamSpec(
        "reinit_after",
        25,
        "re-initialize at the measurement after this many consecutive rejected ones; 0: never",
        low=0,
    ),
    ParamSpec("frame_id", "odom", "frame_id the measured odometry must carry"),
    ParamSpec("child_frame_id", "base_link", "child_frame_id of the published estimate"),
    ParamSpec("max_age", 1.0, "drop a measurement older than this relative to /clock [s]", low=0.0),
    ParamSpec(
        "inputs",
        "stamped",
        "stamped: odom, control_applied and extrinsic synchronized by stamp (this project's plant); held: "
        "each odom is a step, with the newest cmd held since and the newest extrinsic or extrinsic_default "
        "(any vehicle)",
        choices=("stamped", "held"),
    ),
    ParamSpec(
        "extrinsic_default", [], "held inputs: xi while none is published; empty: nominal", array_of="double"
    ),
    ParamSpec("extrinsic_timeout", 1.0, "held inputs: an xi older than this is replaced [s wall]", low=0.01),
    ParamSpec(
        "max_future",
        1.0,
        "drop a measurement stamped more than this ahead of the clock [s] (0: off)",
        low=0.0,
    ),
    ParamSpec("diagnostics_period", 1.0, "period of the /diagnostics status [s]", low=0.05),
    AUTOSTART,
    *SCHEDULING_SPECS,  # thread_priority, cpu_affinity (docs/ros.md, "Real-time scheduling")
)


def default_model_path(benchmark: str) -> Path:
    from cert_mppi_ros.koopman.model import shipped_estimator_model

    return shipped_estimator_model(benchmark)


def certified_measurement(model_path: Path) -> str:
    """The measurement kind of the model's estimator certificate (the filter the certificate is about);
    'lifted' when there is none. The monitor verifies the certificate itself; this only reads the field."""
    import json

    from cert_mppi_ros.certify.certificate import certificate_path

    file = certificate_path(model_path, "estimator")
    try:
        return str((json.loads(file.read_text()).get("estimator") or {}).get("measurement") or "state")
    except (OSError, ValueError):
        return "lifted"


class EstimatorNode(ManagedNode):
    """The estimator as a managed ROS node (topics and transitions in the module docstring)."""

    def __init__(self) -> None:
        super().__init__("estimator")
        v = self.values = declare(self, SPECS)
        self.benchmark = v["benchmark"]
        self.dt_ns = seconds_to_ns(1.0 / v["plant_rate"])
        self.diag = DiagnosticsReporter(self, TASKS["estimator"], period=v["diagnostics_period"])
        self.diag.update(code_hash=code_hash(*CODE)[:16])
        self.model: KoopmanModel | None = None
        self.filter: LiftedKalmanFilter | StateKalmanFilter | None = None
        self.online: OnlineEstimator | None = None
        self.model_error = ""
        self.model_hash = ""
        self.measurement_kind = "lifted"
        self.model_path = Path(v["model_path"]) if v["model_path"] else default_model_path(self.benchmark)
        self.gate = self._make_gate()
        self.sync = self._make_sync()
        self.measurement_cov: np.ndarray | None = None
        self.steps = 0
        self.last_residual = float("nan")
        self.recent_nis: deque[float] = deque(maxlen=NIS_WINDOW)
        self.warn_until: int | None = None  # stamp [ns] until which a gap / gate WARN is held
        E = topics.ESTIMATOR
        self.pub_estimate = self.create_lifecycle_publisher(Odometry, E.FILTERED, qos.STREAM)
        self.pub_residual = self.create_lifecycle_publisher(Vector3Stamped, E.RESIDUAL, qos.STREAM)
        self.pub_innovation = self.create_lifecycle_publisher(Vector3Stamped, E.INNOVATION, qos.STREAM)
        # subscribed in every state, as an unmanaged estimator was (the graph, e.g. the plant's wait_for,
        # is unchanged); inputs are used only while active and counted as ignored otherwise
        self.ignored_inactive = 0
        self.held = v["inputs"] == "held"
        record = get_benchmark(self.benchmark)
        dim_u, dim_xi = record.control_dim, record.extrinsic_dim
        self.held_control = np.zeros(dim_u)  # held mode: the newest command (zeros before any)
        self.held_xi: tuple[float, np.ndarray] | None = None  # held mode: (wall time, xi)
        self.default_xi = np.asarray(v["extrinsic_default"] or NOMINAL_EXTRINSIC[self.benchmark], float)
        if self.default_xi.shape != (dim_xi,) or not np.isfinite(self.default_xi).all():
            raise CertMppiError(
                f"parameter extrinsic_default={v['extrinsic_default']!r} must be {dim_xi} finite numbers"
            )
        # stamped (this project's lockstep world): reliable, synchronized by stamp; held (any vehicle):
        # odometry as sensor data (best effort matches any publisher), the command held until the next
        stream = qos.SENSOR if self.held else qos.STREAM
        subs = {
            topics.ODOM_MEASURED: self.create_subscription(Odometry, E.ODOM, self.on_measured, stream),
            topics.EXTRINSIC: self.create_subscription(
                Vector3Stamped, E.EXTRINSIC, self.on_extrinsic, stream
            ),
        }
        if self.held:
            subs[topics.COMMAND] = self.create_subscription(Vector3Stamped, E.CMD, self.on_cmd, qos.STREAM)
        else:
            subs[topics.CONTROL_APPLIED] = self.create_subscription(
                Vector3Stamped, E.CONTROL, self.on_control, qos.STREAM
            )
        self.names = {key: sub.topic_name for key, sub in subs.items()}  # resolved, for messages
        # the first status comes with the first lifecycle state (lifecycle_changed)

    # -- lifecycle (cert_mppi_ros.ros.managed) ----------------------------------------------------
    def configure(self) -> None:
        """Load the model and build the filter; raise (after reporting ERROR) when that is impossible."""
        path = self.model_path
        self.model, self.filter, self.online, self.model_error = None, None, None, ""
        self.measurement_cov = None
        try:
            from cert_mppi_ros.core.files import sha256_file
            from cert_mppi_ros.koopman.model import KoopmanModel

            self.model = KoopmanModel.load(path)
            self.model_hash = sha256_file(path)
            pose = self.model.frame.is_pose or self.model.is_bilinear  # filtered by the state EKF
            if pose and self.values["measurement"] == "lifted":
                raise CertMppiError(
                    f"measurement=lifted: {path} is a pose-frame model, filtered by the state EKF (measurement "
                    "'state'; leave the parameter empty)"
                )
            self.measurement_kind = (
                "state" if pose else (self.values["measurement"] or certified_measurement(path))
            )
            if self.model.benchmark not in (None, self.benchmark):
                raise CertMppiError(f"{path} is a {self.model.benchmark} model, not {self.benchmark}")
            self.filter = self._make_filter(None)
        except (CertMppiError, OSError, ValueError) as exc:
            self.model_error = f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"no estimator model, publishing nothing: {self.model_error}")
        if self.filter is not None:
            try:
                self.online = self._make_online(self.filter)
            except CertMppiError as exc:
                self.filter, self.model_error = None, f"{type(exc).__name__}: {exc}"
                self.get_logger().error(
                    f"bad timing or gate parameters, publishing nothing: {self.model_error}"
                )
        if self.online is None:
            self.model = None
            self.report()
            raise CertMppiError(f"no model: {self.model_error}")

    def activate(self) -> None:
        """A fresh input state: the next measurement initializes the filter."""
        self.gate, self.sync = self._make_gate(), self._make_sync()
        assert self.online is not None  # configure raised without one, so the node was not activated
        self.online.restart()
        self.warn_until = None

    def cleanup(self) -> None:
        self.model, self.filter, self.online, self.measurement_cov = None, None, None, None

    def lifecycle_changed(self, state: str) -> None:
        self.report()

    def _make_gate(self) -> InputGate:
        v = self.values
        return InputGate(
            frame_ids={topics.ODOM_MEASURED: v["frame_id"]},
            max_age_ns=seconds_to_ns(v["max_age"]),
            max_future_ns=seconds_to_ns(v["max_future"]),
        )

    def _make_sync(self) -> StampSync:
        if self.values["inputs"] == "held":  # one measurement is one step
            return StampSync([topics.ODOM_MEASURED])
        return StampSync([topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC])

    def _make_filter(self, measurement_cov: np.ndarray | None) -> LiftedKalmanFilter | StateKalmanFilter:
        from cert_mppi_ros.koopman.estimator import LiftedKalmanFilter

        assert self.model is not None  # called with a loaded model (configure, and step with a filter)
        if self.model.frame.is_pose or self.model.is_bilinear:  # the EKF on the state (its certificate's)
            from cert_mppi_ros.koopman.state_filter import StateKalmanFilter, state_process_cov

            return StateKalmanFilter(
                self.model,
                process_cov=state_process_cov(self.model) * self.values["process_noise_scale"],
                measurement_cov=measurement_cov,
            )
        return LiftedKalmanFilter(
            self.model,
            process_cov=self.model.Q * self.values["process_noise_scale"],
            measurement_cov=measurement_cov,
            steady_state=self.values["steady_state"],
            measurement=self.measurement_kind,
        )

    def _make_online(self, kf: LiftedKalmanFilter | StateKalmanFilter) -> OnlineEstimator:
        from cert_mppi_ros.koopman.online import OnlineEstimator

        v = self.values
        return OnlineEstimator(
            kf,
            self.dt_ns,
            period_tolerance=v["period_tolerance"],
            max_gap_ns=seconds_to_ns(v["max_gap"]),
            nis_gate=v["nis_gate"] or None,
            reinit_after=v["reinit_after"],
        )

    # -- inputs ----------------------------------------------------------------------------------
    def _ignored(self) -> bool:
        """True (and counted) when an input arrives while the node is not active."""
        if self.is_active:
            return False
        self.ignored_inactive += 1
        self.diag.update(ignored_while_inactive=self.ignored_inactive)
        return True

    def on_measured(self, msg: Odometry) -> None:
        if self._ignored():
            return
        stamp = stamp_to_ns(msg.header.stamp)
        reason = self.gate.check(
            topics.ODOM_MEASURED, stamp, msg.header.frame_id, self.get_clock().now().nanoseconds
        )
        if reason is not None:
            self.diag.drop(
                reason_kind(reason), reason.replace(topics.ODOM_MEASURED, self.names[topics.ODOM_MEASURED], 1)
            )
            return
        try:
            y = state_from_odometry(msg, self.benchmark)
            cov = covariance_from_odometry(msg, self.benchmark)
        except CertMppiError as exc:
            self.gate.reject(topics.ODOM_MEASURED)
            self.diag.drop("non_finite", f"{self.names[topics.ODOM_MEASURED]}: {exc}")
            return
        self.process(self.sync.add(topics.ODOM_MEASURED, stamp, (y, cov)))

    def on_cmd(self, msg: Vector3Stamped) -> None:
        """Held mode: the command as sent; the vehicle holds it until the next one."""
        try:
            self.held_control = array_from_vector(msg, self.held_control.size)
        except CertMppiError as exc:
            self.diag.drop("non_finite", f"{self.names[topics.COMMAND]}: {exc}")

    def on_control(self, msg: Vector3Stamped) -> None:
        self._vector(topics.CONTROL_APPLIED, msg, self.held_control.size)

    def on_extrinsic(self, msg: Vector3Stamped) -> None:
        if self.held:
            try:
                self.held_xi = (time.monotonic(), array_from_vector(msg, self.default_xi.size))
            except CertMppiError as exc:
                self.diag.drop("non_finite", f"{self.names[topics.EXTRINSIC]}: {exc}")
            return
        self._vector(topics.EXTRINSIC, msg, self.default_xi.size)

    def _vector(self, topic: str, msg: Vector3Stamped, dim: int) -> None:
        if self._ignored():
            return
        try:
            value = array_from_vector(msg, dim)
        except CertMppiError as exc:
            self.diag.drop("non_finite", f"{topic}: {exc}")
            return
        self.process(self.sync.add(topic, stamp_to_ns(msg.header.stamp), value))

    # -- filtering ------------------------------------------------------------------------------
    def process(self, ready: list) -> None:
        if self.sync.discarded:
            self.diag.update(incomplete_steps=self.sync.discarded)
        for stamp, inputs in ready:
            if self.online is None:
                continue
            y, cov = inputs[topics.ODOM_MEASURED]
            if self.held:
                control, xi = self.held_control.copy(), self.current_xi()
            else:
                control, xi = inputs[topics.CONTROL_APPLIED], inputs[topics.EXTRINSIC]
            try:
                self.step(stamp, y, cov, control, xi)
            except CertMppiError as exc:  # e.g. a covariance that is not positive definite
                assert self.online is not None  # checked above; step never clears it
                self.online.restart()
                self.diag.drop("rejected", f"step t={stamp * 1e-9:.3f} s: {exc}")

    def current_xi(self) -> np.ndarray:
        """Held mode: the newest xi if it came within extrinsic_timeout, else extrinsic_default."""
        if (
            self.held_xi is not None
            and time.monotonic() - self.held_xi[0] <= self.values["extrinsic_timeout"]
        ):
            return self.held_xi[1]
        return self.default_xi

    def step(self, stamp: int, y: np.ndarray, cov: np.ndarray, control: np.ndarray, xi: np.ndarray) -> None:
        assert self.online is not None  # process() steps only with a filter
        if self.values["use_message_covariance"] and np.any(np.diag(cov) > 0):
            if self.measurement_cov is None or not np.array_equal(cov, self.measurement_cov):
                self.filter = self._make_filter(cov)
                first = self.measurement_cov is None
                self.measurement_cov = cov.copy()
                self.online.restart(self.filter)
                if first:
                    self.report()
        result = self.online.step(stamp, y, control, xi)
        t = f"t={stamp * 1e-9:.3f} s"
        if result.kind == "early":
            self.diag.drop(
                "early",
                f"{self.names[topics.ODOM_MEASURED]}: {t} only {result.gap_ns * 1e-6:.3f} ms after the previous",
            )
            return
        estimate, reset = result.estimate, result.reset
        assert estimate is not None  # None only for 'early' (returned above)
        gate = self.online.nis_gate or 0.0
        if result.kind == "gap":
            self._warn(
                stamp,
                f"gap of {result.gap_ns * 1e-9:.4g} s in the measurements before {t}; re-initialized",
                "gap",
            )
        elif result.kind == "reinit":
            self._warn(
                stamp,
                f"{result.rejected_in_a_row} consecutive measurements rejected by the innovation gate up to "
                f"{t} (NIS {result.nis:.4g} > {gate:.4g}); re-initialized at the measurement",
                "reinit",
            )
        elif result.kind == "rejected":
            self.diag.update(last_rejected_time=f"{stamp * 1e-9:.3f}", last_rejected_nis=result.nis)
            if not (self.diag.level == "WARN" and "innovation gate" in self.diag.message):
                self._warn(
                    stamp,
                    f"measurement at {t} rejected by the innovation gate: NIS {result.nis:.4g} > {gate:.4g}",
                    "rejected",
                )
            self.warn_until = stamp + WARN_HOLD_NS
        self.steps += 1
        frame, child = self.values["frame_id"], self.values["child_frame_id"]
        self.pub_estimate.publish(
            odometry_from_state(estimate.state, stamp, self.benchmark, frame, child, estimate.covariance)
        )
        residual = 0.0 if reset else estimate.residual_norm
        innovation = 0.0 if reset else float(np.linalg.norm(estimate.innovation))
        flag = 1.0 if reset else 2.0 if result.kind == "rejected" else 0.0
        self.pub_residual.publish(vector_from_array([residual, innovation, flag], stamp, "estimator"))
        nis = 0.0 if result.kind in ("init", "gap") else result.nis
        if result.kind in ("update", "rejected") and np.isfinite(nis):
            self.recent_nis.append(float(nis))
        self.pub_innovation.publish(
            vector_from_array([nis, gate, float(self.online.rejected_in_a_row)], stamp, "estimator")
        )
        self.last_residual = residual
        if (
            result.kind == "update"
            and self.diag.level == "WARN"
            and (self.warn_until is None or stamp >= self.warn_until)
        ):
            self.warn_until = None
            self.report()
        counts = self.online.counts
        self.diag.update(
            steps=self.steps,
            resets=self.online.resets,
            gated_measurements=counts["rejected"],
            rejected_in_a_row=self.online.rejected_in_a_row,
            multi_step_updates=self.online.multi_steps,
            nis=nis,
            # a consistent filter's NIS is chi-square with n dof: median ~ n - 2/3 (n = 4: 3.36); well
            # above says Q (process_noise_scale) or R is too small for this vehicle
            nis_median=float(np.median(self.recent_nis)) if self.recent_nis else float("nan"),
            nis_dof=len(estimate.innovation),
            nis_gate=gate,
            residual=residual,
            time=f"{stamp * 1e-9:.2f}",
        )

    def _warn(self, stamp: int, message: str, kind: str) -> None:
        """WARN on /diagnostics (held WARN_HOLD_NS) and a log line (one per second per ``kind``)."""
        self.warn_until = stamp + WARN_HOLD_NS
        self.diag.report("WARN", message)
        self.diag.logs.log(kind, message)

    def certified_gain(self) -> bool:
        """Whether the filter runs on the model's Q and R (the filter its estimator certificate is about)."""
        return self.values["process_noise_scale"] == 1.0 and self.measurement_cov is None

    def noise_label(self) -> str:
        scale = self.values["process_noise_scale"]
        q = "Q model" if scale == 1.0 else f"Q model x {scale:g}"
        r = "R model" if self.measurement_cov is None else "R from the messages"
        return f"{q}, {r}"

    def report(self) -> None:
        state = self.lifecycle_state
        self.diag.update(lifecycle_state=state)
        if self.model_error:
            self.diag.report("ERROR", f"no model: {self.model_error}", model=str(self.model_path))
        elif state == "unconfigured":
            self.diag.report(
                "OK", "unconfigured: no model loaded, waiting for configure", model=str(self.model_path)
            )
        elif state == "finalized":
            self.diag.report("OK", "finalized: shut down")
        elif self.online is not None and state == "inactive":
            self.diag.report(
                "OK",
                "inactive: model loaded, inputs ignored, publishing nothing",
                model=str(self.model_path.name),
                model_hash=self.model_hash[:16],
            )
        elif self.online is not None:
            assert self.model is not None  # a filter implies its model (configure, cleanup)
            self.diag.report(
                "OK",
                "filtering"
                if self.certified_gain()
                else "filtering (not the certified gain: " + self.noise_label() + ")",
                model=str(self.model_path.name),
                measurement=self.measurement_kind,
                noise=self.noise_label(),
                model_hash=self.model_hash[:16],
                lifted_dim=self.model.lifted_dim,
            )


def main(argv: list[str] | None = None) -> int:
    from cert_mppi_ros.ros.runtime import run_node

    return run_node(EstimatorNode, "estimator", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
