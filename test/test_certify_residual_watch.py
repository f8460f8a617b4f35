"""The monitor's residual watch and status roll-up without ROS (cert_mppi_ros.certify.residual_watch)."""

from __future__ import annotations

import math

import pytest

from cert_mppi_ros.certify.checks import CheckResult
from cert_mppi_ros.certify.residual_watch import (
    REJECTED,
    RESET,
    UPDATE,
    ResidualWatch,
    WatchSettings,
    roll_up,
    step_kind,
)
from cert_mppi_ros.core.errors import CertMppiError, ConfigError
from cert_mppi_ros.koopman.estimator import ResidualBound

MS = 1_000_000  # ns
# bound(T) = (1 * 1 + 0) * 0.1 + 1 * sqrt(0 / T) = 0.1 for every window length
FLAT = ResidualBound(gamma=1.0, ca_norm=1.0, direct_norm=0.0, disturbance_rms=0.1, trace_p_sigma=0.0)
GATING = CheckResult(
    "koopman_bicycle.estimator",
    "koopman",
    True,
    "Psi_K < 0 and P > 0 (re-verified, gamma 2)",
    gamma=2.0,
    margins={"max_eig_psi": -0.5, "neg_min_eig_p": -0.1},
    model_hash="ab" * 32,
)
INFO = CheckResult("csode_bicycle", "csode", True, "Omega < 0, P > 0 (re-verified)")


def ok_results() -> list[tuple[CheckResult, str]]:
    return [(GATING, "gating"), (INFO, "info")]


def make(bound: ResidualBound | None = FLAT, **settings: object) -> ResidualWatch:
    return ResidualWatch(WatchSettings(**settings), bound, started_s=100.0)  # type: ignore[arg-type]


def feed(watch: ResidualWatch, start_ms: int, residuals: list[float], flag: int = UPDATE) -> int:
    """Residuals 20 ms apart from ``start_ms``; returns the stamp [ns] of the last one."""
    stamp = start_ms * MS
    for i, r in enumerate(residuals):
        stamp = (start_ms + 20 * i) * MS
        watch.add(stamp, r, flag)
    return stamp


def status(watch: ResidualWatch, now_ns: int | None = None, results=None) -> tuple[str, str, dict]:
    now = (watch.last_residual_stamp or 0) if now_ns is None else now_ns
    return roll_up(ok_results() if results is None else results, watch, now, watch.started_s)


def test_below_the_bound_is_ok_with_its_values() -> None:
    watch = make()
    feed(watch, 0, [0.05] * 10)
    level, message, values = status(watch)
    assert (level, message) == ("OK", "certificates hold, residual within the ISS bound")
    assert values["residual_rms"] == pytest.approx(0.05)
    assert values["bound"] == pytest.approx(0.1)
    assert values["max_ratio"] == pytest.approx(0.5)
    assert values["residual_steps"] == 10
    assert values["estimator_resets"] == 0 and values["gated_measurements"] == 0
    assert values["certificates"] == 2 and values["failed"] == "-" and values["gamma"] == 2.0
    assert values["koopman_bicycle.estimator.margin_max_eig_psi"] == -0.5
    assert values["koopman_bicycle.estimator.model_hash"] == "ab" * 8
    assert "dropped_residuals" not in values and "gated_recent" not in values


def test_rms_above_the_bound_for_violations_steps_is_error() -> None:
    watch = make(window=1, violations=3)
    last = feed(watch, 0, [0.2, 0.2])
    assert status(watch)[0] == "OK"  # two steps above: not yet a violation
    watch.add(last + 20 * MS, 0.2, UPDATE)
    level, message, _ = status(watch)
    assert level == "ERROR"
    assert message.startswith("residual RMS 0.2 over 1 steps above the ISS bound 0.1 for 3 steps")


def test_the_rms_is_over_the_window() -> None:
    # one large step among small ones keeps the RMS of the window below the bound; a second does not
    watch = make(window=4, violations=1)
    feed(watch, 0, [0.01, 0.01, 0.01, 0.15])
    assert watch.last_residual is not None
    assert watch.last_residual[0] == pytest.approx(math.sqrt((3 * 0.01**2 + 0.15**2) / 4))
    assert status(watch)[0] == "OK"
    watch.add(200 * MS, 0.15, UPDATE)
    assert status(watch)[0] == "ERROR"


