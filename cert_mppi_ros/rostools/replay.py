"""Replay regression: feed a bag's recorded inputs to fresh estimator and controller processes in lockstep
and compare their outputs with the recorded ones.

The bag must come from a run whose node parameters are stored in it (``cert-mppi demo`` does that). The
estimator and controller are started with those parameters on a private domain; a driver node publishes,
step by step, ``/clock``, ``/plant/extrinsic``, ``/plant/control_applied`` and ``/plant/odom_measured`` of
each recorded step (the raw recorded bytes), waits for the estimate of that step and, at controller steps,
for the command, before it sends the next one. ``/reference/path`` and ``/certificate/status`` are
replayed as recorded (latched: the first status before step 0, a later change of level before the first
step recorded after it).

Compared per step (absolute tolerances, :class:`Tolerances`): the estimate (state and covariance), the
estimator residual, and the command. A changed model, filter or controller shows up as a failed replay
whose report names the first diverging step with the recorded and replayed values, the largest error
per quantity, and the model and code hashes recorded vs now.

A truncated or damaged bag (a crashed recorder, a cut copy: :attr:`~..data.bag.BagInfo.complete` is
False) or one with fewer replayable plant steps than the recorded episode had (the plant's ``steps`` on
/diagnostics, else the recorded plant ``duration`` x ``rate``; plus the initial step) is replayed as far
as it goes and reported as incomplete: :attr:`ReplayReport.truncated`, never a plain pass.
"""

from __future__ import annotations

import time as wallclock
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.data.bag import BagError, bag_info, deserialize, read_bag
from cert_mppi_ros.plants import get_benchmark
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import (
    array_from_vector,
    covariance_from_odometry,
    ns_to_stamp,
    stamp_to_ns,
    state_from_odometry,
    status_values,
)
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.ros.gate import is_call_stamp
from cert_mppi_ros.rostools.launch import Launch, domain_id_for


@dataclass(frozen=True)
class Tolerances:
    """Absolute tolerances: state [m, rad, m/s], covariance [state units^2], residual (scaled units),
    command [rad, m/s^2]. A replay on the machine that recorded the bag reproduces it to round-off; these
    leave room for another CPU's floating-point summation order."""

    state: float = 1e-6
    covariance: float = 1e-8
    residual: float = 1e-6
    command: float = 1e-5


@dataclass
class Comparison:
    """One compared quantity: how many steps, the largest error, the first step beyond tolerance."""

    name: str
    tolerance: float
    compared: int = 0
    missing: list[float] = field(default_factory=list)  # stamps [s] recorded but not replayed
    max_error: float = 0.0
    max_error_at: float | None = None
    first_failure: tuple[float, list[float], list[float]] | None = None  # (t, recorded, replayed)

    def add(self, stamp_ns: int, recorded: np.ndarray, replayed: np.ndarray) -> None:
        self.compared += 1
        error = (
            float(np.max(np.abs(np.asarray(recorded) - np.asarray(replayed)))) if np.size(recorded) else 0.0
        )
        if not np.isfinite(error):
            error = float("inf")
        if error > self.max_error or self.max_error_at is None:
            self.max_error, self.max_error_at = max(error, self.max_error), stamp_ns * 1e-9
        if error > self.tolerance and self.first_failure is None:
            self.first_failure = (
                stamp_ns * 1e-9,
                np.asarray(recorded).reshape(-1).tolist(),
                np.asarray(replayed).reshape(-1).tolist(),
            )

    @property
    def ok(self) -> bool:
        return self.first_failure is None and not self.missing and self.compared > 0


