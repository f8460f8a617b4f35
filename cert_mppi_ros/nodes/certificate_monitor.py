"""``certificate_monitor`` node: re-verify every model's certificate and watch the online residual.

At start-up and every ``reverify_period`` seconds each model's certificate is re-verified in numpy
(:mod:`cert_mppi_ros.certify.checks`). Online, the estimator's one-step prediction residual
(relative name ``residual``, in this project's system ``/estimator/residual``; x = ``||nu||`` in the
filter's scaled units) is compared with what the Koopman
estimator certificate allows (:mod:`cert_mppi_ros.certify.koopman_check`): the RMS of the last ``window``
residuals must stay below ``ResidualBound.bound(window)``; ``violations`` consecutive steps above it are a
violation. Steps where the estimator re-initialized (z = 1) restart the window; measurements its
innovation gate rejected (z = 2) are kept out of it and counted instead. The window, the counters and the
status roll-up are ROS-free (:mod:`cert_mppi_ros.certify.residual_watch`); this node reads the parameters
and messages, keeps the timers and publishes.

Faults in the estimator's data (each ERROR is latched like a residual violation when ``latch_error``):

* ``max_gated`` of the last ``window`` measurements rejected by the innovation gate: ERROR "measurements
  the estimator cannot explain" (a persistent gross measurement fault: 5 consecutive at 50 Hz, 0.1 s of
  stamps after its onset). Fewer (isolated outliers): WARN while one is among the last ``window`` steps.
* more than ``max_resets`` re-initializations within ``reset_window`` seconds of stamps: ERROR (the
  estimate is then the raw measurement and the residual check keeps restarting, checking nothing).
* residuals arriving but none checked (all resets or rejections) for ``residual_timeout`` seconds of
  stamps: WARN "no residual checked" (never OK "certificates hold" while checking nothing).

The prediction test (docs/monitor.md, :mod:`cert_mppi_ros.certify.prediction_test`): the raw odometry
``odom`` (with its covariance), the command as sent ``cmd`` and the reported xi ``extrinsic`` feed a
sequential test of the model the controller rolls out (``rollout_model``; its calibration beside it, or
``calibration``). Each odometry message is checked when the next one arrives (one step late: by then its
interval's command has arrived whatever the delivery order). Its alarm (statistic above the split-conformal
threshold of ``alpha`` per episode) is an ERROR, latched with ``latch_error``; above the threshold of ten
times alpha, xi or the speed outside the certified region, or an odometry noise other than the
calibration's: WARN. No calibration for the model: the test is off and ``/diagnostics`` says why; a
calibration that exists but is corrupt, edited or of another model fails the configure (ERROR).

Published: ``/diagnostics`` (one status per model with gamma, margins and model hash, plus the overall
status) and the overall status on the latched ``certificate/status`` (relative: ``/certificate/status``
in the root namespace) (diagnostic_msgs/DiagnosticStatus;
``cert-mppi echo /certificate/status`` prints it). Levels: ERROR if a gating certificate fails or the data
leave its bound (the controller then falls back to its safe mode); WARN if an informational certificate
fails, or the estimator residual is missing (none ``residual_timeout`` wall seconds after start-up, or
none for ``residual_timeout`` seconds of /clock time while the clock runs: a finished or paused episode
is not a missing residual); OK otherwise.

A managed (lifecycle) node (:mod:`cert_mppi_ros.ros.managed`): ``configure`` loads every model and
certificate and verifies them once; it fails (back to ``unconfigured``, a later configure retries) when
there is no gating model or a gating model or certificate cannot be loaded (missing, corrupt, edited, of
another model). A monitor that cannot check must not be silent: after a failed configure it still
publishes its ERROR (naming the file) on ``/diagnostics`` and on the latched ``/certificate/status``, as
an unmanaged monitor did, so a controller falls back to its safe mode.
``activate`` starts watching the residual (a fresh window) and the re-verification timer and publishes
``/certificate/status``; while inactive (and unconfigured, waiting for configure) residuals are ignored,
nothing is published on ``/certificate/status`` (the controller's ``certificate_timeout`` then counts the
certificate as unknown) and ``/diagnostics`` says "inactive". The node is subscribed in every state.
With ``autostart`` (default true) the node configures and activates itself at start-up.
"""