def test_a_bound_that_shrinks_with_the_window_length() -> None:
    bound = ResidualBound(1.0, 1.0, 0.0, 0.1, trace_p_sigma=0.04)  # 0.1 + 0.2 / sqrt(T)
    watch = make(bound, window=4)
    feed(watch, 0, [0.2])
    assert watch.last_residual == pytest.approx((0.2, 0.3))
    feed(watch, 20, [0.2, 0.2, 0.2])
    assert watch.last_residual == pytest.approx((0.2, 0.2))


def test_a_reset_restarts_the_window() -> None:
    watch = make(window=10, violations=5)
    feed(watch, 0, [1.0, 1.0])
    watch.add(40 * MS, 0.0, RESET)
    watch.add(60 * MS, 0.05, UPDATE)
    assert len(watch.recent) == 1
    assert watch.last_residual == pytest.approx((0.05, 0.1))  # not sqrt((1 + 1 + 0.05**2) / 3)
    level, _, values = status(watch)
    assert level == "OK" and values["estimator_resets"] == 1


def test_too_many_resets_within_reset_window_is_error_and_ages_out() -> None:
    watch = make(max_resets=2, reset_window=1.0, latch_error=False)
    feed(watch, 0, [0.0, 0.0], RESET)  # t = 0, 0.02 s
    assert status(watch)[0] == "OK"
    watch.add(100 * MS, 0.0, RESET)  # the third within 1 s
    level, message, values = status(watch)
    assert level == "ERROR"
    assert message.startswith("estimator re-initialized 3 times within 1 s up to t=0.10 s")
    assert values["estimator_resets"] == 3
    watch.add(1500 * MS, 0.0, RESET)  # the first three are more than 1 s old
    assert len(watch.reset_stamps) == 1
    assert status(watch)[0] == "OK"


def test_latched_reset_error_stays() -> None:
    watch = make(max_resets=2, reset_window=1.0, latch_error=True)
    feed(watch, 0, [0.0, 0.0, 0.0], RESET)
    watch.add(1500 * MS, 0.0, RESET)
    feed(watch, 1520, [0.01] * 5)
    assert status(watch)[0] == "ERROR"


def test_gated_measurements_warn_then_error() -> None:
    watch = make(window=10, max_gated=3, latch_error=False)
    feed(watch, 0, [0.05] * 3)
    feed(watch, 60, [9.0, 9.0], REJECTED)
    level, message, values = status(watch)
    assert level == "WARN"
    assert message == (
        "2 measurement(s) of the last 5 rejected by the estimator's innovation gate (isolated outliers)"
    )
    assert values["gated_recent"] == 2 and values["gated_measurements"] == 2
    assert watch.last_residual == pytest.approx((0.05, 0.1))  # rejected steps stay out of the window
    watch.add(100 * MS, 9.0, REJECTED)
    level, message, _ = status(watch)
    assert level == "ERROR"
    assert message.startswith("measurements the estimator cannot explain: 3 of the last 6 rejected")
    feed(watch, 120, [0.05] * 9)  # one rejection still among the last 10 steps
    assert status(watch)[0] == "ERROR"
    watch.add(400 * MS, 0.05, UPDATE)  # none left: unlatched, it clears
    assert status(watch)[0] == "OK"


def test_latched_gate_error_stays() -> None:
    watch = make(window=5, max_gated=2, latch_error=True)
    feed(watch, 0, [9.0, 9.0], REJECTED)
    feed(watch, 40, [0.05] * 10)
    assert status(watch)[0] == "ERROR"


def test_latch_error_keeps_a_residual_violation() -> None:
    latched, unlatched = make(window=1, violations=2), make(window=1, violations=2, latch_error=False)
    for watch in (latched, unlatched):
        feed(watch, 0, [0.5, 0.5, 0.01, 0.01])
    assert status(latched)[0] == "ERROR" and "residual RMS" in status(latched)[1]
    assert status(unlatched)[0] == "OK"


def test_a_failed_gating_certificate_comes_before_anything_else() -> None:
    watch = make(window=1, violations=1)
    watch.add(0, 1.0, UPDATE)  # a residual ERROR as well
    failed = CheckResult("koopman_bicycle.estimator", "koopman", False, "Psi_K or P fails the numpy re-check")
    bad_info = CheckResult("csode_bicycle", "csode", False, "Omega or P fails the re-check")
    level, message, values = status(watch, results=[(failed, "gating"), (bad_info, "info")])
    assert level == "ERROR"
    assert message == "certificate koopman_bicycle.estimator failed: Psi_K or P fails the numpy re-check"
    assert values["failed"] == "koopman_bicycle.estimator,csode_bicycle"
    # an informational failure alone is a WARN; a residual ERROR comes before it
    fresh = make()
    fresh.add(0, 0.01, UPDATE)
    level, message, _ = status(fresh, results=[(GATING, "gating"), (bad_info, "info")])
    assert (level, message) == (
        "WARN",
        "informational certificate csode_bicycle failed: Omega or P fails the re-check",
    )
    assert status(watch, results=[(GATING, "gating"), (bad_info, "info")])[0] == "ERROR"
    # a "report" certificate never rolls up
    report = CheckResult("koopman_bicycle.model", "koopman", False, "certificate infeasible: x")
    assert status(fresh, results=[(GATING, "gating"), (report, "report")])[0] == "OK"


