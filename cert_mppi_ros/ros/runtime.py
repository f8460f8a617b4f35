"""``main()`` plumbing shared by the node executables.

``run_node(factory, prog, description, specs, argv)``: ``--help`` prints the description and parameter
table without starting ROS; otherwise rclpy is initialized with the command line (so ``--ros-args -p``
and ``--params-file`` work), the node spins on a single-threaded executor, and SIGINT/SIGTERM end the
spin loop so the node's ``close()`` runs (the recorder finalizes its bag there) before ``rclpy.shutdown()``
(rclpy 7.1 / Jazzy: try/finally, not ``with rclpy.init()``). Exit status 0, or 2 with a one-line message
for an invalid configuration (a parameter out of range, a params file that is missing or not YAML).

A node never dies on a callback: an exception raised in any callback (a subscription, a timer) is caught
here, counted, logged on ``/rosout`` and reported as ERROR on ``/diagnostics`` (status
``<node>: runtime``), and the node's ``on_callback_error(exc)`` hook runs (the controller publishes its
stop command there); the node spins on. The same status warns about parameters the node does not declare
(a typo such as ``sampels`` is ignored by ROS) and about params files with no section for this node.

Managed (lifecycle) nodes (:class:`~cert_mppi_ros.ros.managed.ManagedNode`): right after construction
the runtime calls ``start_lifecycle()`` (with the ``autostart`` parameter, default true: configure, then
activate; ``autostart:=false``: the node waits in ``unconfigured`` for a lifecycle manager), and before
``close()`` the ``shutdown`` transition (``finish_lifecycle()``). The ``<node>: runtime`` status carries
the lifecycle state (``lifecycle_state``) and is republished at every transition: ERROR while the last
transition failed (e.g. a configure that cannot load the model: the node stays up, ``unconfigured``, and
a later configure retries), the state in the message when the node is not active.
"""

from __future__ import annotations

import signal
import sys
import time as wallclock
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from cert_mppi_ros.core.errors import CertMppiError
from cert_mppi_ros.ros.params import ParamSpec, help_text, params_file_warnings, unknown_parameters


def wants_help(argv: Sequence[str]) -> bool:
    """True when ``-h``/``--help`` appears before any ``--ros-args``."""
    ours = list(argv)
    if "--ros-args" in ours:
        ours = ours[: ours.index("--ros-args")]
    return any(a in ("-h", "--help") for a in ours)


