"""``certificate_monitor`` node: re-verify every model's certificate and watch the online residual.

At start-up and every ``reverify_period`` seconds each model's certificate is re-verified in numpy
(:mod:`cert_mppi_ros.nodes.certificates`). Online, the estimator's one-step prediction residual
(``/estimator/residual``, x = ``||nu||`` in the filter's scaled units) is compared with what the Koopman
estimator certificate allows (:mod:`cert_mppi_ros.nodes.koopman_adapter`): the RMS of the last ``window``
residuals must stay below ``ResidualBound.bound(window)``; ``violations`` consecutive steps above it are a
violation. Steps where the estimator re-initialized (z = 1) restart the window; measurements its
innovation gate rejected (z = 2) are kept out of it and counted instead.

Faults in the estimator's data (each ERROR is latched like a residual violation when ``latch_error``):

* ``max_gated`` of the last ``window`` measurements rejected by the innovation gate: ERROR "measurements
  the estimator cannot explain" (a persistent gross measurement fault: 5 consecutive at 50 Hz, 0.1 s of
  stamps after its onset). Fewer (isolated outliers): WARN while one is among the last ``window`` steps.
* more than ``max_resets`` re-initializations within ``reset_window`` seconds of stamps: ERROR (the
  estimate is then the raw measurement and the residual check keeps restarting, checking nothing).
* residuals arriving but none checked (all resets or rejections) for ``residual_timeout`` seconds of
  stamps: WARN "no residual checked" (never OK "certificates hold" while checking nothing).

Published: ``/diagnostics`` (one status per model with gamma, margins and model hash, plus the overall
status) and the overall status on the latched ``/certificate/status`` (diagnostic_msgs/DiagnosticStatus;
``cert-mppi echo /certificate/status`` prints it). Levels: ERROR if a gating certificate fails or the data
leave its bound (the controller then falls back to its safe mode); WARN if an informational certificate
fails, or the estimator residual is missing (none ``residual_timeout`` wall seconds after start-up, or
none for ``residual_timeout`` seconds of /clock time while the clock runs: a finished or paused episode
is not a missing residual); OK otherwise.
"""

from __future__ import annotations

import sys
import time as wallclock
from collections import deque
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node

from ..core.errors import CertMppiError
from . import qos, topics
from .certificates import CheckResult, load_checks
from .conversions import array_from_vector, make_status, stamp_to_ns
from .params import ParamSpec, declare
from .runtime import wall_timer

DESCRIPTION = """Load every model's certificate, re-verify it at start-up and on a timer (numpy check of P), watch the
estimator's one-step prediction residual against the ISS bound, and publish diagnostic_msgs/DiagnosticArray
on /diagnostics (OK/WARN/ERROR with gamma, margins, residual and model hash) and the overall status on the
latched /certificate/status topic. ERROR makes the controller fall back to its safe mode."""