@dataclass
class ReplayReport:
    """The outcome of :func:`replay_bag`; ``ok`` iff every comparison passed. ``text()`` is the diff."""

    bag: str
    steps: int
    comparisons: list[Comparison]
    hashes: dict[str, tuple[str, str]]  # "node model"/"node code" -> (recorded hash, replayed hash)
    wall_s: float = 0.0
    note: str = ""
    readable_steps: int = 0  # complete plant steps (all inputs) in the bag
    recorded_steps: int | None = None  # plant steps of the recorded episode (None: not known)
    bag_problems: str = ""  # why the bag file is not complete ('' if it is)

    @property
    def matches(self) -> bool:
        """Every replayed step agrees with the recording (says nothing about steps the bag lacks)."""
        return all(c.ok for c in self.comparisons) and not self.note

    @property
    def truncated(self) -> bool:
        """The bag is cut off or damaged, or holds fewer plant steps than the recorded episode had."""
        short = self.recorded_steps is not None and self.readable_steps < self.recorded_steps
        return bool(self.bag_problems) or short

    @property
    def ok(self) -> bool:
        """A pass: every step of a complete bag agrees."""
        return self.matches and not self.truncated

    def text(self) -> str:
        verdict = "FAILED" if not self.matches else "INCOMPLETE BAG" if self.truncated else "PASSED"
        lines = [f"replay of {self.bag}: {self.steps} steps, {verdict} ({self.wall_s:.1f} s)"]
        if self.truncated:
            of = "?" if self.recorded_steps is None else str(self.recorded_steps)
            lines.append(
                f"  bag truncated/incomplete: {self.readable_steps} of {of} recorded plant steps readable"
                + (f"; {self.bag_problems}" if self.bag_problems else "")
                + ("; the replayed steps agree" if self.matches else "")
            )
        if self.note:
            lines.append(f"  {self.note}")
        for node, (recorded, replayed) in sorted(self.hashes.items()):
            same = "same" if recorded == replayed else "CHANGED"
            lines.append(f"  {node} hash: recorded {recorded or '-'}, now {replayed or '-'} ({same})")
        for c in self.comparisons:
            status = "ok" if c.ok else "MISMATCH"
            at = "" if c.max_error_at is None else f" at t={c.max_error_at:.2f} s"
            lines.append(
                f"  {c.name:<22} {status:<8} {c.compared:4d} steps, max |error| {c.max_error:.3g}{at} "
                f"(tolerance {c.tolerance:g})"
            )
            if c.missing:
                shown = ", ".join(f"{t:.2f}" for t in c.missing[:5])
                lines.append(
                    f"      {len(c.missing)} recorded steps not replayed (t = {shown}{', ...' if len(c.missing) > 5 else ''})"
                )
            if c.first_failure is not None:
                t, rec, rep = c.first_failure
                lines.append(f"      first divergence at t={t:.2f} s:")
                lines.append("        recorded " + ", ".join(f"{v:.6g}" for v in rec))
                lines.append("        replayed " + ", ".join(f"{v:.6g}" for v in rep))
        return "\n".join(lines)


@dataclass
class _Step:
    stamp: int
    inputs: dict[str, bytes] = field(default_factory=dict)
    statuses_before: list[bytes] = field(default_factory=list)


# how long the replayed nodes may take to start: the controller compiles its MPPI rollouts first, which
# with an empty compile cache took 55-60 s on a slow 2-core VM (an earlier 60 s limit failed there)
STARTUP_TIMEOUT_S = 300.0