def test_no_gating_certificate_is_error() -> None:
    watch = make()
    level, message, _ = roll_up([(INFO, "info")], watch, 0, watch.started_s)
    assert (level, message) == ("ERROR", "no gating certificate configured or shipped")
    assert roll_up([], watch, 0, watch.started_s)[0] == "ERROR"


def test_a_silent_residual_is_warn() -> None:
    watch = make(residual_timeout=2.0)
    assert roll_up(ok_results(), watch, 0, watch.started_s + 1.0)[:2] == ("OK", "certificates hold")
    level, message, values = roll_up(ok_results(), watch, 0, watch.started_s + 2.5)  # none since start
    assert (level, message) == ("WARN", "certificates hold; no estimator residual")
    assert values["residual_silent_s"] == pytest.approx(2.5)
    stamp = feed(watch, 1000, [0.05])
    assert status(watch, stamp + 1900 * MS)[0] == "OK"
    level, message, values = status(watch, stamp + 3000 * MS)  # stamps' clock: 3 s since the last
    assert (level, message) == ("WARN", "certificates hold; no estimator residual")
    assert values["residual_silent_s"] == pytest.approx(3.0)
    off = make(watch_residual=False)
    assert roll_up(ok_results(), off, 0, off.started_s + 10.0)[:2] == ("OK", "certificates hold")


def test_residuals_but_none_checked_is_warn() -> None:
    watch = make(max_resets=1000, residual_timeout=1.0)
    watch.add(0, 0.05, UPDATE)
    last = feed(watch, 20, [0.0] * 60, RESET)  # 1.2 s of stamps of resets only
    level, message, values = status(watch, last)
    assert level == "WARN"
    assert message == "no residual checked for 1.2 s of estimator steps (60 resets, 0 rejected measurements)"
    assert values["unchecked_s"] == pytest.approx(1.2)


def test_without_a_bound_only_stamps_are_recorded() -> None:
    watch = make(None)
    assert not watch.watching
    feed(watch, 0, [5.0] * 5)
    watch.add(200 * MS, 0.0, RESET)
    assert len(watch.flags) == 0 and watch.resets == 0 and watch.last_residual is None
    assert watch.first_residual_stamp == 0 and watch.last_residual_stamp == 200 * MS
    level, message, values = status(watch, 10_000 * MS)
    # said, not silent: nothing to compare the residual with (before, "certificates hold" alone)
    assert (level, message) == (
        "OK",
        "certificates hold; residual not checked (no gating certificate gives a residual bound)",
    )
    assert values["estimator_resets"] == 0


def test_dropped_residuals_are_reported() -> None:
    watch = make()
    watch.drops += 2
    assert status(watch)[2]["dropped_residuals"] == 2


def test_step_kinds() -> None:
    assert [step_kind(z) for z in (0.0, 1.0, 2.0)] == [UPDATE, RESET, REJECTED]
    with pytest.raises(CertMppiError, match=r"z=3\.0 is not a step kind"):
        step_kind(3.0)
    with pytest.raises(CertMppiError, match=r"z=0\.5"):
        make().add(0, 0.0, 0.5)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("window", 0),
        ("window", 2.5),
        ("window", True),
        ("violations", -1),
        ("max_resets", 0),
        ("max_gated", 0),
        ("reset_window", 0.0),
        ("reset_window", float("nan")),
        ("residual_timeout", -1.0),
        ("residual_timeout", "2"),
        ("latch_error", "yes"),
        ("watch_residual", 1),
    ],
)
def test_bad_settings_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        WatchSettings(**{field: value})  # type: ignore[arg-type]
    assert f"{field}={value!r}" in str(info.value)


def test_settings_defaults_match_the_monitor() -> None:
    s = WatchSettings()
    assert (s.window, s.violations, s.max_resets, s.reset_window, s.max_gated) == (50, 3, 3, 5.0, 5)
    assert s.latch_error and s.watch_residual and s.residual_timeout == 2.0
    with pytest.raises(AttributeError):
        s.window = 3  # type: ignore[misc]