from __future__ import annotations

import sys
import time as wallclock
from pathlib import Path
from typing import TYPE_CHECKING

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.publisher import Publisher

from cert_mppi_ros.certify.checks import CheckResult, FailedLoad, load_checks
from cert_mppi_ros.certify.prediction_test import PredictionWatch, StampedInputs, load_prediction_watch
from cert_mppi_ros.certify.residual_watch import ResidualWatch, WatchSettings, roll_up, step_kind
from cert_mppi_ros.core.errors import CertMppiError
from cert_mppi_ros.plants.benchmark import BENCHMARKS
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import (
    array_from_vector,
    covariance_from_odometry,
    make_status,
    stamp_to_ns,
    state_from_odometry,
)
from cert_mppi_ros.ros.diagnostics import TASKS, hardware_id, status_name
from cert_mppi_ros.ros.lifecycle import AUTOSTART
from cert_mppi_ros.ros.managed import ManagedNode
from cert_mppi_ros.ros.params import SCHEDULING_SPECS, ParamSpec, declare
from cert_mppi_ros.ros.runtime import LogThrottle, wall_timer

if TYPE_CHECKING:
    import numpy as np

DESCRIPTION = """Load every model's certificate, re-verify it at start-up and on a timer (numpy check of P), watch the
estimator's one-step prediction residual against the ISS bound, and publish diagnostic_msgs/DiagnosticArray
on /diagnostics (OK/WARN/ERROR with gamma, margins, residual and model hash) and the overall status on the
latched /certificate/status topic. ERROR makes the controller fall back to its safe mode."""

SPECS = (
    ParamSpec(
        "benchmark",
        "bicycle",
        "benchmark whose shipped models are checked by default",
        choices=BENCHMARKS,
    ),
    ParamSpec(
        "models",
        [],
        "gating model files (ERROR on failure); empty: the shipped Koopman model",
        array_of="string",
    ),
    ParamSpec(
        "info_models",
        [],
        "informational model files (WARN on failure); empty: shipped CSODE/ICODE/residual",
        array_of="string",
    ),
    ParamSpec("reverify_period", 1.0, "re-verify every certificate this often [s wall]", low=0.01),
    ParamSpec("window", 50, "residual RMS window T [steps] (50 = 1 s at 50 Hz)", low=1),
    ParamSpec("violations", 3, "consecutive residual steps above the bound that make an ERROR", low=1),
    ParamSpec(
        "residual_timeout",
        2.0,
        "WARN when the residual is missing this long [s] (module docstring)",
        low=0.01,
    ),
    ParamSpec(
        "max_gated",
        5,
        "this many of the last `window` measurements rejected by the estimator's innovation gate: ERROR",
        low=1,
    ),
    ParamSpec(
        "max_resets", 3, "more estimator re-initializations than this within reset_window: ERROR", low=1
    ),
    ParamSpec("reset_window", 5.0, "window for max_resets [s of stamps]", low=0.01),
    ParamSpec("watch_residual", True, "compare the estimator residual with the ISS bound"),
    ParamSpec(
        "watch_prediction",
        True,
        "run the sequential prediction test of the rollout model (needs its calibration; module docstring)",
    ),
    ParamSpec(
        "rollout_model",
        "",
        "the model the controller rolls out (its model_path); empty: the shipped residual of the benchmark",
    ),
    ParamSpec(
        "calibration",
        "",
        "the prediction test's calibration; empty: MODEL.monitor.cert.json beside rollout_model",
    ),
    ParamSpec(
        "sensor_qos",
        False,
        "subscribe odom, cmd and extrinsic best effort (a vehicle's sensor-data publishers); default "
        "reliable, as this project's lockstep system publishes",
    ),
    ParamSpec(
        "alpha",
        0.0,
        "false-alarm rate per episode of the prediction test (0: the calibration's default)",
        low=0.0,
        high=0.5,
    ),
    ParamSpec("latch_error", True, "once ERROR from a residual violation, stay ERROR until restarted"),
    ParamSpec(
        "status_period",
        1.0,
        "period of /diagnostics and of the /certificate/status republication [s wall]",
        low=0.05,
    ),
    AUTOSTART,
    *SCHEDULING_SPECS,  # thread_priority, cpu_affinity (docs/ros.md, "Real-time scheduling")
)