def _load(bag: Path) -> tuple[dict, list[_Step], dict, list[bytes], bytes | None]:
    from cert_mppi_ros.rostools.episode import recorded_parameters

    params = recorded_parameters(bag)
    if not params.get("estimator") or not params.get("controller"):
        raise BagError(
            f"bag {str(bag)!r} holds no node parameters (custom_data {'cert_mppi_ros.params'}); "
            "record it with `cert-mppi demo`"
        )
    inputs = (topics.ODOM_MEASURED, topics.CONTROL_APPLIED, topics.EXTRINSIC)
    outputs = (topics.ESTIMATE, topics.RESIDUAL, topics.COMMAND)
    steps: dict[int, _Step] = {}
    recorded: dict[str, dict[int, Any]] = {t: {} for t in outputs}
    pending_status: list[bytes] = []
    initial_status: list[bytes] = []
    last_level = -1
    path: bytes | None = None
    for m in read_bag(bag, [*inputs, *outputs, topics.REFERENCE_PATH, topics.CERTIFICATE_STATUS]):
        if m.topic == topics.REFERENCE_PATH:
            path = path or m.data
            continue
        if m.topic == topics.CERTIFICATE_STATUS:
            # the monitor latches its first status before the plant starts (the plant waits for its
            # subscribers), so the controller of the recorded run had it before step 0 even when the
            # recorder logged it later; later statuses are replayed before the step recorded after them
            level = _level(m.data)
            if not initial_status:
                initial_status.append(m.data)
                last_level = level
            elif level != last_level:
                pending_status.append(m.data)
                last_level = level
            continue
        msg = deserialize(m.data, m.msgtype)
        stamp = stamp_to_ns(msg.header.stamp)
        if m.topic in inputs:
            step = steps.setdefault(stamp, _Step(stamp))
            if m.topic == topics.ODOM_MEASURED and pending_status:
                step.statuses_before, pending_status = pending_status, []
            step.inputs.setdefault(m.topic, m.data)
        elif stamp not in recorded[m.topic]:
            recorded[m.topic][stamp] = msg
    complete = [steps[s] for s in sorted(steps) if len(steps[s].inputs) == len(inputs)]
    if not complete:
        raise BagError(f"bag {str(bag)!r} holds no complete plant step ({', '.join(inputs)})")
    return params, complete, recorded, initial_status, path


def recorded_episode_steps(bag: Path, params: dict[str, dict[str, Any]]) -> int | None:
    """Plant steps (including step 0) of the recorded episode: the plant's ``steps`` on /diagnostics,
    else ``round(duration * rate) + 1`` from the recorded plant parameters; None if neither is there."""
    planned = None
    for m in read_bag(bag, [topics.DIAGNOSTICS]):
        for s in deserialize(m.data, m.msgtype).status:
            if is_node_status(s.name, "plant"):
                value = next((kv.value for kv in s.values if kv.key == "steps"), None)
                if value is not None and value.isdigit():
                    planned = int(value)
    if planned is not None:
        return planned + 1
    plant = params.get("plant") or {}
    try:
        duration, rate = float(plant["duration"]), float(plant.get("rate", 50.0))
    except (KeyError, TypeError, ValueError):
        return None
    if not (np.isfinite(duration) and np.isfinite(rate) and duration >= 0 and rate > 0):
        return None
    return int(round(duration * rate)) + 1


def _level(data: bytes) -> int:
    level = deserialize(data, "diagnostic_msgs/msg/DiagnosticStatus").level
    return level[0] if isinstance(level, bytes | bytearray) else int(level)


