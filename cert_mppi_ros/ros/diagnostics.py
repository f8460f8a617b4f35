"""The ``/diagnostics`` reporter every node uses: a current status plus counted drop reasons.

``report(level, message, **values)`` sets the node's status (published at once when the level changes,
at most 10 times a second when only the message does, else every ``period`` seconds, 1 s by default);
``drop(reason)`` counts a refused message and reports it as WARN with the reason, so a malformed input is
visible on ``/diagnostics`` while the node carries on. Log lines go through a
:class:`~cert_mppi_ros.ros.runtime.LogThrottle` (one per kind per second).

Names follow diagnostic_updater: ``"<node>: <task>"`` (:data:`TASKS`: ``controller: tracking``,
``estimator: filter``, ``plant: simulation``, ``recorder: recording``, ``certificate_monitor: certificate``,
and every node's ``<node>: runtime``); the ``hardware_id`` is the node's fully qualified name
(``/car1/controller`` under ``-r __ns:=/car1``), which tells two vehicles' statuses apart. Bags recorded
before these names (``cert_mppi_ros/<node>``) are still read: :func:`is_node_status`.
"""

from __future__ import annotations

import time as wallclock
from collections import Counter
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray

from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import make_status
from cert_mppi_ros.ros.runtime import LogThrottle, wall_timer

TASKS = {
    "plant": "simulation",
    "estimator": "filter",
    "controller": "tracking",
    "certificate_monitor": "certificate",
    "recorder": "recording",
    "exciter": "excitation",
}
LEGACY_PREFIX = "cert_mppi_ros/"  # the status names of bags recorded before "<node>: <task>"


def status_name(node_name: str, task: str) -> str:
    """The ``/diagnostics`` status name of ``task`` on node ``node_name``: ``"<node>: <task>"``."""
    return f"{node_name}: {task}"


def is_node_status(name: str, node_name: str) -> bool:
    """Whether status ``name`` is the main status of node ``node_name`` (``"<node>: <task>"`` for a task
    of :data:`TASKS`, or the legacy ``cert_mppi_ros/<node>`` of older bags)."""
    if name == LEGACY_PREFIX + node_name:
        return True
    head, sep, task = name.partition(": ")
    return bool(sep) and head == node_name and task in TASKS.values()


def hardware_id(node: Any) -> str:
    """A node's fully qualified name (namespace included): the ``hardware_id`` of its statuses."""
    return node.get_fully_qualified_name()


class DiagnosticsReporter:
    """Publish ``diagnostic_msgs/DiagnosticArray`` for one node: status ``"<node>: <task>"``."""

    def __init__(self, node: Any, task: str, period: float = 1.0) -> None:
        self.node = node
        self.name = status_name(node.get_name(), task)
        self.hardware_id = hardware_id(node)
        self.publisher = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, qos.DIAGNOSTICS)
        self.level = "OK"
        self.message = "starting"
        self.values: dict[str, Any] = {}
        self.drops: Counter = Counter()
        self.last_drop = ""
        self._last_drop_wall = 0.0
        self._last_publish_wall = -1e9
        self._pending = False  # a status message not published yet (held back by the 10 Hz limit)
        self.logs = LogThrottle(node)  # one line per second per kind; the node's other warnings use it too
        self.timer = wall_timer(node, period, self.publish)

    def report(self, level: str, message: str, **values: Any) -> None:
        """Set the status; publish now if the level changed, or if the message changed and the last
        publication is 0.1 s old. A burst of new messages at one level goes out at 10 Hz, the newest with
        the next ``update``, ``report`` or period: a DiagnosticArray per input message (a warning per
        measurement gap, say) would cost the node its rate."""
        changed_level = level != self.level
        changed = changed_level or message != self.message
        self.level, self.message = level, message
        self.values.update(values)
        self._pending = self._pending or changed
        if changed_level or (self._pending and wallclock.monotonic() - self._last_publish_wall >= 0.1):
            self.publish()

    def update(self, **values: Any) -> None:
        """Update key-values without changing the level (published with the next period, or now if a
        message change is still unpublished and the last publication is 0.1 s old)."""
        self.values.update(values)
        if self._pending and wallclock.monotonic() - self._last_publish_wall >= 0.1:
            self.publish()

    def drop(self, kind: str, reason: str) -> None:
        """Count a refused input of ``kind`` and publish the reason (at most 10 times a second)."""
        self.drops[kind] += 1
        reason = reason if len(reason) <= 240 else reason[:240] + "..."  # a 64 KB frame_id floods nothing
        self.last_drop = reason
        self.logs.log("dropped input", f"dropped input: {reason}")
        now = wallclock.monotonic()
        if now - self._last_drop_wall > 0.1:
            self._last_drop_wall = now
            self.publish(extra_level="WARN", extra_message=f"dropped input: {reason}")

    def publish(self, extra_level: str | None = None, extra_message: str | None = None) -> None:
        values = dict(self.values)
        values.update({f"dropped_{k}": v for k, v in sorted(self.drops.items())})
        if self.last_drop:
            values["last_drop"] = self.last_drop
        level, message = self.level, self.message
        if extra_level is not None and _rank(extra_level) > _rank(level):
            level, message = extra_level, extra_message or message
        self._last_publish_wall = wallclock.monotonic()
        self._pending = False
        array = DiagnosticArray()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = [make_status(self.name, level, message, values, self.hardware_id)]
        self.publisher.publish(array)


def _rank(level: str) -> int:
    return {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}.get(level, 0)
