"""An in-process rclpy node on its own context and domain: subscribe, publish, spin until a condition.

The demo and replay drivers and the ROS tests use it to talk to node processes over real DDS.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from cert_mppi_ros.ros import qos, topics


class Probe:
    """A helper node on ``domain_id`` with its own ``rclpy`` context (independent of any other)."""

    def __init__(self, domain_id: int, name: str | None = None, use_sim_time: bool = False) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter

        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(domain_id))
        overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, use_sim_time)]
        self.node = rclpy.create_node(
            name or f"probe_{os.getpid()}", context=self.context, parameter_overrides=overrides
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list[tuple[float, Any]]] = {}
        self.publishers: dict[str, Any] = {}

    def subscribe(self, topic: str, msgtype: str | None = None, raw: bool = False) -> list[tuple[float, Any]]:
        """Collect ``(monotonic time, message)`` of ``topic`` into the returned (live) list."""
        cls = topics.message_class(msgtype or topics.TYPES[topic])
        box = self.received.setdefault(topic, [])
        self.node.create_subscription(
            cls, topic, lambda m: box.append((time.monotonic(), m)), qos.for_topic(topic), raw=raw
        )
        return box

    def publisher(self, topic: str, msgtype: str | None = None) -> Any:
        if topic not in self.publishers:
            cls = topics.message_class(msgtype or topics.TYPES[topic])
            self.publishers[topic] = self.node.create_publisher(cls, topic, qos.for_topic(topic))
        return self.publishers[topic]

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.02, max(0.0, end - time.monotonic())))

    def spin_until(
        self,
        condition: Callable[[], bool],
        timeout: float,
        check: Callable[[], None] | None = None,
        period: float = 0.0,
    ) -> bool:
        """Spin until ``condition()`` holds (True) or ``timeout`` seconds pass (False); ``check()`` may raise.

        ``condition`` runs after every callback, or at most every ``period`` seconds when that is > 0 (an
        expensive condition evaluated per message would take the CPU the nodes under test need), and once
        more at the end."""
        end = time.monotonic() + timeout
        due = time.monotonic()
        while time.monotonic() < end:
            if time.monotonic() >= due:
                if condition():
                    return True
                due = time.monotonic() + period
            self.executor.spin_once(timeout_sec=0.02)
            if check is not None:
                check()
        return condition()

    def wait_for_subscribers(self, topic: str, count: int, timeout: float) -> bool:
        pub = self.publisher(topic)
        return self.spin_until(lambda: pub.get_subscription_count() >= count, timeout)

    def change_state(self, node_name: str, transition: str, timeout: float = 30.0) -> bool:
        """Ask a managed node for a lifecycle transition (:func:`cert_mppi_ros.ros.lifecycle.change_state`)."""
        from cert_mppi_ros.ros.lifecycle import change_state

        return change_state(self, node_name, transition, timeout)

    def lifecycle_state(self, node_name: str, timeout: float = 10.0) -> str:
        """A managed node's current lifecycle state (:func:`cert_mppi_ros.ros.lifecycle.get_state`)."""
        from cert_mppi_ros.ros.lifecycle import get_state

        return get_state(self, node_name, timeout)

    def transition_events(self, node_name: str) -> list[tuple[float, Any]]:
        """Collect ``(monotonic time, lifecycle_msgs/TransitionEvent)`` of ``/<node>/transition_event``."""
        from lifecycle_msgs.msg import TransitionEvent

        from cert_mppi_ros.ros.lifecycle import service_name

        topic = service_name(node_name, "transition_event")
        box = self.received.setdefault(topic, [])
        self.node.create_subscription(TransitionEvent, topic, lambda m: box.append((time.monotonic(), m)), 10)
        return box

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