def replay_bag(
    bag: str | Path,
    tolerances: Tolerances | None = None,
    log_dir: str | Path | None = None,
    domain_id: int | None = None,
    step_timeout: float = 10.0,
    max_steps: int | None = None,
) -> ReplayReport:
    """Replay ``bag`` through fresh estimator and controller processes; see the module docstring."""
    from cert_mppi_ros.rostools.probe import Probe

    start = wallclock.monotonic()
    bag = Path(bag)
    tol = tolerances or Tolerances()
    info = bag_info(bag)
    params, steps, recorded, initial_status, path = _load(bag)
    readable_steps, recorded_steps = len(steps), recorded_episode_steps(bag, params)
    if max_steps is not None:
        steps = steps[: int(max_steps)]
    benchmark = params["estimator"].get("benchmark", "bicycle")
    control_dim = get_benchmark(benchmark).control_dim
    plant_rate = float(params["controller"].get("plant_rate", 50.0))
    control_rate = float(params["controller"].get("control_rate", 20.0))
    # autostart: the demo records autostart false (it drives the transitions); the replay's nodes start
    est_params = dict(params["estimator"], use_sim_time=True, autostart=True)
    # the driver is the clock: no stop commands from the wall-clock watchdog while it waits for outputs
    ctl_params = dict(
        params["controller"],
        use_sim_time=True,
        startup_grace=3600.0,
        stale_timeout=3600.0,
        mode="lockstep",
        autostart=True,
    )
    domain = domain_id or domain_id_for(offset=53)
    if log_dir is None:
        import tempfile

        log_dir = tempfile.mkdtemp(prefix=f"cert_mppi_replay_{bag.name}_")
    logs = Path(log_dir)
    cmp_state = Comparison("estimate state", tol.state)
    cmp_cov = Comparison("estimate covariance", tol.covariance)
    cmp_res = Comparison("estimator residual", tol.residual)
    cmp_cmd = Comparison("controller command", tol.command)
    note = ""
    replayed_hashes: dict[str, str] = {}
    with Launch(domain, logs) as launch, Probe(domain, name="replay_driver") as probe:
        estimates = probe.subscribe(topics.ESTIMATE)
        residuals = probe.subscribe(topics.RESIDUAL)
        commands = probe.subscribe(topics.COMMAND)
        diags = probe.subscribe(topics.DIAGNOSTICS)
        pubs = {
            t: probe.publisher(t)
            for t in (
                topics.CLOCK,
                topics.ODOM_MEASURED,
                topics.CONTROL_APPLIED,
                topics.EXTRINSIC,
                topics.REFERENCE_PATH,
                topics.CERTIFICATE_STATUS,
            )
        }
        launch.start("estimator", est_params)
        launch.start("controller", ctl_params)
        ready = probe.spin_until(
            lambda: (
                pubs[topics.ODOM_MEASURED].get_subscription_count() >= 1
                and pubs[topics.EXTRINSIC].get_subscription_count() >= 2
                and pubs[topics.CONTROL_APPLIED].get_subscription_count() >= 1
                and pubs[topics.CLOCK].get_subscription_count() >= 2
            ),
            STARTUP_TIMEOUT_S,
            launch.check_alive,
        )
        if not ready:
            raise ConfigError(
                f"the estimator and controller did not subscribe within {STARTUP_TIMEOUT_S:g} s (logs in {logs})"
            )
        from rosgraph_msgs.msg import Clock

        pubs[topics.CLOCK].publish(Clock(clock=ns_to_stamp(steps[0].stamp)))
        if path is not None:
            pubs[topics.REFERENCE_PATH].publish(path)
        for status in initial_status:
            pubs[topics.CERTIFICATE_STATUS].publish(status)
        # the monitor's heartbeat: the controller treats a status not republished for certificate_timeout
        # as a dead monitor, so the driver republishes the newest recorded status every 0.5 s (wall)
        current = {"status": initial_status[-1] if initial_status else None}

        def heartbeat() -> None:
            if current["status"] is not None:
                pubs[topics.CERTIFICATE_STATUS].publish(current["status"])

        probe.node.create_timer(0.5, heartbeat)
        # wait until the controller has its reference (it builds its tracking controller then) and the
        # recorded certificate status, so the first step is answered as in the recorded run
        expect_ok = str(_level(initial_status[0]) in (0, 1)) if initial_status else "True"

        def controller_ready() -> bool:
            found = [s for _, a in diags for s in a.status if is_node_status(s.name, "controller")]
            values = status_values(found[-1]) if found else {}
            reference = values.get("reference") == "True" or not get_benchmark(benchmark).tracks_path
            return reference and (values.get("certificate_ok") == expect_ok or not initial_status)

        if not probe.spin_until(controller_ready, 120.0, launch.check_alive):
            raise ConfigError(
                f"the controller did not get its reference and certificate status within 120 s (logs in {logs})"
            )
        index_est: dict[int, Any] = {}
        index_res: dict[int, Any] = {}
        index_cmd: dict[int, Any] = {}

        def collect() -> None:
            for box, index in ((estimates, index_est), (residuals, index_res), (commands, index_cmd)):
                while box:
                    _, msg = box.pop(0)
                    index.setdefault(stamp_to_ns(msg.header.stamp), msg)

        for n, step in enumerate(steps):
            for status in step.statuses_before:
                pubs[topics.CERTIFICATE_STATUS].publish(status)
                current["status"] = status
            pubs[topics.CLOCK].publish(Clock(clock=ns_to_stamp(step.stamp)))
            for topic in (topics.EXTRINSIC, topics.CONTROL_APPLIED, topics.ODOM_MEASURED):
                pubs[topic].publish(step.inputs[topic])
            want_command = step.stamp in recorded[topics.COMMAND] and is_call_stamp(
                step.stamp, 1.0 / plant_rate, control_rate
            )
            want_estimate = step.stamp in recorded[topics.ESTIMATE]

            def done(step=step, want_command=want_command, want_estimate=want_estimate) -> bool:
                collect()
                return (not want_estimate or step.stamp in index_est) and (
                    not want_command or step.stamp in index_cmd
                )

            timeout = step_timeout * (3 if n == 0 else 1)
            if not probe.spin_until(done, timeout, launch.check_alive):
                what = "estimate" if want_estimate and step.stamp not in index_est else "command"
                note = f"no replayed {what} for t={step.stamp * 1e-9:.2f} s within {timeout:.0f} s; stopped there"
                break
        probe.spin(0.3)
        collect()
        for _, a in diags:
            for s in a.status:
                for node in ("estimator", "controller"):
                    if not is_node_status(s.name, node):
                        continue
                    for key in ("model_hash", "code_hash"):
                        if key in status_values(s):
                            replayed_hashes[f"{node} {key[:-5]}"] = status_values(s)[key]
    for stamp, rec in sorted(recorded[topics.ESTIMATE].items()):
        if stamp > steps[-1].stamp or stamp < steps[0].stamp:
            continue
        if stamp not in index_est:
            cmp_state.missing.append(stamp * 1e-9)
            continue
        rep = index_est[stamp]
        a, b = state_from_odometry(rec, benchmark), state_from_odometry(rep, benchmark)
        for index in get_benchmark(benchmark).angle_states:
            b[index] = a[index] + (b[index] - a[index] + np.pi) % (2 * np.pi) - np.pi
        cmp_state.add(stamp, a, b)
        cmp_cov.add(stamp, covariance_from_odometry(rec, benchmark), covariance_from_odometry(rep, benchmark))
    for stamp, rec in sorted(recorded[topics.RESIDUAL].items()):
        if steps[0].stamp <= stamp <= steps[-1].stamp and stamp in index_res:
            cmp_res.add(stamp, array_from_vector(rec, 3), array_from_vector(index_res[stamp], 3))
    for stamp, rec in sorted(recorded[topics.COMMAND].items()):
        if not (steps[0].stamp <= stamp <= steps[-1].stamp) or not is_call_stamp(
            stamp, 1.0 / plant_rate, control_rate
        ):
            continue
        if stamp not in index_cmd:
            cmp_cmd.missing.append(stamp * 1e-9)
            continue
        cmp_cmd.add(
            stamp, array_from_vector(rec, control_dim), array_from_vector(index_cmd[stamp], control_dim)
        )
    hashes = {
        f"{node} {key[:-5]}": (recorded_hash(bag, node, key), replayed_hashes.get(f"{node} {key[:-5]}", ""))
        for node in ("estimator", "controller")
        for key in ("model_hash", "code_hash")
    }
    hashes = {k: v for k, v in hashes.items() if v[0] or v[1]}
    comparisons = [cmp_state, cmp_cov, cmp_res, cmp_cmd]
    if max_steps is None:  # the monitor's prediction test, replayed offline over the whole bag
        from cert_mppi_ros.rostools.monitor_replay import replay_monitor_alarm

        alarm = replay_monitor_alarm(bag, params)
        if alarm is not None:
            comparisons.append(alarm)
    return ReplayReport(
        str(bag),
        len(steps),
        comparisons,
        hashes,
        wallclock.monotonic() - start,
        note,
        readable_steps,
        recorded_steps,
        info.problems,
    )


def recorded_hash(bag: Path, node: str, key: str = "model_hash") -> str:
    """The last ``key`` (model_hash, code_hash) a node reported on the bag's /diagnostics ('' if none)."""
    found = ""
    for m in read_bag(bag, [topics.DIAGNOSTICS]):
        for s in deserialize(m.data, m.msgtype).status:
            if is_node_status(s.name, node):
                found = next((kv.value for kv in s.values if kv.key == key), found)
    return found