PREDICTION_BUDGET = 0.3  # [s of CPU per s]: the prediction test's share of one core (14 % at 50 Hz)


def default_models(benchmark: str) -> tuple[list[Path], list[Path]]:
    """(gating, informational) shipped model files of ``benchmark`` that exist in the package."""
    from cert_mppi_ros.core.files import SHIPPED_MODELS_DIR as models
    from cert_mppi_ros.koopman.model import shipped_estimator_model

    gating = [p for p in [shipped_estimator_model(benchmark)] if p.is_file()]  # what the estimator runs
    info = [
        p for p in (models / f"{k}_{benchmark}.json" for k in ("csode", "icode", "residual")) if p.is_file()
    ]
    return gating, info


class CertificateMonitorNode(ManagedNode):
    """The certificate monitor as a managed ROS node (behaviour in the module docstring)."""

    def __init__(self) -> None:
        super().__init__("certificate_monitor")
        v = self.values = declare(self, SPECS)
        self.checks: list = []
        self.results: list[tuple[CheckResult, str]] = []
        self.bound = None
        self.configure_error = ""  # why the last configure failed ("" if it did not)
        self._reset_watch()
        self.last_status: tuple[str, str] | None = None
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DIAGNOSTICS)
        self.logs = LogThrottle(self)
        self.pub_status = self.create_lifecycle_publisher(
            DiagnosticStatus, topics.MONITOR.STATUS, qos.LATCHED
        )
        # subscribed in every state, as an unmanaged monitor was; residuals count only while active
        residual = self.create_subscription(
            Vector3Stamped, topics.MONITOR.RESIDUAL, self.on_residual, qos.STREAM
        )
        self.residual_topic = residual.topic_name  # resolved (remaps, namespace), for messages
        # the prediction test's inputs: raw odometry, the command as sent, the reported xi
        self.prediction: PredictionWatch | None = None
        self.prediction_note = ""  # why there is no prediction test ("" when there is one)
        self.inputs = StampedInputs()
        self.pending: list[tuple[int, np.ndarray, np.ndarray]] = []  # odometry one step behind (see on_odom)
        self.prediction_drops = 0
        # CPU budget of the prediction test: a flood of odometry must not starve the other nodes
        self._budget_start, self._budget_used, self.prediction_overloads = 0.0, 0.0, 0
        stream = qos.SENSOR if v["sensor_qos"] else qos.STREAM
        self.create_subscription(Odometry, topics.MONITOR.ODOM, self.on_odom, stream)
        self.create_subscription(Vector3Stamped, topics.MONITOR.CMD, self.on_cmd, stream)
        self.create_subscription(Vector3Stamped, topics.MONITOR.EXTRINSIC, self.on_extrinsic, stream)
        self._reverify_timer = None  # made by activate()
        wall_timer(self, v["status_period"], self.publish)  # in every state: /diagnostics says which

    def _reset_watch(self) -> None:
        """The online state (residual window, counters, errors): fresh at every configure/activation."""
        v = self.values
        settings = WatchSettings(
            window=v["window"],
            violations=v["violations"],
            max_resets=v["max_resets"],
            reset_window=v["reset_window"],
            max_gated=v["max_gated"],
            latch_error=v["latch_error"],
            residual_timeout=v["residual_timeout"],
            watch_residual=v["watch_residual"],
        )
        self.watch = ResidualWatch(settings, self.bound, started_s=wallclock.monotonic())

    # -- lifecycle (cert_mppi_ros.ros.managed) ----------------------------------------------------
    def configure(self) -> None:
        """Load every model's checks and verify them once; raise when a gating one cannot be loaded."""
        v = self.values
        gating, info = default_models(v["benchmark"])
        gating = [Path(p) for p in v["models"]] or gating
        info = [Path(p) for p in v["info_models"]] if v["info_models"] else info
        # role: "gating" (ERROR on failure), "info" (WARN), "report" (listed on /diagnostics only: a
        # Koopman certificate of a subject nothing runs online, e.g. the bicycle predictor's own)
        self.checks = [(c, c.role or "gating") for p in gating for c in load_checks(p)]
        self.checks += [(c, "info" if c.role != "report" else "report") for p in info for c in load_checks(p)]
        self.results = [(check.verify(), role) for check, role in self.checks]
        self.bound = next(
            (c.residual_bound for c, r in self.checks if r == "gating" and c.residual_bound is not None), None
        )
        self._reset_watch()
        unloadable = [c for c, role in self.checks if role == "gating" and isinstance(c, FailedLoad)]
        self.configure_error = ""
        if unloadable or not any(role == "gating" for _, role in self.checks):
            self.configure_error = self.overall()[1]
            raise CertMppiError(self.configure_error)
        self.prediction, self.prediction_note = None, "prediction test off (watch_prediction: false)"
        if v["watch_prediction"]:
            try:
                self.prediction, self.prediction_note = load_prediction_watch(
                    v["benchmark"], v["rollout_model"], v["calibration"], v["alpha"] or None, v["latch_error"]
                )
            except CertMppiError as exc:  # a calibration that exists but cannot be trusted: fail safe
                self.configure_error = f"prediction test: {exc}"
                raise CertMppiError(self.configure_error) from None

    def activate(self) -> None:
        self._reset_watch()  # the residual window starts afresh; its timeout counts from activation
        self._reset_prediction()
        self._reverify_timer = wall_timer(self, self.values["reverify_period"], self.reverify)

    def deactivate(self) -> None:
        if self._reverify_timer is not None:
            self.destroy_timer(self._reverify_timer)
            self._reverify_timer = None

    def cleanup(self) -> None:
        self.checks, self.results, self.bound = [], [], None
        self.prediction = None
        self._reset_watch()

    def _reset_prediction(self) -> None:
        if self.prediction is not None:
            self.prediction = self.prediction.fresh()
        self.inputs = StampedInputs()
        self.pending = []

    def lifecycle_changed(self, state: str) -> None:
        self.publish()  # at once: /certificate/status on activation, "inactive" on /diagnostics

    # -- certificates ---------------------------------------------------------------------------
    def reverify(self) -> None:
        self.results = [(check.verify(), role) for check, role in self.checks]
        self.publish()

    # -- residual -------------------------------------------------------------------------------
    def on_residual(self, msg: Vector3Stamped) -> None:
        if not self.is_active:
            return
        try:
            residual, _, z = array_from_vector(msg, 3)
            flag = step_kind(z)
        except CertMppiError as exc:
            self.watch.drops += 1
            self.logs.log("dropped input", f"dropped input: {self.residual_topic}: {exc}")
            return
        stamp = stamp_to_ns(msg.header.stamp)
        self.watch.seen(stamp)
        if not self.watch.watching:
            return
        before = self.overall()[0]
        self.watch.step(stamp, float(residual), flag)
        if self.overall()[0] != before:
            self.publish()

    # -- prediction test ------------------------------------------------------------------------
    def on_cmd(self, msg: Vector3Stamped) -> None:
        self._store(msg, "command", self.inputs.add_command)

    def on_extrinsic(self, msg: Vector3Stamped) -> None:
        self._store(msg, "extrinsic", self.inputs.add_extrinsic)

    def _store(self, msg: Vector3Stamped, what: str, add) -> None:
        if not self.is_active or self.prediction is None:
            return
        plant = self.prediction.test.plant
        width = plant.control_dim if what == "command" else plant.extrinsic_dim
        try:
            add(stamp_to_ns(msg.header.stamp), array_from_vector(msg, width))
        except CertMppiError as exc:
            self.prediction_drops += 1
            self.get_logger().warning(f"dropped {what}: {exc}", throttle_duration_sec=1.0)

    def on_odom(self, msg: Odometry) -> None:
        """One odometry message. It is checked one message late: when the next one arrives, the command
        and xi of its interval have surely arrived too (in lockstep the plant waits for that command before
        it steps), whatever order the topics are delivered in."""
        if not self.is_active or self.prediction is None:
            return
        benchmark = self.values["benchmark"]
        try:
            state = state_from_odometry(msg, benchmark)
            covariance = covariance_from_odometry(msg, benchmark)
        except CertMppiError as exc:
            self.prediction_drops += 1
            self.get_logger().warning(f"dropped odometry: {exc}", throttle_duration_sec=1.0)
            return
        self.pending.append((stamp_to_ns(msg.header.stamp), state, covariance))
        while len(self.pending) >= 2:
            stamp, state, covariance = self.pending.pop(0)
            now = wallclock.monotonic()
            if now - self._budget_start > 1.0:
                self._budget_start, self._budget_used = now, 0.0
            if self._budget_used > PREDICTION_BUDGET:  # more than this share of a core in the last second
                self.prediction.test.reset()  # the skipped interval is not checked; the window restarts
                self.prediction_overloads += 1
                continue
            before = self.overall()[0]
            self.prediction.measurement_ns(stamp, state, self.inputs, covariance)
            self._budget_used += wallclock.monotonic() - now
            if self.overall()[0] != before:
                self.publish()

    # -- status -----------------------------------------------------------------------------------
    def overall(self) -> tuple[str, str, dict]:
        """(level, message, values) of :func:`~cert_mppi_ros.certify.residual_watch.roll_up` now."""
        level, message, values = roll_up(
            self.results,
            self.watch,
            self.get_clock().now().nanoseconds,
            wallclock.monotonic(),
            self.prediction,
        )
        if self.prediction is None and self.results:
            values["prediction_test"] = self.prediction_note
        if self.prediction_drops:
            values["dropped_prediction_inputs"] = self.prediction_drops
        if self.prediction_overloads:  # odometry faster than the test's CPU budget: those steps unchecked
            values["prediction_overloads"] = self.prediction_overloads
        return level, message, values

    def publish(self) -> None:
        """/diagnostics, and /certificate/status when active (or, as ERROR, after a failed configure)."""
        state = self.lifecycle_state
        failed_configure = bool(self.configure_error) and state == "unconfigured"
        if state == "active" or failed_configure:
            level, message, values = self.overall()
        else:
            verdict = self.overall()[0] if self.results else "-"
            level, values = "OK", {"certificates": len(self.results), "at_configure": verdict}
            message = {
                "unconfigured": "unconfigured: no certificate loaded, waiting for configure",
                "inactive": "inactive: not watching the residual, /certificate/status not published",
            }.get(state, f"{state}: not watching, /certificate/status not published")
        values["lifecycle_state"] = state
        name = status_name(self.get_name(), TASKS["certificate_monitor"])
        status = make_status(name, level, message, values, hardware_id(self))
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status] + [
            make_status(
                f"{name} {r.name}",
                "OK" if r.ok else {"gating": "ERROR", "info": "WARN"}.get(role, "OK"),
                r.message if r.ok or role != "report" else f"(not used online) {r.message}",
                {**r.values(), "role": role},
            )
            for r, role in self.results
        ]
        self.pub_diag.publish(array)
        if failed_configure:
            # a monitor that cannot check says ERROR, never nothing: past the disabled lifecycle publisher
            Publisher.publish(self.pub_status, status)
        else:
            self.pub_status.publish(status)  # latched: the newest values for late joiners; only when active
        if self.last_status != (level, message):
            self.last_status = (level, message)
            self.get_logger().info(f"certificate status {level}: {message}")


def main(argv: list[str] | None = None) -> int:
    from cert_mppi_ros.ros.runtime import run_node

    return run_node(CertificateMonitorNode, "certificate_monitor", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
