"""The certificate monitor's online residual watch and status roll-up, without ROS.

:class:`ResidualWatch` compares the estimator's one-step prediction residual ``x = ||nu||`` (the filter's
scaled units) with what its Koopman estimator certificate allows
(:class:`~cert_mppi_ros.koopman.estimator.ResidualBound`): the RMS of the last ``window`` checked residuals
must stay below ``bound(len(window))``; ``violations`` consecutive steps above it are an ERROR. Each
residual comes with its step kind ``z`` (:data:`UPDATE` 0, :data:`RESET` 1: the estimator re-initialized,
the window restarts; :data:`REJECTED` 2: its innovation gate refused the measurement, kept out of the
window and counted instead). More than ``max_resets`` resets within ``reset_window`` seconds of stamps, or
``max_gated`` rejections among the last ``window`` steps, are ERRORs too. Each ERROR is latched when
``latch_error``; otherwise it clears when its cause is gone.

:func:`roll_up` combines the re-verified certificates (:class:`~cert_mppi_ros.certify.checks.CheckResult`
with their roles) and the watch into one (level, message, values) status. Times come in as arguments (stamps
in ns, wall seconds of a monotonic clock): nothing here reads a clock. The ROS adapter is
:mod:`cert_mppi_ros.nodes.certificate_monitor`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cert_mppi_ros.core.errors import CertMppiError, ConfigError

if TYPE_CHECKING:
    from cert_mppi_ros.certify.checks import CheckResult
    from cert_mppi_ros.certify.prediction_test import PredictionWatch
    from cert_mppi_ros.koopman.estimator import ResidualBound

UPDATE, RESET, REJECTED = 0, 1, 2  # step kinds z of the estimator residual


def step_kind(z: float) -> int:
    """``z`` (0.0, 1.0 or 2.0) as a step kind; :class:`CertMppiError` for anything else."""
    if z not in (0.0, 1.0, 2.0):
        raise CertMppiError(f"z={z!r} is not a step kind (0 update, 1 reset, 2 rejected)")
    return int(z)


@dataclass(frozen=True)
class WatchSettings:
    """Settings of a :class:`ResidualWatch` (the monitor's parameters of the same names).

    ``window`` [steps] RMS window T and length of the recent step kinds; ``violations`` [steps] consecutive
    steps above the bound that make an ERROR; ``max_resets`` re-initializations allowed within
    ``reset_window`` [s of stamps]; ``max_gated`` rejections among the last ``window`` steps that make an
    ERROR; ``latch_error``: an ERROR stays until a fresh watch; ``residual_timeout`` [s]: WARN after this
    long without a (checked) residual; ``watch_residual``: compare the residual with the bound at all.
    Raises :class:`ConfigError` naming the field and value when one is out of range.
    """

    window: int = 50
    violations: int = 3
    max_resets: int = 3
    reset_window: float = 5.0
    max_gated: int = 5
    latch_error: bool = True
    residual_timeout: float = 2.0
    watch_residual: bool = True

    def __post_init__(self) -> None:
        for name in ("window", "violations", "max_resets", "max_gated"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ConfigError(f"{name}={value!r} must be an integer >= 1")
        for name in ("reset_window", "residual_timeout"):
            value = getattr(self, name)
            ok = isinstance(value, int | float | np.number) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"{name}={value!r} must be a finite number of seconds > 0")
        for name in ("latch_error", "watch_residual"):
            value = getattr(self, name)
            if not isinstance(value, bool | np.bool_):
                raise ConfigError(f"{name}={value!r} must be true or false")


class ResidualWatch:
    """The online state of the residual check (module docstring): fresh for every episode/activation.

    ``bound``: the gating estimator certificate's bound (None: nothing to compare with, only stamps are
    recorded); ``started_s``: the wall time [s, monotonic] the watch starts, for :meth:`silent_s`.
    """

    def __init__(
        self, settings: WatchSettings, bound: ResidualBound | None = None, started_s: float = 0.0
    ) -> None:
        self.settings = settings
        self.bound = bound
        self.started_s = float(started_s)
        self.recent: deque[float] = deque(maxlen=settings.window)  # last checked residuals
        self.flags: deque[int] = deque(maxlen=settings.window)  # z of the last `window` residuals
        self.reset_stamps: deque[int] = deque()  # stamps [ns] of the resets within reset_window
        self.resets = 0
        self.gated = 0
        self.drops = 0  # residual messages the adapter could not read (counted here, reported)
        self.over = 0  # consecutive checked steps with the RMS above the bound
        self.gate_error = ""
        self.reset_error = ""
        self.residual_error = ""
        self.first_residual_stamp: int | None = None  # [ns]
        self.last_residual_stamp: int | None = None  # [ns]
        self.last_checked_stamp: int | None = None  # [ns] of the last residual compared with the bound
        self.last_residual: tuple[float, float] | None = None  # (RMS, bound) of the last check
        self.max_ratio = 0.0  # largest RMS / bound so far
        self.residual_count = 0  # residuals compared with the bound

    @property
    def watching(self) -> bool:
        """Whether residuals are compared with a bound (a bound and ``watch_residual``)."""
        return self.bound is not None and self.settings.watch_residual

    @property
    def errors(self) -> tuple[str, str, str]:
        """(gate, reset, residual) ERROR messages, "" where none."""
        return self.gate_error, self.reset_error, self.residual_error

    def add(self, stamp_ns: int, residual: float, flag: int) -> None:
        """One estimator step: its stamp [ns], residual ``||nu||`` [scaled units] and step kind ``z``
        (:meth:`seen` then :meth:`step`)."""
        self.seen(stamp_ns)
        self.step(stamp_ns, residual, flag)

    def seen(self, stamp_ns: int) -> None:
        """Record that a residual stamped ``stamp_ns`` [ns] arrived (whether or not it is checked)."""
        self.last_residual_stamp = stamp_ns
        if self.first_residual_stamp is None:
            self.first_residual_stamp = stamp_ns

    def step(self, stamp_ns: int, residual: float, flag: int) -> None:
        """The window, reset and gate part of :meth:`add` (a no-op unless :attr:`watching`)."""
        flag = step_kind(flag)
        if not self.watching:
            return
        self.flags.append(flag)
        if flag == RESET:
            self._on_reset(stamp_ns)
        elif flag == REJECTED:
            self._on_rejected(stamp_ns)
        else:
            self._check(stamp_ns, float(residual))
        if self.gate_error and not self.settings.latch_error and REJECTED not in self.flags:
            self.gate_error = ""

    def _on_reset(self, stamp: int) -> None:
        s = self.settings
        self.recent.clear()
        self.resets += 1
        self.reset_stamps.append(stamp)
        horizon = stamp - int(s.reset_window * 1e9)
        while self.reset_stamps and self.reset_stamps[0] <= horizon:
            self.reset_stamps.popleft()
        count = len(self.reset_stamps)
        if count > s.max_resets and not self.reset_error:
            self.reset_error = (
                f"estimator re-initialized {count} times within {s.reset_window:g} s up to "
                f"t={stamp * 1e-9:.2f} s: its estimate is the raw measurement and the residual check restarts "
                "each time"
            )
        elif self.reset_error and not s.latch_error and count <= s.max_resets:
            self.reset_error = ""

    def _on_rejected(self, stamp: int) -> None:
        self.gated += 1
        recent = self.flags.count(REJECTED)
        if recent >= self.settings.max_gated and not self.gate_error:
            self.gate_error = (
                f"measurements the estimator cannot explain: {recent} of the last {len(self.flags)} rejected "
                f"by its innovation gate (t={stamp * 1e-9:.2f} s)"
            )

    def _check(self, stamp: int, residual: float) -> None:
        assert self.bound is not None  # add() checks only while watching
        self.last_checked_stamp = stamp
        self.recent.append(residual)
        rms = float(np.sqrt(np.mean(np.square(self.recent))))
        bound = float(self.bound.bound(len(self.recent)))
        self.residual_count += 1
        self.last_residual = (rms, bound)
        self.max_ratio = max(self.max_ratio, rms / bound if bound > 0 else np.inf)
        self.over = self.over + 1 if rms > bound else 0
        if self.over >= self.settings.violations and not self.residual_error:
            self.residual_error = (
                f"residual RMS {rms:.4g} over {len(self.recent)} steps above the ISS bound {bound:.4g} "
                f"for {self.over} steps (t={stamp * 1e-9:.2f} s)"
            )
        elif self.residual_error and not self.settings.latch_error and self.over == 0:
            self.residual_error = ""

    def unchecked_s(self) -> float | None:
        """Seconds of stamps from the last checked residual (or the first residual) to the newest; None
        before any residual."""
        if self.last_residual_stamp is None:
            return None
        since = self.last_checked_stamp if self.last_checked_stamp is not None else self.first_residual_stamp
        assert since is not None
        return (self.last_residual_stamp - since) * 1e-9

    def silent_s(self, now_ns: int, wall_s: float) -> float:
        """How long no residual came [s]: ``now_ns`` (the clock the stamps are on) minus the newest stamp,
        or, before any, ``wall_s`` [s, monotonic] minus ``started_s``."""
        if self.last_residual_stamp is None:
            return wall_s - self.started_s
        return (now_ns - self.last_residual_stamp) * 1e-9


def roll_up(
    results: Sequence[tuple[CheckResult, str]],
    watch: ResidualWatch,
    now_ns: int,
    wall_s: float,
    prediction: PredictionWatch | None = None,
) -> tuple[str, str, dict[str, object]]:
    """The overall status (level "OK"/"WARN"/"ERROR", message, key-values) of the monitor.

    ``results``: (re-verified certificate, role) pairs, role "gating" (ERROR on failure), "info" (WARN) or
    "report" (never rolls up); ``watch``: the residual state; ``now_ns``: the current time of the stamps'
    clock [ns]; ``wall_s``: the current monotonic wall time [s] (the same clock as ``watch.started_s``);
    ``prediction``: the rollout model's prediction test (ERROR on its alarm, WARN on its warning level, an
    input outside the certified region or an odometry noise it was not calibrated for), or None.
    """
    failed_gating = [r for r, role in results if role == "gating" and not r.ok]
    failed_info = [r for r, role in results if role == "info" and not r.ok]
    values: dict[str, object] = {
        "certificates": len(results),
        "failed": ",".join(r.name for r in failed_gating + failed_info) or "-",
    }
    gating = [r for r, role in results if role == "gating"]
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
    if watch.last_residual is not None:
        values.update(
            residual_rms=watch.last_residual[0],
            bound=watch.last_residual[1],
            max_ratio=watch.max_ratio,
            residual_steps=watch.residual_count,
        )
    if watch.drops:
        values["dropped_residuals"] = watch.drops
    if watch.first_residual_stamp is not None:
        values.update(estimator_resets=watch.resets, gated_measurements=watch.gated)
    if prediction is not None:
        values.update(prediction.values())
    if not gating:
        return "ERROR", "no gating certificate configured or shipped", values
    if failed_gating:
        r = failed_gating[0]
        return "ERROR", f"certificate {r.name} failed: {r.message}", values
    for error in watch.errors:
        if error:
            return "ERROR", error, values
    if prediction is not None and prediction.error:
        return "ERROR", prediction.error, values
    if failed_info:
        r = failed_info[0]
        return "WARN", f"informational certificate {r.name} failed: {r.message}", values
    if prediction is not None and prediction.warning:
        return "WARN", prediction.warning, values
    if watch.watching:
        timeout = watch.settings.residual_timeout
        rejected = list(watch.flags).count(REJECTED)
        if rejected:
            values["gated_recent"] = rejected
            return (
                "WARN",
                f"{rejected} measurement(s) of the last {len(watch.flags)} rejected by the estimator's "
                "innovation gate (isolated outliers)",
                values,
            )
        unchecked = watch.unchecked_s()
        if unchecked is not None and unchecked > timeout:
            values["unchecked_s"] = unchecked
            return (
                "WARN",
                f"no residual checked for {unchecked:.3g} s of estimator steps ({watch.resets} resets, "
                f"{watch.gated} rejected measurements)",
                values,
            )
        silent = watch.silent_s(now_ns, wall_s)
        if silent > timeout:
            values["residual_silent_s"] = silent
            return "WARN", "certificates hold; no estimator residual", values
    elif watch.settings.watch_residual:  # nothing to compare the residual with: say so
        return (
            "OK",
            "certificates hold; residual not checked (no gating certificate gives a residual bound)",
            values,
        )
    label = getattr(watch.bound, "label", "the ISS bound")
    return (
        "OK",
        "certificates hold" + (f", residual within {label}" if watch.last_residual else ""),
        values,
    )
