"""A bounded CPU load for real-time runs: a busy loop in its own process, pinned to one core.

``cert-mppi demo --mode realtime --cpu-hog`` runs the episode with :func:`cpu_hog` on the last CPU of the
demo's affinity set, so the nodes share the remaining core(s) and whatever the scheduler gives them of the
busy one. The hog ends by itself after ``seconds`` (even if the demo is killed), and at the latest when
the context exits; it reports the CPU time it actually burned, so a run shows that the load was there.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

from cert_mppi_ros.core.errors import ConfigError

_BUSY_LOOP = (
    "import os, sys, time\n"
    "os.sched_setaffinity(0, {int(sys.argv[1])})\n"
    "end = time.monotonic() + float(sys.argv[2])\n"
    "while time.monotonic() < end:\n"
    "    pass\n"
)


def default_hog_cpu() -> int:
    """The last CPU this process may run on (the 'other core' of a 2-core machine)."""
    return max(os.sched_getaffinity(0))


@contextlib.contextmanager
def cpu_hog(seconds: float, cpu: int | None = None) -> Iterator[dict[str, Any]]:
    """Run a busy loop pinned to ``cpu`` (default :func:`default_hog_cpu`) for at most ``seconds`` [s].

    Yields a dict that, once the context has exited, holds ``cpu``, ``bound_s`` (the time bound),
    ``wall_s`` (how long it ran) and ``busy_s`` (its user + system CPU time, from ``wait4``).
    """
    if not (seconds > 0 and seconds < float("inf")):
        raise ConfigError(f"cpu_hog seconds={seconds!r} must be a finite time > 0")
    cpu = default_hog_cpu() if cpu is None else int(cpu)
    if cpu not in os.sched_getaffinity(0):
        raise ConfigError(
            f"cpu_hog cpu={cpu}: not one of this process's CPUs {sorted(os.sched_getaffinity(0))}"
        )
    report: dict[str, Any] = {"cpu": cpu, "bound_s": float(seconds)}
    start = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", _BUSY_LOOP, str(cpu), repr(float(seconds))])
    try:
        yield report
    finally:
        with contextlib.suppress(ProcessLookupError):  # not reaped yet (no poll): the pid is still ours
            os.kill(proc.pid, signal.SIGTERM)
        _, _, usage = os.wait4(proc.pid, 0)
        proc.returncode = 0  # reaped above; keeps Popen's destructor from waiting again
        report["wall_s"] = time.monotonic() - start
        report["busy_s"] = usage.ru_utime + usage.ru_stime
