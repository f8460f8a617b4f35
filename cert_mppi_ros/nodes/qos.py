"""QoS profiles of the topics (reliable everywhere: lockstep runs must not lose a message)."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# state, measurement, command: reliable with a deep queue (a lockstep burst never overwrites a sample)
STREAM = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=200,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# reference path, certificate status: the last message is kept for late joiners ("latched")
LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# /diagnostics and visualization (rollouts, optimal path)
DIAGNOSTICS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=50,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
VISUAL = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# /clock: rclpy's time source subscribes best-effort with depth 1; a reliable publisher serves it
CLOCK = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def for_topic(topic: str) -> QoSProfile:
    """The profile a publisher of ``topic`` offers (and its subscribers should request)."""
    from . import topics

    if topic in topics.LATCHED:
        return LATCHED
    if topic == topics.CLOCK:
        return CLOCK
    if topic in (topics.DIAGNOSTICS,):
        return DIAGNOSTICS
    if topic in (topics.ROLLOUTS, topics.OPTIMAL_PATH):
        return VISUAL
    return STREAM
