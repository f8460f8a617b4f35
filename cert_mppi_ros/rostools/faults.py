"""Fault injection for ``cert-mppi demo --fault`` and the check of each fault's documented safe state.

A fault is ``NODE:SIGNAL@T`` (send SIGNAL to the node's process when the simulated clock reaches ``T``
seconds: ``KILL``, ``TERM``, ``INT``, or ``STOP``, a stall: the process is frozen with its DDS
participant alive, resumed only for the shutdown) or ``mute:TOPIC@T`` (the plant stops publishing
``TOPIC`` from ``T`` on: a dead sensor or input stream). :data:`EXPECTED` says, per fault, which node
must react, with what safe state and within how long; :func:`check_faults` measures that from the bag
(recorder receive times, so reaction times are wall-clock seconds as a vehicle would see them).

| fault | safe state | time (documented) |
|---|---|---|
| estimator or plant dies/stalls; ``/plant/odom_measured``, ``/plant/control_applied`` or ``/plant/extrinsic`` muted | controller ``stop``: brake to zero speed and hold, never reverse | ``stale_timeout + watchdog_period`` (0.42 s) after the last complete input set |
| certificate_monitor dies/stalls | controller ``safe`` (certificate unknown) | ``certificate_timeout + watchdog_period`` (3.02 s) after the last ``/certificate/status`` |
| controller dies/stalls | plant brakes on its own to zero speed and holds | lockstep: ``lockstep_timeout`` (5 s wall); real time: ``command_timeout`` (0.5 s sim) |
| recorder dies | bag readable up to its last flush (at most ``flush_period`` = 0.5 s lost) | at once |
| ``/clock`` muted | none needed: nodes run on message stamps; control continues | - |
"""

from __future__ import annotations

import signal
import time as wallclock
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.ros import topics

SIGNALS = {"KILL": signal.SIGKILL, "TERM": signal.SIGTERM, "INT": signal.SIGINT, "STOP": signal.SIGSTOP}
STALE_INPUTS = (topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC)
MUTABLE = (*STALE_INPUTS, topics.CLOCK, topics.ODOM_TRUE)
NODES = ("plant", "estimator", "controller", "certificate_monitor", "recorder")
# slack for delivery and the recorder's own receive latency on a loaded machine [s]
MARGIN = 0.25
# "never reverses": the true speed stays above -REVERSE_TOLERANCE [m/s] (the stop acts on a speed known
# through 0.1 m/s measurement noise); "at rest": |v| <= AT_REST [m/s] at the end (a stop with no speed
# feedback at all is open loop: actuation latency leaves a creep of a few cm/s, measured 0.07 m/s)
REVERSE_TOLERANCE = 0.05
AT_REST = 0.1


@dataclass(frozen=True)
class Fault:
    """One fault: ``node`` + ``signal`` name, or ``mute`` = topic, at simulated time ``time`` [s]."""

    node: str
    time: float
    signal: str = ""
    mute: str = ""

    @property
    def label(self) -> str:
        return f"mute:{self.mute}@{self.time:g}" if self.mute else f"{self.node}:{self.signal}@{self.time:g}"

    @classmethod
    def parse(cls, text: str) -> Fault:
        """``NODE:SIGNAL@T`` or ``mute:TOPIC@T`` (ConfigError naming the text otherwise)."""
        head, at, when = text.rpartition("@")
        who, colon, what = head.partition(":")
        try:
            time = float(when)
        except ValueError:
            time = float("nan")
        if not (at and colon and np.isfinite(time) and time >= 0):
            raise ConfigError(f"--fault {text!r} must look like NODE:SIGNAL@SECONDS or mute:TOPIC@SECONDS")
        if who == "mute":
            if what not in MUTABLE:
                raise ConfigError(f"--fault {text!r}: topic {what!r} is not one of {MUTABLE}")
            return cls("plant", time, mute=what)
        if who not in NODES:
            raise ConfigError(f"--fault {text!r}: node {who!r} is not one of {NODES}")
        if what.upper() not in SIGNALS:
            raise ConfigError(f"--fault {text!r}: signal {what!r} is not one of {tuple(SIGNALS)}")
        return cls(who, time, signal=what.upper())

    def inject(self, launch: Any, probe: Any, clock: float) -> dict[str, Any]:
        """Send the signal now (the driver saw ``clock`` >= ``time``); announce it on /diagnostics, so the
        bag records when it happened. Returns the injection record."""
        from diagnostic_msgs.msg import DiagnosticArray

        from cert_mppi_ros.ros.conversions import make_status

        wall = wallclock.monotonic()
        launch.nodes[self.node].signal(SIGNALS[self.signal])
        array = DiagnosticArray()
        array.header.stamp = probe.node.get_clock().now().to_msg()
        array.status = [
            make_status(
                "demo_driver: faults", "WARN", f"injected {self.label}", {"clock": clock}, "demo_driver"
            )
        ]
        probe.publisher(topics.DIAGNOSTICS).publish(array)
        return {
            "fault": self.label,
            "node": self.node,
            "wall": wall,
            "wall_ns": wallclock.time_ns(),
            "clock": clock,
        }


