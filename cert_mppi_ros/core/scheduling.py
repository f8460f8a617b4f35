"""Real-time scheduling of a node process: a SCHED_FIFO priority and a CPU set for all its threads.

A control loop that must keep its period on a loaded machine needs the scheduler's help: a fixed
real-time priority (``SCHED_FIFO``), so that a busy process of normal priority cannot delay it, and
optionally a CPU set. This is what ros2_control's ``thread_priority`` / ``cpu_affinity`` do for its
control thread. Here the setting is applied to *every* thread of the process that exists when it is
called (the executor's thread and the middleware's receive threads); threads created later inherit it.

``SCHED_RESET_ON_FORK`` is not used: it would also keep threads created later (the DDS threads of a
new subscription) at normal priority. A child *process* started later (a compiler worker) inherits the
policy, which is why the nodes apply it at activation, after their configure has compiled what it
compiles; the ``multiprocessing`` children alive at that moment (the MPPI rollout workers of
``workers > 1``) are given it with the process.

Needs ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at least the priority (``ulimit -r``; on a ROS
machine usually ``/etc/security/limits.d``). Without it :func:`apply_scheduling` changes nothing and
says why in its report; the node publishes that as WARN, and ``cert-mppi demo`` counts it as a
degradation, so a run that asked for real-time scheduling and did not get it is never reported clean.
Linux only (``os.sched_setscheduler``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

from cert_mppi_ros.core.errors import ConfigError

MAX_PRIORITY = 99  # SCHED_FIFO priorities on Linux are 1..99


@dataclass(frozen=True)
class SchedulingReport:
    """What :func:`apply_scheduling` did.

    ``requested`` and ``applied`` are one-line descriptions (e.g. ``"SCHED_FIFO 50, CPUs [0]"``);
    ``applied`` is empty and ``error`` says why when nothing was changed; ``threads`` is the number of
    threads changed.
    """

    requested: str
    applied: str
    threads: int
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


def describe(priority: int, cpus: Iterable[int]) -> str:
    """``"SCHED_FIFO 50, CPUs [0]"``, ``"normal"``, ``"normal, CPUs [1]"``."""
    cpus = sorted(cpus)
    policy = f"SCHED_FIFO {priority}" if priority > 0 else "normal"
    return policy + (f", CPUs {cpus}" if cpus else "")


def check_scheduling(priority: int, cpus: Iterable[int]) -> tuple[int, tuple[int, ...]]:
    """Validate the request; raise :class:`ConfigError` naming the field and value."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= MAX_PRIORITY:
        raise ConfigError(
            f"thread_priority={priority!r} must be an integer in [0, {MAX_PRIORITY}] (0: normal)"
        )
    cpus = tuple(cpus)
    if any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in cpus):
        raise ConfigError(f"cpu_affinity={list(cpus)!r} must list CPU numbers >= 0")
    if cpus and not hasattr(os, "sched_getaffinity"):
        raise ConfigError("cpu_affinity is set but this platform has no CPU affinity (Linux only)")
    if cpus:
        allowed = os.sched_getaffinity(0)
        outside = sorted(set(cpus) - allowed)
        if outside:
            raise ConfigError(
                f"cpu_affinity={sorted(set(cpus))}: CPUs {outside} are not among this process's CPUs "
                f"{sorted(allowed)}"
            )
    return priority, tuple(sorted(set(cpus)))


def process_threads(pid: int | None = None) -> list[int]:
    """The thread ids of process ``pid`` (default: this one; ``/proc/<pid>/task``). Where that is
    missing: this thread only (0), or the process's main thread (``pid``)."""
    try:
        return sorted(int(name) for name in os.listdir(f"/proc/{'self' if pid is None else pid}/task"))
    except OSError:
        return [0 if pid is None else pid]


def family_threads() -> list[int]:
    """The threads of this process and of its ``multiprocessing`` children (the MPPI rollout workers)."""
    import multiprocessing

    tids = process_threads()
    for child in multiprocessing.active_children():
        if child.pid is not None:
            tids += process_threads(child.pid)
    return tids


def apply_scheduling(
    priority: int, cpus: Iterable[int] = (), threads: Iterable[int] | None = None
) -> SchedulingReport:
    """Give every thread of this process and its worker processes (:func:`family_threads`; or
    ``threads``) SCHED_FIFO ``priority`` and the CPU set ``cpus``.

    ``priority`` 0 keeps the normal policy; empty ``cpus`` keeps the CPU set. Raises
    :class:`ConfigError` for an invalid request; a request the system refuses (no permission, no such
    call) changes nothing and is returned with ``error`` set.
    """
    priority, cpus = check_scheduling(priority, cpus)
    requested = describe(priority, cpus)
    if priority == 0 and not cpus:
        return SchedulingReport(requested, requested, 0)
    if priority and not hasattr(os, "sched_setscheduler"):
        return SchedulingReport(requested, "", 0, "this platform has no SCHED_FIFO (Linux only)")
    tids = family_threads() if threads is None else list(threads)
    changed = 0
    previous: list[tuple[int, int, int, set[int] | None]] = []
    try:
        for tid in tids:
            try:
                old = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
                old_cpus = os.sched_getaffinity(tid) if cpus else None
                if priority:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
                if cpus:
                    os.sched_setaffinity(tid, cpus)
            except ProcessLookupError:  # the thread ended meanwhile
                continue
            previous.append((tid, *old, old_cpus))
            changed += 1
    except OSError as exc:
        for tid, policy, old_priority, old_cpus in previous:  # all or nothing
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(old_priority))
                if old_cpus is not None:
                    os.sched_setaffinity(tid, old_cpus)
            except OSError:
                pass
        why = exc.strerror or str(exc)
        hint = (
            " (SCHED_FIFO needs CAP_SYS_NICE or an RLIMIT_RTPRIO >= the priority: ulimit -r)"
            if priority and exc.errno == 1
            else ""
        )
        return SchedulingReport(requested, "", 0, f"{requested} not applied: {why}{hint}")
    return SchedulingReport(requested, requested, changed)


def current_scheduling(tid: int = 0) -> str:
    """The policy, priority and CPU set of thread ``tid`` (0: this one), as :func:`describe` writes it."""
    policy = os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    priority = os.sched_getparam(tid).sched_priority if policy == getattr(os, "SCHED_FIFO", -1) else 0
    cpus = os.sched_getaffinity(tid)
    every = set(range(os.cpu_count() or 1))
    return describe(priority, () if cpus == every else cpus)


def freeze_heap() -> tuple[int, float]:
    """Collect garbage once, then move every object alive to the collector's permanent generation.

    A node that has just loaded (and compiled) its models holds about half a million objects; Python's
    next full collection then walks them all, in whichever callback happens to trigger it: 380-480 ms
    measured here, a stall of the controller 0.6 s into a real-time run. Done once before the loop, later
    collections scan only what the loop allocates (``gc.freeze``). An earlier freeze is undone first, so
    a node that is configured again (lifecycle) does not keep the garbage of the last configuration.
    Returns (objects frozen, milliseconds the collection took).
    """
    import gc
    import time

    gc.unfreeze()
    start = time.perf_counter()
    gc.collect()
    elapsed = (time.perf_counter() - start) * 1e3
    gc.freeze()
    return gc.get_freeze_count(), elapsed
