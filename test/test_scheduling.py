"""Real-time scheduling of a process's threads (cert_mppi_ros.core.scheduling; issue 17, item 4)."""

from __future__ import annotations

import os
import threading

import pytest

from cert_mppi_ros.core import scheduling
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.core.scheduling import apply_scheduling, check_scheduling, current_scheduling

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling calls")


class _Sleeper:
    """A thread that waits until released; its native id is ``tid``."""

    def __enter__(self) -> _Sleeper:
        self.release = threading.Event()
        ready = threading.Event()
        box: dict[str, int] = {}

        def run() -> None:
            box["tid"] = threading.get_native_id()
            ready.set()
            self.release.wait(30)

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(5)
        self.tid = box["tid"]
        return self

    def __exit__(self, *exc: object) -> None:
        self.release.set()
        self.thread.join(5)


def test_bad_requests_are_refused_naming_the_field():
    with pytest.raises(ConfigError, match="thread_priority=100"):
        check_scheduling(100, ())
    with pytest.raises(ConfigError, match="thread_priority=-1"):
        check_scheduling(-1, ())
    with pytest.raises(ConfigError, match="thread_priority=True"):
        check_scheduling(True, ())
    with pytest.raises(ConfigError, match=r"cpu_affinity=\[-1\]"):
        check_scheduling(0, [-1])
    missing = max(os.sched_getaffinity(0)) + 1000
    with pytest.raises(ConfigError, match=rf"cpu_affinity=\[{missing}\]: CPUs \[{missing}\] are not among"):
        check_scheduling(0, [missing])
    assert check_scheduling(5, [0, 0]) == (5, (0,))


def test_the_normal_policy_changes_nothing():
    with _Sleeper() as sleeper:
        before = current_scheduling(sleeper.tid)
        report = apply_scheduling(0, (), threads=[sleeper.tid])
        assert report.ok and report.threads == 0 and report.applied == "normal"
        assert current_scheduling(sleeper.tid) == before


def test_priority_and_cpus_reach_every_given_thread_or_nothing_changes():
    cpu = min(os.sched_getaffinity(0))
    with _Sleeper() as first, _Sleeper() as second:
        report = apply_scheduling(1, [cpu], threads=[first.tid, second.tid])
        if report.ok:
            assert report.threads == 2 and report.applied == f"SCHED_FIFO 1, CPUs [{cpu}]"
            for tid in (first.tid, second.tid):
                assert os.sched_getscheduler(tid) == os.SCHED_FIFO
                assert os.sched_getparam(tid).sched_priority == 1
                assert os.sched_getaffinity(tid) == {cpu}
                assert current_scheduling(tid).startswith("SCHED_FIFO 1")
        else:  # no CAP_SYS_NICE here: refused with the reason, nothing changed
            assert "not applied" in report.error and "ulimit -r" in report.error
            assert report.applied == "" and report.threads == 0
            for tid in (first.tid, second.tid):
                assert os.sched_getscheduler(tid) == os.SCHED_OTHER


def test_a_refusal_part_way_rolls_back_the_threads_already_changed(monkeypatch):
    real = os.sched_setaffinity
    calls: list[int] = []

    def refuse_the_second(tid: int, cpus: object) -> None:
        calls.append(tid)
        if len(calls) == 2:
            raise PermissionError(1, "Operation not permitted")
        real(tid, cpus)

    monkeypatch.setattr(scheduling.os, "sched_setaffinity", refuse_the_second)
    cpu = min(os.sched_getaffinity(0))
    with _Sleeper() as first, _Sleeper() as second:
        before = os.sched_getaffinity(first.tid)
        report = apply_scheduling(0, [cpu], threads=[first.tid, second.tid])
        assert not report.ok and report.threads == 0
        assert report.error == f"normal, CPUs [{cpu}] not applied: Operation not permitted"
        assert calls[:2] == [first.tid, second.tid]
        assert os.sched_getaffinity(first.tid) == before  # rolled back (the third call)
        assert calls[2] == first.tid


def test_a_thread_that_ended_meanwhile_is_skipped():
    with _Sleeper() as sleeper:
        gone = sleeper.tid
    sleeper.thread.join(5)
    cpu = min(os.sched_getaffinity(0))
    with _Sleeper() as alive:
        report = apply_scheduling(0, [cpu], threads=[gone, alive.tid])
        assert report.ok and report.threads == 1
        assert os.sched_getaffinity(alive.tid) == {cpu}


def test_freeze_heap_collects_then_keeps_the_survivors_out_of_later_collections():
    import gc

    from cert_mppi_ros.core.scheduling import freeze_heap

    class Cycle:
        pass

    survivors = [Cycle() for _ in range(1000)]
    for a, b in zip(survivors, survivors[1:] + survivors[:1], strict=True):
        a.next = b  # a reference cycle that stays alive
    garbage = Cycle()
    garbage.me = garbage
    witness = __import__("weakref").ref(garbage)
    del garbage
    try:
        frozen, elapsed = freeze_heap()
        assert witness() is None  # the garbage cycle was collected before freezing
        assert frozen == gc.get_freeze_count() >= len(survivors) and elapsed >= 0.0
        assert not any(o is survivors[0] for o in gc.get_objects(2))  # out of the collected generations
        again, _ = freeze_heap()  # a second freeze (a re-activation) starts from an unfrozen heap
        assert again >= len(survivors)
    finally:
        gc.unfreeze()
