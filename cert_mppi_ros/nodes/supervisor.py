"""The controller node's mode logic, without ROS: which controller produces the command, and why.

Modes (reported on ``/diagnostics`` as ``mode``):

``nominal``
    the configured tracking controller (ICODE-MPPI) runs.
``safe``
    the documented safe mode: model-free pure pursuit at ``safe_speed_scale`` times the reference speed
    (bicycle) or PD plus feed-forward (Duffing), :mod:`cert_mppi_ros.control.baseline`. Entered while the
    certificate monitor reports ERROR (a certificate failed, or the data left its bound), while the
    nominal controller could not be built (missing or corrupt model file), and for any step in which the
    nominal controller returns a non-finite command or raises.
``stop``
    the safe command for stale inputs: no estimate for ``stale_timeout`` seconds (or none yet after the
    start-up grace). Bicycle: steering 0, acceleration ``brake_accel`` (a gentle straight stop);
    Duffing: u = 0. Published on a wall-clock watchdog, since stale inputs produce no step to answer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.simulate import Controller

NOMINAL, SAFE, STOP = "nominal", "safe", "stop"


@dataclass
class Decision:
    """A command (m,), the mode that produced it, and the reason when it is not ``nominal``."""

    command: np.ndarray
    mode: str
    reason: str = ""


@dataclass
class Supervisor:
    """Choose between the nominal controller, the safe controller and the stop command.

    ``nominal`` may be None (it failed to build: ``nominal_error`` says why). ``certificate_ok`` is
    updated from the monitor's status.
    """

    safe: Controller
    stop_command: np.ndarray
    nominal: Controller | None = None
    nominal_error: str = ""
    certificate_ok: bool = True
    certificate_reason: str = ""
    counts: dict[str, int] = field(default_factory=lambda: {NOMINAL: 0, SAFE: 0, STOP: 0})

    def reset(self) -> None:
        self.safe.reset()
        if self.nominal is not None:
            self.nominal.reset()

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> Decision:
        """The command for ``state`` (n,) and ``extrinsic`` (k,) at ``time`` [s]."""
        if not (np.isfinite(state).all() and np.isfinite(extrinsic).all()):
            return self._count(
                Decision(self.stop_command.copy(), STOP, "non-finite state or extrinsic input")
            )
        reason = ""
        if self.nominal is None:
            reason = f"nominal controller unavailable: {self.nominal_error}"
        elif not self.certificate_ok:
            reason = f"certificate monitor: {self.certificate_reason or 'ERROR'}"
        else:
            try:
                command = np.asarray(self.nominal.command(time, state, extrinsic), dtype=float)
            except Exception as exc:  # a failing model must not take the vehicle with it
                reason = f"nominal controller raised {type(exc).__name__}: {exc}"
            else:
                flag = getattr(self.nominal, "last_flag", "")
                if np.isfinite(command).all() and command.shape == self.stop_command.shape and not flag:
                    return self._count(Decision(command, NOMINAL))
                reason = f"nominal controller returned {command.tolist()}" + (f" ({flag})" if flag else "")
        command = np.asarray(self.safe.command(time, state, extrinsic), dtype=float)
        if not np.isfinite(command).all():
            return self._count(
                Decision(self.stop_command.copy(), STOP, "safe controller returned non-finite")
            )
        return self._count(Decision(command, SAFE, reason))

    def stop(self, reason: str) -> Decision:
        return self._count(Decision(self.stop_command.copy(), STOP, reason))

    def _count(self, decision: Decision) -> Decision:
        self.counts[decision.mode] += 1
        return decision