def run_node(
    factory: Callable[[], Any],
    prog: str,
    description: str,
    specs: Sequence[ParamSpec],
    argv: Sequence[str] | None = None,
) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if wants_help(argv):
        sys.stdout.write(help_text(prog, description, specs))
        return 0
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stopping: dict[str, int | None] = {"signal": None}

    def _stop(signum: int, frame: object) -> None:
        del frame
        stopping["signal"] = signum

    for problem in params_file_problems(argv):
        print(f"{prog}: error: {problem}", file=sys.stderr)
        return 2
    try:
        rclpy.init(args=[prog, *argv], signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl refuses the command line (e.g. a malformed --ros-args)
        print(f"{prog}: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    status = 0
    try:
        node = factory()
        from cert_mppi_ros.ros.managed import ManagedNode

        managed = isinstance(node, ManagedNode)
        health = RuntimeHealth(node, specs, argv, announce=not managed)
        if managed:  # the first status comes with the first lifecycle state
            # the heap is frozen after configure, the scheduling applied at activation: configure
            # (which may compile, in child processes that would inherit a real-time policy) runs at
            # the normal policy
            node.add_lifecycle_listener(health.lifecycle_changed)
            node.start_lifecycle()
        else:
            health.enter_loop()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while stopping["signal"] is None and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.05)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except Exception as exc:  # a callback raised: report, count, keep the node alive
                health.callback_failed(exc)
            if getattr(node, "done", False):
                break
    except CertMppiError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            finish = getattr(node, "finish_lifecycle", None)
            if finish is not None:
                finish()  # the shutdown transition: hooks run (from active: deactivate first)
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # report, but still shut down cleanly
                    print(f"{prog}: error while closing: {exc}", file=sys.stderr)
                    status = status or 1
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status


def params_file_problems(argv: Sequence[str]) -> list[str]:
    """One line per ``--params-file`` argument that is missing or not valid YAML (rcl would abort)."""
    import yaml

    problems = []
    for file in _params_files(argv):
        try:
            with open(file, encoding="utf8") as handle:
                yaml.safe_load(handle)
        except OSError as exc:
            problems.append(f"params file {file!r}: {exc.strerror or exc}")
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            problems.append(f"params file {file!r} is not valid YAML{where}: {getattr(exc, 'problem', exc)}")
    return problems


def _params_files(argv: Sequence[str]) -> list[str]:
    args = list(argv)
    return [args[i + 1] for i, a in enumerate(args[:-1]) if a == "--params-file"]


def _value(node: Any, name: str, default: Any) -> Any:
    """A declared parameter's value; ``default`` for one declared without a value (an empty array)."""
    from rclpy.exceptions import ParameterUninitializedException

    try:
        value = node.get_parameter(name).value
    except ParameterUninitializedException:
        return default
    return default if value is None else value


class RuntimeHealth:
    """The ``<node>: runtime`` status on ``/diagnostics``: callback errors and ignored parameters.

    Republished every second (volatile topic: late subscribers see it too) and, with ``announce``, at
    once; ERROR for a callback error in the last 10 s or a failed lifecycle transition, WARN while
    unknown parameters are set, else OK.
    """

    def __init__(
        self, node: Any, specs: Sequence[ParamSpec], argv: Sequence[str], announce: bool = True
    ) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from cert_mppi_ros.ros import qos, topics

        self.node = node
        self.errors = 0
        self.dropped_clock = 0
        self.last_error = ""
        self.last_error_wall = -1e9
        self.scheduling: str | None = None  # set by apply_scheduling: what the threads run with
        self.scheduling_error = ""  # why the requested scheduling was refused
        self.frozen_objects, self.freeze_ms = 0, 0.0  # set by enter_loop
        self._state = ""  # a managed node's lifecycle state at the last transition
        self._requested: tuple[int, tuple[int, ...]] | None = None
        if node.has_parameter("thread_priority"):  # refuse a bad request at start-up, not at activation
            from cert_mppi_ros.core.scheduling import check_scheduling

            self._requested = check_scheduling(
                int(_value(node, "thread_priority", 0)), [int(c) for c in _value(node, "cpu_affinity", [])]
            )
        self.warnings = unknown_parameters(node, specs)
        self.warnings += params_file_warnings(_params_files(argv), node.get_name(), node.get_namespace())
        for line in self.warnings:
            node.get_logger().warning(line)
        self.publisher = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DIAGNOSTICS)
        self._array = DiagnosticArray
        wall_timer(node, 1.0, self.publish)
        if announce:
            self.publish()

    def lifecycle_changed(self) -> None:
        """After every transition of a managed node: the heap freeze once configure has built everything
        (into ``inactive``, not from ``active``), before activation creates the subscriptions, so that no
        input waits on it; the scheduling at activation; then the status with the new state."""
        state = self.node.lifecycle_state
        previous, self._state = self._state, state
        if state == "inactive" and previous != "active":
            self.freeze_heap()
        if state == "active" and previous != "active":
            self.apply_scheduling()
        self.publish()

    def enter_loop(self) -> None:
        """An unmanaged node's start: the heap freeze, then the scheduling."""
        self.freeze_heap()
        self.apply_scheduling()
        self.publish()

    def freeze_heap(self) -> None:
        """:func:`~cert_mppi_ros.core.scheduling.freeze_heap`: no full collection of what start-up built
        stalls a callback later."""
        from cert_mppi_ros.core.scheduling import freeze_heap

        self.frozen_objects, self.freeze_ms = freeze_heap()

    def apply_scheduling(self) -> None:
        """Apply the node's ``thread_priority`` / ``cpu_affinity`` (:data:`SCHEDULING_SPECS`) to all its
        threads, once: the result is this status's ``scheduling``; a refusal its ``scheduling_error`` and a
        warning (WARN)."""
        if self.scheduling is not None or self._requested is None:
            return
        from cert_mppi_ros.core.scheduling import apply_scheduling, current_scheduling

        priority, cpus = self._requested
        report = apply_scheduling(priority, cpus)
        self.scheduling = report.applied or current_scheduling()
        self.scheduling_error = report.error
        if report.error:
            self.warnings.append(report.error)
            self.node.get_logger().warning(report.error)
        elif priority or cpus:
            self.node.get_logger().info(f"scheduling: {report.applied} on {report.threads} threads")

    def callback_failed(self, exc: BaseException) -> None:
        """Count and report ``exc`` raised by a callback; run the node's ``on_callback_error`` hook.

        An exception inside rclpy's own time source (a malformed ``/clock``, e.g. a negative time) is a
        dropped input, not a fault of the node: counted as ``dropped_clock``, no hook."""
        frames = traceback.extract_tb(exc.__traceback__) if exc.__traceback__ else []
        if any(f.filename.replace("\\", "/").endswith("rclpy/time_source.py") for f in frames[-3:]):
            self.dropped_clock += 1
            self.node.get_logger().warning(
                f"dropped a malformed /clock message: {exc} ({self.dropped_clock} so far)",
                throttle_duration_sec=1.0,
            )
            return
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {str(exc)[:300]}"
        self.last_error_wall = wallclock.monotonic()
        where = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
        at = f" at {where[0].filename.rsplit('/', 1)[-1]}:{where[0].lineno}" if where else ""
        self.node.get_logger().error(f"callback raised {self.last_error}{at} ({self.errors} so far)")
        hook = getattr(self.node, "on_callback_error", None)
        if hook is not None:
            try:
                hook(exc)
            except Exception as again:  # the hook itself must not take the node down
                self.node.get_logger().error(f"on_callback_error raised {type(again).__name__}: {again}")
        self.publish()

    def publish(self) -> None:
        from cert_mppi_ros.ros.conversions import make_status

        values: dict[str, object] = {"callback_errors": self.errors}
        if self.dropped_clock:
            values["dropped_clock"] = self.dropped_clock
        if self.scheduling is not None:
            values["scheduling"] = self.scheduling
        if self.scheduling_error:
            values["scheduling_error"] = self.scheduling_error
        if self.frozen_objects:
            values["frozen_objects"] = self.frozen_objects
            values["freeze_ms"] = round(self.freeze_ms, 1)
        if self.last_error:
            values["last_error"] = self.last_error
        state = getattr(self.node, "lifecycle_state", None)  # managed nodes only
        failed = getattr(self.node, "lifecycle_error", "") if state is not None else ""
        if state is not None:
            values["lifecycle_state"] = state
        if failed:
            values["lifecycle_error"] = failed
        if wallclock.monotonic() - self.last_error_wall < 10.0:
            level, message = "ERROR", f"callback raised {self.last_error} ({self.errors} in all)"
        elif failed:
            level, message = "ERROR", f"{state}: {failed}"
        elif self.warnings:
            level, message = "WARN", "; ".join(self.warnings)
        else:
            level, message = (
                "OK",
                "running" if not self.errors else f"{self.errors} callback errors (none recent)",
            )
        if state is not None and state != "active" and not failed:
            message = f"{state} (lifecycle)" + ("" if message == "running" else f"; {message}")
        if self.warnings:
            values["ignored"] = "; ".join(self.warnings)
        array = self._array()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = [
            make_status(
                f"{self.node.get_name()}: runtime",
                level,
                message,
                values,
                self.node.get_fully_qualified_name(),
            )
        ]
        self.publisher.publish(array)


