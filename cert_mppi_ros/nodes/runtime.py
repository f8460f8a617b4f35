"""``main()`` plumbing shared by the node executables.

``run_node(factory, prog, description, specs, argv)``: ``--help`` prints the description and parameter
table without starting ROS; otherwise rclpy is initialized with the command line (so ``--ros-args -p``
and ``--params-file`` work), the node spins on a single-threaded executor, and SIGINT/SIGTERM end the
spin loop so the node's ``close()`` runs (the recorder finalizes its bag there) before ``rclpy.shutdown()``
(rclpy 7.1 / Jazzy: try/finally, not ``with rclpy.init()``). Exit status 0, or 2 with the message for an
invalid configuration.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

from ..core.errors import CertMppiError
from .params import ParamSpec, help_text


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

    stopping = {"signal": None}

    def _stop(signum: int, frame: object) -> None:
        del frame
        stopping["signal"] = signum

    rclpy.init(args=[prog, *argv], signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    status = 0
    try:
        node = factory()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while stopping["signal"] is None and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
            if getattr(node, "done", False):
                break
    except CertMppiError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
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