SPECS = (
    ParamSpec(
        "benchmark",
        "bicycle",
        "benchmark whose shipped models are checked by default",
        choices=("bicycle", "duffing"),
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
    ParamSpec("latch_error", True, "once ERROR from a residual violation, stay ERROR until restarted"),
    ParamSpec(
        "status_period",
        1.0,
        "period of /diagnostics and of the /certificate/status republication [s wall]",
        low=0.05,
    ),
)


def default_models(benchmark: str) -> tuple[list[Path], list[Path]]:
    """(gating, informational) shipped model files of ``benchmark`` that exist in the package."""
    models = Path(__file__).resolve().parent.parent / "models"
    gating = [p for p in [models / f"koopman_{benchmark}.npz"] if p.is_file()]
    info = [
        p for p in (models / f"{k}_{benchmark}.json" for k in ("csode", "icode", "residual")) if p.is_file()
    ]
    return gating, info


class CertificateMonitorNode(Node):
    """The certificate monitor as a ROS node (behaviour in the module docstring)."""

    def __init__(self) -> None:
        super().__init__("certificate_monitor")
        v = self.values = declare(self, SPECS)
        gating, info = default_models(v["benchmark"])
        gating = [Path(p) for p in v["models"]] or gating
        info = [Path(p) for p in v["info_models"]] if v["info_models"] else info
        # role: "gating" (ERROR on failure), "info" (WARN), "report" (listed on /diagnostics only: a
        # Koopman certificate of a subject nothing runs online, e.g. the bicycle predictor's own)
        self.checks = [(c, c.role or "gating") for p in gating for c in load_checks(p)]
        self.checks += [(c, "info" if c.role != "report" else "report") for p in info for c in load_checks(p)]
        self.results: list[tuple[CheckResult, str]] = []
        self.bound = next(
            (c.residual_bound for c, r in self.checks if r == "gating" and c.residual_bound is not None), None
        )
        self.recent: deque[float] = deque(maxlen=v["window"])
        self.flags: deque[int] = deque(maxlen=v["window"])  # z of the last `window` residual messages
        self.reset_stamps: deque[int] = deque()  # stamps of the re-initializations within reset_window
        self.resets = 0
        self.gated = 0
        self.gate_error = ""
        self.reset_error = ""
        self.first_residual_stamp: int | None = None
        self.last_checked_stamp: int | None = None  # stamp of the last residual compared with the bound
        self.drops = 0
        self.over = 0
        self.residual_error = ""
        self.last_residual: tuple[float, float] | None = None  # (residual, bound)
        self.max_ratio = 0.0
        self.residual_count = 0
        self.last_residual_stamp: int | None = None
        self.started = wallclock.monotonic()
        self.last_status: tuple[str, str] | None = None
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DIAGNOSTICS)
        self.pub_status = self.create_publisher(DiagnosticStatus, topics.CERTIFICATE_STATUS, qos.LATCHED)
        self.create_subscription(Vector3Stamped, topics.RESIDUAL, self.on_residual, qos.STREAM)
        self.reverify()
        wall_timer(self, v["reverify_period"], self.reverify)
        wall_timer(self, v["status_period"], self.publish)

    # -- certificates ---------------------------------------------------------------------------
    def reverify(self) -> None:
        self.results = [(check.verify(), role) for check, role in self.checks]
        self.publish()

    # -- residual -------------------------------------------------------------------------------
    def on_residual(self, msg: Vector3Stamped) -> None:
        try:
            residual, _, flag = array_from_vector(msg, 3)
            if flag not in (0.0, 1.0, 2.0):
                raise CertMppiError(f"z={flag!r} is not a step kind (0 update, 1 reset, 2 rejected)")
        except CertMppiError as exc:
            self.drops += 1
            self.get_logger().warning(f"dropped input: {topics.RESIDUAL}: {exc}", throttle_duration_sec=1.0)
            return
        stamp = stamp_to_ns(msg.header.stamp)
        self.last_residual_stamp = stamp
        if self.first_residual_stamp is None:
            self.first_residual_stamp = stamp
        if self.bound is None or not self.values["watch_residual"]:
            return
        before = self.overall()[0]
        self.flags.append(int(flag))
        if flag == 1.0:
            self._on_reset(stamp)
        elif flag == 2.0:
            self._on_rejected(stamp)
        else:
            self._check(stamp, float(residual))
        if self.gate_error and not self.values["latch_error"] and 2 not in self.flags:
            self.gate_error = ""
        if self.overall()[0] != before:
            self.publish()

    def _on_reset(self, stamp: int) -> None:
        self.recent.clear()
        self.resets += 1
        self.reset_stamps.append(stamp)
        horizon = stamp - int(self.values["reset_window"] * 1e9)
        while self.reset_stamps and self.reset_stamps[0] <= horizon:
            self.reset_stamps.popleft()
        count = len(self.reset_stamps)
        if count > self.values["max_resets"] and not self.reset_error:
            self.reset_error = (
                f"estimator re-initialized {count} times within {self.values['reset_window']:g} s up to "
                f"t={stamp * 1e-9:.2f} s: its estimate is the raw measurement and the residual check restarts "
                "each time"
            )
        elif self.reset_error and not self.values["latch_error"] and count <= self.values["max_resets"]:
            self.reset_error = ""

    def _on_rejected(self, stamp: int) -> None:
        self.gated += 1
        recent = self.flags.count(2)
        if recent >= self.values["max_gated"] and not self.gate_error:
            self.gate_error = (
                f"measurements the estimator cannot explain: {recent} of the last {len(self.flags)} rejected "
                f"by its innovation gate (t={stamp * 1e-9:.2f} s)"
            )

    def _check(self, stamp: int, residual: float) -> None:
        self.last_checked_stamp = stamp
        self.recent.append(residual)
        rms = float(np.sqrt(np.mean(np.square(self.recent))))
        bound = float(self.bound.bound(len(self.recent)))
        self.residual_count += 1
        self.last_residual = (rms, bound)
        self.max_ratio = max(self.max_ratio, rms / bound if bound > 0 else np.inf)
        self.over = self.over + 1 if rms > bound else 0
        if self.over >= self.values["violations"] and not self.residual_error:
            self.residual_error = (
                f"residual RMS {rms:.4g} over {len(self.recent)} steps above the ISS bound {bound:.4g} "
                f"for {self.over} steps (t={stamp * 1e-9:.2f} s)"
            )
        elif self.residual_error and not self.values["latch_error"] and self.over == 0:
            self.residual_error = ""

    # -- status -----------------------------------------------------------------------------------
    def overall(self) -> tuple[str, str, dict]:
        failed_gating = [r for r, role in self.results if role == "gating" and not r.ok]
        failed_info = [r for r, role in self.results if role == "info" and not r.ok]
        values: dict[str, object] = {
            "certificates": len(self.results),
            "failed": ",".join(r.name for r in failed_gating + failed_info) or "-",
        }
        gating = [r for r, role in self.results if role == "gating"]
        if gating and gating[0].gamma is not None:
            values["gamma"] = gating[0].gamma
        for r in gating:
            values.update(
                {
                    f"{r.name}.{k}": v
                    for k, v in r.values().items()
                    if k.startswith("margin") or k in ("model_hash", "gamma")
                }
            )
        if self.last_residual is not None:
            values.update(
                residual_rms=self.last_residual[0],
                bound=self.last_residual[1],
                max_ratio=self.max_ratio,
                residual_steps=self.residual_count,
            )
        if self.drops:
            values["dropped_residuals"] = self.drops
        if self.first_residual_stamp is not None:
            values.update(estimator_resets=self.resets, gated_measurements=self.gated)
        if not gating:
            return "ERROR", "no gating certificate configured or shipped", values
        if failed_gating:
            r = failed_gating[0]
            return "ERROR", f"certificate {r.name} failed: {r.message}", values
        for error in (self.gate_error, self.reset_error, self.residual_error):
            if error:
                return "ERROR", error, values
        if failed_info:
            r = failed_info[0]
            return "WARN", f"informational certificate {r.name} failed: {r.message}", values
        if self.values["watch_residual"] and self.bound is not None:
            timeout = self.values["residual_timeout"]
            rejected = list(self.flags).count(2)
            if rejected:
                values["gated_recent"] = rejected
                return (
                    "WARN",
                    f"{rejected} measurement(s) of the last {len(self.flags)} rejected by the estimator's "
                    "innovation gate (isolated outliers)",
                    values,
                )
            if self.last_residual_stamp is not None:
                since = (
                    self.last_checked_stamp
                    if self.last_checked_stamp is not None
                    else self.first_residual_stamp
                )
                unchecked = (self.last_residual_stamp - since) * 1e-9
                if unchecked > timeout:
                    values["unchecked_s"] = unchecked
                    return (
                        "WARN",
                        f"no residual checked for {unchecked:.3g} s of estimator steps ({self.resets} resets, "
                        f"{self.gated} rejected measurements)",
                        values,
                    )
            if self.last_residual_stamp is None:
                silent = wallclock.monotonic() - self.started
            else:
                silent = (self.get_clock().now().nanoseconds - self.last_residual_stamp) * 1e-9
            if silent > timeout:
                values["residual_silent_s"] = silent
                return "WARN", "certificates hold; no estimator residual", values
        return (
            "OK",
            "certificates hold" + (", residual within the ISS bound" if self.last_residual else ""),
            values,
        )

    def publish(self) -> None:
        level, message, values = self.overall()
        name = f"cert_mppi_ros/{self.get_name()}"
        status = make_status(name, level, message, values, "cert_mppi_ros")
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status] + [
            make_status(
                f"{name}/{r.name}",
                "OK" if r.ok else {"gating": "ERROR", "info": "WARN"}.get(role, "OK"),
                r.message if r.ok or role != "report" else f"(not used online) {r.message}",
                {**r.values(), "role": role},
            )
            for r, role in self.results
        ]
        self.pub_diag.publish(array)
        self.pub_status.publish(status)  # latched: the newest values for late joiners
        if self.last_status != (level, message):
            self.last_status = (level, message)
            self.get_logger().info(f"certificate status {level}: {message}")


def main(argv: list[str] | None = None) -> int:
    from .runtime import run_node

    return run_node(CertificateMonitorNode, "certificate_monitor", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