class LogThrottle:
    """At most one log line per ``key`` every ``period`` s, decided before rclpy sees the line.

    rclpy's own ``throttle_duration_sec`` filter runs after the logger has looked up its caller
    (``inspect.getframeinfo``, which reads the source file: 4-30 ms per call on a slow 2-core VM), so a
    burst of warnings (one per input message: measurement gaps, refused inputs) still costs that much per
    message and can starve the node it reports on. Here the check is a dictionary lookup; the lines
    held back are counted and the next line logged for the key says how many there were.

    ``log(key, message, severity)``: severity ``"info"``, ``"warning"`` or ``"error"``; True if logged.
    """

    def __init__(self, node: Any, period: float = 1.0) -> None:
        if not period >= 0.0:
            raise ValueError(f"period={period!r} must be >= 0 s")
        self.node = node
        self.period = float(period)
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    SEVERITIES = ("info", "warning", "error")

    def log(self, key: str, message: str, severity: str = "warning") -> bool:
        if severity not in self.SEVERITIES:
            raise ValueError(f"severity={severity!r} is not one of {self.SEVERITIES}")
        now = wallclock.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1
            return False
        self._last[key] = now
        held = self.suppressed.pop(key, 0)
        if held and last is not None:
            message += f" ({held} more like this in the last {now - last:.1f} s not logged)"
        getattr(self.node.get_logger(), severity)(message)
        return True


def wall_timer(node: Any, period: float, callback: Callable[[], None]) -> Any:
    """A timer on the steady (wall) clock: it fires even when ``use_sim_time`` is on and /clock stands still
    (watchdogs, diagnostics, flushing must not wait for simulated time)."""
    from rclpy.clock import Clock, ClockType

    return node.create_timer(period, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def code_hash(*modules: str) -> str:
    """sha256 over the source files of ``modules`` (package names include every .py below them): reported
    on /diagnostics so a replay diff can say whether the code that produced a bag has changed."""
    import hashlib
    import importlib.util
    from pathlib import Path

    digest = hashlib.sha256()
    for name in modules:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            continue
        origin = Path(spec.origin)
        files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
        for file in files:
            digest.update(file.name.encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()