def plant_mutes(faults: tuple[Fault, ...] | list[Fault]) -> list[str]:
    """The plant's ``mute`` entries for the mute faults."""
    return [f"{f.mute}@{f.time:g}" for f in faults if f.mute]


# -- checking the safe state from the bag -------------------------------------------------------------
def _is_vehicle(plant: dict[str, Any]) -> bool:
    """Whether the plant node's parameters name a benchmark with a forward speed (a vehicle: the bicycle)."""
    from cert_mppi_ros.plants import get_benchmark

    return get_benchmark(plant.get("benchmark", "bicycle")).speed_state is not None


def _speeds(bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """(simulated times [s], true speeds [m/s]) of the recorded plant states (bicycle)."""
    from cert_mppi_ros.data.bag import deserialize, read_bag

    times, speeds = [], []
    for m in read_bag(bag, [topics.ODOM_TRUE]):
        msg = deserialize(m.data, m.msgtype)
        times.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        speeds.append(msg.twist.twist.linear.x)
    return np.asarray(times), np.asarray(speeds)


def _statuses(bag: Path, node: str) -> list[tuple[int, Any]]:
    from cert_mppi_ros.data.bag import deserialize, read_bag
    from cert_mppi_ros.ros.diagnostics import is_node_status

    out = []
    for m in read_bag(bag, [topics.DIAGNOSTICS]):
        for status in deserialize(m.data, m.msgtype).status:
            if is_node_status(status.name, node):
                out.append((m.log_time, status))
    return out


def _last_log_time(bag: Path, topic: str, before_ns: int | None = None) -> int | None:
    from cert_mppi_ros.data.bag import read_bag

    times = [m.log_time for m in read_bag(bag, [topic]) if before_ns is None or m.log_time <= before_ns]
    return max(times) if times else None


def _stall_s(bag: Path, start_ns: int, end_ns: int, plant: dict[str, Any]) -> float:
    """Seconds of machine stall in the wall-time window ``[start_ns, end_ns]``: the plant's late ticks,
    ``sum (gap - period)`` over consecutive ``/plant/odom_true`` log times more than 1.5 periods apart
    (what the plant itself reports as deadline misses). A reaction measured on the wall clock cannot be
    faster than the machine runs: the checks compare ``reaction - stall`` with the documented time and say
    how much stall they took off. 0 in lockstep (the clock waits) and when the plant ticked on time."""
    if plant.get("mode", "lockstep") == "lockstep":
        return 0.0
    from cert_mppi_ros.data.bag import read_bag

    period = 1.0 / float(plant.get("rate", 50.0))
    times = np.array([m.log_time for m in read_bag(bag, [topics.ODOM_TRUE])], dtype=np.int64)
    times = np.sort(times[(times >= start_ns) & (times <= end_ns)])
    gaps = np.diff(times) * 1e-9
    return float(np.sum(gaps[gaps > 1.5 * period] - period))


def _stall_note(stall: float) -> str:
    return f" ({stall:.2f} s of it a machine stall: late plant ticks)" if stall > 0 else ""


def _values(status: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def _first_after(statuses: list[tuple[int, Any]], after_ns: int, condition: Any) -> int | None:
    return next((t for t, s in statuses if t >= after_ns and condition(s)), None)


def check_faults(
    bag: Path, faults: tuple[Fault, ...], injected: list[dict[str, Any]], params: dict[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """Per fault: ``ok``, ``reaction_s`` (from the last input the reacting node had to the recorded
    reaction), ``limit_s`` (the documented time + :data:`MARGIN`), ``stall_s`` (the machine stall within
    the reaction, :func:`_stall_s`; ``ok`` compares ``reaction_s - stall_s`` with ``limit_s``) and a one-line
    ``message``."""
    out = []
    when = {i["fault"]: i for i in injected}
    controller = params.get("controller", {})
    plant = params.get("plant", {})
    for fault in faults:
        record = when.get(fault.label)
        if fault.signal and record is None:
            out.append(_result(fault, False, None, None, "never injected (the clock did not reach it)"))
            continue
        try:
            out.append(_check(bag, fault, record, controller, plant))
        except Exception as exc:  # an unreadable bag is itself a failed check
            out.append(_result(fault, False, None, None, f"cannot check: {type(exc).__name__}: {exc}"))
    return out


def _result(
    fault: Fault, ok: bool, reaction: float | None, limit: float | None, message: str, stall: float = 0.0
) -> dict:
    return {
        "fault": fault.label,
        "ok": bool(ok),
        "reaction_s": reaction,
        "limit_s": limit,
        "stall_s": stall,
        "message": message,
    }


def _check(
    bag: Path, fault: Fault, record: dict | None, controller: dict[str, Any], plant: dict[str, Any]
) -> dict[str, Any]:
    from cert_mppi_ros.data.bag import bag_info

    fault_ns = record["wall_ns"] if record else None
    sim_time = float(record["clock"]) if record else fault.time
    stale = float(controller.get("stale_timeout", 0.5)) + float(controller.get("watchdog_period", 0.02))
    if fault.node == "recorder":
        # measured on the plant's clock: the simulated time of the kill minus that of the last plant
        # step the bag holds (in real time 1:1 with the wall clock; it leaves out how late the driver
        # itself saw the clock on a loaded machine, which is no loss of the recorder's)
        flush = float(params_flush(bag))
        times, _ = _speeds(bag) if _is_vehicle(plant) else (np.array([]), None)
        if not len(times):
            times = np.array([_stamp_seconds(m) for m in _messages(bag, topics.ODOM_TRUE)])
        if not len(times):
            return _result(fault, False, None, flush, "the bag holds no plant step")
        lost = max(0.0, sim_time - float(times[-1]))
        complete = bag_info(bag).complete
        return _result(
            fault,
            lost <= flush + MARGIN,
            lost,
            flush + MARGIN,
            f"bag readable up to {lost:.2f} s (simulated) before the kill (complete={complete}; "
            "`recorder --repair` completes it)",
        )
    if fault.mute == topics.CLOCK:
        statuses = _statuses(bag, "controller")
        start = _first_mute_ns(bag, fault)
        bad = [
            s
            for t, s in statuses
            if start is not None and t >= start and _values(s).get("mode") in ("stop", "safe")
        ]
        return _result(
            fault,
            not bad,
            None,
            None,
            "control continued on message stamps" if not bad else f"{bad[0].message}",
        )
    if fault.node in ("estimator", "plant") or fault.mute in STALE_INPUTS:
        # the controller must stop within stale_timeout of the last complete input set it had
        anchor_topic = topics.EXTRINSIC if fault.mute == topics.EXTRINSIC else topics.ESTIMATE
        statuses = _statuses(bag, "controller")
        after = fault_ns if fault_ns is not None else _first_mute_ns(bag, fault)
        if after is None:
            return _result(fault, False, None, stale + MARGIN, "no fault time found in the bag")
        stop_at = _first_after(statuses, after, lambda s: _values(s).get("mode") == "stop")
        if stop_at is None:
            return _result(fault, False, None, stale + MARGIN, "the controller never entered stop mode")
        last_input = _last_log_time(bag, anchor_topic, before_ns=stop_at)
        anchor = last_input if last_input is not None else stop_at
        reaction = (stop_at - anchor) * 1e-9
        stall = _stall_s(bag, anchor, stop_at, plant)
        ok = reaction - stall <= stale + MARGIN
        vehicle_alive = not (fault.signal and fault.node == "plant")
        speed_ok, speed_msg = _speed_check(
            bag, plant, vehicle_alive, sim_time, float(controller.get("brake_accel", -2.0))
        )
        return _result(
            fault,
            ok and speed_ok,
            reaction,
            stale + MARGIN,
            f"controller stop {reaction:.2f} s after the last {anchor_topic}{_stall_note(stall)}; {speed_msg}",
            stall,
        )
    if fault.node == "certificate_monitor":
        limit = float(controller.get("certificate_timeout", 3.0)) + float(
            controller.get("watchdog_period", 0.02)
        )
        statuses = _statuses(bag, "controller")
        unsafe = _first_after(statuses, fault_ns or 0, lambda s: _values(s).get("certificate_ok") == "False")
        last = (
            _last_log_time(bag, topics.CERTIFICATE_STATUS, before_ns=unsafe) if unsafe is not None else None
        )
        if unsafe is None or last is None:
            return _result(fault, False, None, limit + MARGIN, "the controller kept trusting the certificate")
        reaction = (unsafe - last) * 1e-9
        stall = _stall_s(bag, last, unsafe, plant)
        safe_steps = _first_after(statuses, unsafe, lambda s: _values(s).get("mode") == "safe") is not None
        return _result(
            fault,
            reaction - stall <= limit + MARGIN and safe_steps,
            reaction,
            limit + MARGIN,
            f"certificate unknown {reaction:.2f} s after the last status{_stall_note(stall)}; safe mode "
            f"{'entered' if safe_steps else 'NOT entered'}",
            stall,
        )
    if fault.node == "controller":
        lockstep = plant.get("mode", "lockstep") == "lockstep"
        limit = (
            float(plant.get("lockstep_timeout", 5.0)) + 0.05
            if lockstep
            else float(plant.get("command_timeout", 0.5)) + 0.02
        )
        statuses = _statuses(bag, "plant")
        braking = _first_after(
            statuses, fault_ns or 0, lambda s: s.message.startswith("braking to a stop on its own")
        )
        last = _last_log_time(bag, topics.COMMAND, before_ns=braking) if braking is not None else None
        if braking is None or last is None:
            return _result(fault, False, None, limit + MARGIN, "the plant did not brake on its own")
        reaction = (braking - last) * 1e-9
        stall = _stall_s(bag, last, braking, plant)
        speed_ok, speed_msg = _speed_check(bag, plant, True, sim_time, float(plant.get("brake_accel", -2.0)))
        return _result(
            fault,
            reaction - stall <= limit + MARGIN and speed_ok,
            reaction,
            limit + MARGIN,
            f"plant brakes on its own {reaction:.2f} s after the last command{_stall_note(stall)}; {speed_msg}",
            stall,
        )
    return _result(fault, False, None, None, "no documented safe state for this fault")


def _messages(bag: Path, topic: str) -> list:
    from cert_mppi_ros.data.bag import deserialize, read_bag

    return [deserialize(m.data, m.msgtype) for m in read_bag(bag, [topic])]


def _stamp_seconds(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def params_flush(bag: Path) -> float:
    from cert_mppi_ros.rostools.episode import recorded_parameters

    return float(recorded_parameters(bag).get("recorder", {}).get("flush_period", 0.5))


def _first_mute_ns(bag: Path, fault: Fault) -> int | None:
    """Receive time of the last message of the muted topic (the mute starts right after it)."""
    return _last_log_time(bag, fault.mute) if fault.mute else None


def _speed_check(
    bag: Path, plant: dict[str, Any], applies: bool, fault_time: float, brake: float
) -> tuple[bool, str]:
    """The vehicle never reverses (min speed >= -REVERSE_TOLERANCE), and is at rest (|v| <= AT_REST) at
    the end when the episode left time to brake from its speed at the fault (``v / |brake| + 1.5 s``)."""
    if not applies or not _is_vehicle(plant):
        return True, "no speed to check"
    times, speeds = _speeds(bag)
    if not len(speeds):
        return False, "no plant states recorded"
    minimum, final = float(speeds.min()), float(speeds[-1])
    ok = minimum >= -REVERSE_TOLERANCE
    text = f"speed min {minimum:.3f} m/s, final {final:.3f} m/s at t={times[-1]:.2f} s"
    if not ok:
        text += " (REVERSED)"
    at_fault = float(np.interp(fault_time, times, speeds))
    if times[-1] - fault_time >= abs(at_fault) / abs(brake) + 1.5:
        held = abs(final) <= AT_REST
        ok = ok and held
        text += ", at rest" if held else " (NOT at rest)"
    return ok, text
