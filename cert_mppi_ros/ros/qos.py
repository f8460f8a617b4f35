"""QoS profiles of the topics (reliable everywhere: lockstep runs must not lose a message).

Subscriptions to what a foreign vehicle publishes: streams (odometry, xi) as sensor data
(:data:`SENSOR`, best effort: it matches reliable and best-effort publishers), the path twice: a
:data:`LATCHED` reader (a latched path published earlier arrives) and a :data:`PATH_ANY` reader (volatile,
best effort: any publisher, also one that appears later). Nodes also accept ``qos_overrides``
parameters (``QoSOverridingOptions``).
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

# a path from any publisher, whenever it appears: volatile and best effort match every publisher (a
# BEST_AVAILABLE reader decides once, at creation: before any publisher exists it takes "transient local"
# and never matches a volatile planner that starts later). The controller pairs it with a LATCHED reader,
# which hears a latched path published before the controller existed.
PATH_ANY = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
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
