"""A burst of warnings (one per input message) must not cost a node its rate: the log lines and the
/diagnostics publications it causes are rate-limited before rclpy's caller lookup (ros/runtime.LogThrottle,
ros/diagnostics.DiagnosticsReporter). Fake nodes, no ROS graph."""

from __future__ import annotations

import pytest

from cert_mppi_ros.ros import diagnostics, runtime


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class FakeLogger:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def warning(self, message: str) -> None:
        self.lines.append(("warning", message))

    def error(self, message: str) -> None:
        self.lines.append(("error", message))


class FakePublisher:
    def __init__(self) -> None:
        self.sent: list = []

    def publish(self, msg) -> None:
        self.sent.append(msg)


class FakeNode:
    def __init__(self) -> None:
        self.logger = FakeLogger()
        self.publisher = FakePublisher()

    def get_logger(self) -> FakeLogger:
        return self.logger

    def get_name(self) -> str:
        return "estimator"

    def get_fully_qualified_name(self) -> str:
        return "/estimator"

    def create_publisher(self, *args, **kwargs) -> FakePublisher:
        return self.publisher

    def create_timer(self, *args, **kwargs) -> None:
        return None

    def get_clock(self):
        from rclpy.clock import Clock, ClockType

        return Clock(clock_type=ClockType.STEADY_TIME)


@pytest.fixture
def clock(monkeypatch) -> FakeClock:
    fake = FakeClock()
    monkeypatch.setattr(runtime.wallclock, "monotonic", fake)
    return fake


def test_one_line_per_key_and_period_and_the_next_says_how_many_were_held_back(clock):
    node = FakeNode()
    logs = runtime.LogThrottle(node, period=1.0)
    assert logs.log("gap", "gap 1")
    for k in range(2, 6):
        clock.t += 0.1
        assert not logs.log("gap", f"gap {k}")
    assert logs.log("reinit", "reinit 1", "error")  # another key is not held back by "gap"
    clock.t += 0.65  # 1.05 s after the first gap line
    assert logs.log("gap", "gap 6")
    assert node.logger.lines == [
        ("warning", "gap 1"),
        ("error", "reinit 1"),
        ("warning", "gap 6 (4 more like this in the last 1.1 s not logged)"),
    ]
    with pytest.raises(ValueError, match="period=-1"):
        runtime.LogThrottle(node, period=-1)
    with pytest.raises(ValueError, match="severity='fatal'"):
        logs.log("gap", "gap 7", "fatal")


def test_status_messages_at_one_level_go_out_at_10_hz_and_the_newest_is_not_lost(clock):
    node = FakeNode()
    diag = diagnostics.DiagnosticsReporter(node, "filter")
    sent = node.publisher.sent

    def last_message() -> str:
        return sent[-1].status[0].message

    diag.report("WARN", "gap 1")  # a level change: at once
    assert len(sent) == 1 and last_message() == "gap 1"
    clock.t += 0.02
    diag.report("WARN", "gap 2")  # same level, new message, 20 ms later: held back
    clock.t += 0.02
    diag.report("WARN", "gap 3")
    assert len(sent) == 1
    clock.t += 0.02
    diag.update(steps=3)  # still within 0.1 s
    assert len(sent) == 1
    clock.t += 0.05
    diag.update(steps=4)  # 0.11 s after the last publication: the newest message goes out with it
    assert len(sent) == 2 and last_message() == "gap 3"
    diag.update(steps=5)  # nothing new: the periodic timer's
    assert len(sent) == 2
    diag.report("OK", "filtering")  # a level change is never held back
    assert len(sent) == 3 and last_message() == "filtering"
