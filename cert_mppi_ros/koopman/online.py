r"""The lifted Kalman filter fed by time-stamped measurements: stamp jitter, gaps and the innovation gate.

No ROS: the ``estimator`` node only translates messages into :meth:`OnlineEstimator.step` calls.

**Stamps.** The Koopman model is discrete-time at the fixed period ``dt`` (0.02 s), and the plant publishes
a measurement every ``dt``. A measurement arrives ``gap`` nanoseconds after the previous accepted one
(integers: exact for any stamp magnitude, wall-clock stamps ~1.8e18 ns included; nothing is allocated or
iterated in proportion to a stamp). :func:`model_steps` maps the gap to a number of model steps
``n = round(gap / dt)``:

* ``gap == dt`` exactly (lockstep): one step, the same arithmetic as an offline :func:`run_filter`.
* ``|gap - n dt| <= period_tolerance * dt`` and ``gap <= max_gap``: ``n`` model steps. The first ``n - 1``
  are predictions with the held control u (applied over the whole interval) and xi of the previous
  measurement, each with its own disturbance time ``t_prev + j dt``; the last is a prediction and the
  update with the measurement. *Approximation*: a measurement taken at ``t_prev + gap`` is treated as
  taken at ``t_prev + n dt``; the timing error ``|gap - n dt|`` (at most ``period_tolerance * dt``, the
  stamp jitter) is not modelled.
* ``gap < dt / 2`` (n = 0): a second measurement within half a period is dropped (``early``).
* ``gap > max_gap`` or outside the tolerance, or more than a second back (the clock restarted, or the
  previous stamp was garbage): the filter re-initializes at the measurement (``gap``).

**Innovation gate.** Each update computes the normalized innovation squared of the state part of the
innovation, ``NIS = nu_x^T S_x^-1 nu_x`` (:meth:`LiftedKalmanFilter.innovation_cov`, chi-square with n
degrees of freedom for a consistent filter). A measurement with ``NIS > nis_gate`` is rejected: the
estimate is the prediction (``rejected``), nothing of the measurement enters it. After
``reinit_after`` consecutive rejections the filter re-initializes at the measurement (``reinit``): a
filter that refuses every measurement only dead-reckons, and a persistent jump (a re-located vehicle, a
re-calibrated sensor) must eventually be followed. The certificate monitor has by then reported ERROR
(it needs fewer rejections), so the controller is already in its safe mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import ConfigError
from .estimator import Estimate, LiftedKalmanFilter

if TYPE_CHECKING:
    from .state_filter import StateKalmanFilter

KINDS = ("init", "update", "rejected", "reinit", "gap", "early")


def model_steps(gap_ns: int, dt_ns: int, tolerance_ns: int, max_gap_ns: int) -> int:
    """Model steps for a stamp gap [ns]: ``n >= 1``; 0 for a gap under half a period (drop the
    measurement); -1 for a gap beyond ``max_gap_ns`` or more than ``tolerance_ns`` off the grid
    ``n dt`` (re-initialize). Integer arithmetic only."""
    gap_ns, dt_ns = int(gap_ns), int(dt_ns)
    if gap_ns == dt_ns:
        return 1
    if gap_ns > int(max_gap_ns) or gap_ns < -1_000_000_000:  # far back: a new epoch (clock restarted)
        return -1
    n = (gap_ns + dt_ns // 2) // dt_ns
    if n < 1:
        return 0
    return n if abs(gap_ns - n * dt_ns) <= int(tolerance_ns) else -1


@dataclass(frozen=True)
class StepResult:
    """The outcome of one measurement.

    ``kind``: 'init' (first measurement: the filter starts at it), 'update' (predict + update), 'rejected'
    (the innovation gate refused the measurement: predict only), 'reinit' (``reinit_after`` consecutive
    rejections: re-initialized at the measurement), 'gap' (a stamp gap beyond ``max_gap`` or off the
    period grid: re-initialized), 'early' (within half a period of the previous one: dropped, no estimate).
    ``estimate`` (None for 'early'); ``model_steps`` predicted; ``gap_ns`` since the previous accepted
    measurement (0 for 'init'); ``nis`` of the update (NaN when there was none); ``rejected_in_a_row``
    consecutive rejections up to and including this one."""

    kind: str
    estimate: Estimate | None
    model_steps: int
    gap_ns: int
    nis: float
    rejected_in_a_row: int

    @property
    def reset(self) -> bool:
        """The filter was (re-)initialized at this measurement."""
        return self.kind in ("init", "reinit", "gap")


class OnlineEstimator:
    """:class:`LiftedKalmanFilter` driven by stamped measurements (module docstring).

    Parameters
    ----------
    kf : the filter.
    dt_ns : measurement period [ns] (must be the model's dt: the model is discrete at that period).
    period_tolerance : accepted deviation of a gap from ``n dt``, as a fraction of dt (0 <= tol <= 0.5).
    max_gap_ns : larger gaps re-initialize [ns] (>= dt).
    nis_gate : NIS above which a measurement is rejected; None disables the gate.
    reinit_after : re-initialize after this many consecutive rejections (0: never).
    """

    def __init__(
        self,
        kf: LiftedKalmanFilter | StateKalmanFilter,
        dt_ns: int,
        period_tolerance: float = 0.5,
        max_gap_ns: int | None = None,
        nis_gate: float | None = None,
        reinit_after: int = 0,
    ) -> None:
        if int(dt_ns) <= 0:
            raise ConfigError(f"dt_ns={dt_ns!r} must be > 0")
        if not 0.0 <= float(period_tolerance) <= 0.5:
            raise ConfigError(f"period_tolerance={period_tolerance!r} must be in [0, 0.5] (of the period)")
        if abs(int(dt_ns) * 1e-9 - kf.model.dt) > 1e-6 * kf.model.dt:
            raise ConfigError(
                f"measurement period {int(dt_ns) * 1e-9:g} s differs from the model's dt {kf.model.dt:g} s "
                "(the Koopman model is discrete at its dt)"
            )
        max_gap_ns = 5 * int(dt_ns) if max_gap_ns is None else int(max_gap_ns)
        if max_gap_ns < int(dt_ns):
            raise ConfigError(f"max_gap_ns={max_gap_ns} must be >= the period {int(dt_ns)} ns")
        if nis_gate is not None and not (np.isfinite(nis_gate) and nis_gate > 0):
            raise ConfigError(f"nis_gate={nis_gate!r} must be a finite number > 0 (or None: no gate)")
        if int(reinit_after) < 0:
            raise ConfigError(f"reinit_after={reinit_after!r} must be >= 0")
        self.kf = kf
        self.dt_ns = int(dt_ns)
        self.tolerance_ns = int(round(float(period_tolerance) * self.dt_ns))
        self.max_gap_ns = max_gap_ns
        self.nis_gate = None if nis_gate is None else float(nis_gate)
        self.reinit_after = int(reinit_after)
        self.previous: tuple[int, np.ndarray] | None = None  # (stamp ns, xi) of the last accepted measurement
        self.rejected_in_a_row = 0
        self.counts = dict.fromkeys(KINDS, 0)
        self.multi_steps = 0  # updates that predicted more than one model step

    def restart(self, kf: LiftedKalmanFilter | StateKalmanFilter | None = None) -> None:
        """Forget the previous measurement (the next one initializes), optionally with a new filter."""
        if kf is not None:
            self.kf = kf
        self.previous = None
        self.rejected_in_a_row = 0

    def step(self, stamp_ns: int, y: np.ndarray, control: np.ndarray, xi: np.ndarray) -> StepResult:
        """One measurement y (n,) stamped ``stamp_ns``, with the control u (m,) applied since the previous
        one and xi (k,) from this stamp on. Stamps must increase (the caller drops the others)."""
        stamp_ns = int(stamp_ns)
        xi = np.asarray(xi, dtype=np.float64).reshape(-1)
        if self.previous is None:
            return self._reset("init", stamp_ns, y, xi, 0, 0)
        previous_stamp, previous_xi = self.previous
        gap = stamp_ns - previous_stamp
        n = model_steps(gap, self.dt_ns, self.tolerance_ns, self.max_gap_ns)
        if n == 0:
            self.counts["early"] += 1
            return StepResult("early", None, 0, gap, float("nan"), self.rejected_in_a_row)
        if n < 0:
            return self._reset("gap", stamp_ns, y, xi, gap, 0)
        model = self.kf.model
        for j in range(n):
            w = model.disturbance((previous_stamp + j * self.dt_ns) * 1e-9, previous_xi[None])[0]
            self.kf.predict(control, w)
        estimate = self.kf.update(y, self.nis_gate)
        self.multi_steps += n > 1
        self.previous = (stamp_ns, xi)
        if not estimate.rejected:
            self.rejected_in_a_row = 0
            self.counts["update"] += 1
            return StepResult("update", estimate, n, gap, estimate.nis, 0)
        self.rejected_in_a_row += 1
        self.counts["rejected"] += 1
        if self.reinit_after and self.rejected_in_a_row >= self.reinit_after:
            return self._reset("reinit", stamp_ns, y, xi, gap, n, estimate.nis)
        return StepResult("rejected", estimate, n, gap, estimate.nis, self.rejected_in_a_row)

    def _reset(
        self, kind: str, stamp_ns: int, y: np.ndarray, xi: np.ndarray, gap: int, n: int, nis: float = np.nan
    ) -> StepResult:
        estimate = self.kf.reset(y)
        in_a_row = self.rejected_in_a_row if kind == "reinit" else 0
        self.rejected_in_a_row = 0
        self.previous = (stamp_ns, xi)
        self.counts[kind] += 1
        return StepResult(kind, estimate, n, gap, float(nis), in_a_row)

    @property
    def resets(self) -> int:
        """Initializations so far (first measurement, gaps, re-initializations after rejections)."""
        return self.counts["init"] + self.counts["gap"] + self.counts["reinit"]
