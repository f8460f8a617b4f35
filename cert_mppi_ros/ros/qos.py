"""QoS profiles of the topics (reliable everywhere: lockstep runs must not lose a message).

Subscriptions to what a foreign vehicle publishes: streams (odometry, xi) as sensor data
(:data:`SENSOR`, best effort: it matches reliable and best-effort publishers), the path with Jazzy's
BEST_AVAILABLE policies (:data:`ANY_LATCHED`: transient local when the publisher is, so a latched path
arrives; volatile otherwise). Nodes also accept ``qos_overrides`` parameters (``QoSOverridingOptions``).
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# state, measurement, command: reliable with a deep queue (a lockstep burst never overwrites a sample)
STREAM = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=200,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# odometry, xi from any vehicle (timer mode): a best-effort reader matches reliable and best-effort
# (sensor-data) publishers alike, also those that appear after it (BEST_AVAILABLE decides once, at
# creation, and would take "reliable" before any publisher exists)
SENSOR = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

# a path from a transient-local (latched) or a volatile publisher
ANY_LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_AVAILABLE,
    durability=DurabilityPolicy.BEST_AVAILABLE,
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
    from cert_mppi_ros.ros import topics

    if topic in topics.LATCHED:
        return LATCHED
    if topic == topics.CLOCK:
        return CLOCK
    if topic in (topics.DIAGNOSTICS,):
        return DIAGNOSTICS
    if topic in (topics.ROLLOUTS, topics.OPTIMAL_PATH):
        return VISUAL
    return STREAM
