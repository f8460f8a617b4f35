"""``recorder`` node: record topics to a rosbag2 MCAP bag (``metadata.yaml`` + ``.mcap``), like ``ros2 bag record``.

Messages are written as the serialized bytes that arrived (no deserialization), with the wall-clock
receive time as log time and the publisher's source timestamp as publish time. Topic types come from the
graph (or :data:`cert_mppi_ros.ros.topics.TYPES` for ours, subscribed before their publishers start); a
topic that appears later is picked up when it does. Any message type whose definition can be found is
recorded: rosbags' Jazzy store, else the installed ``.msg`` files (:func:`~cert_mppi_ros.data.bag.find_message_definition`);
a type without one is reported on ``/diagnostics`` (WARN, naming it) and skipped.

QoS, as ``ros2 bag record`` does it: the subscription requests reliable only if every publisher offers it,
transient local only if every publisher offers it (so latched messages published before the recorder
started are recorded), and each publisher's offered QoS (``get_publishers_info_by_topic``) is stored in the
bag (``offered_qos_profiles``). Unlike ``ros2 bag record``, a publisher joining later with a weaker QoS
(best effort, volatile) is not lost: its profile is added to ``metadata.yaml`` and the topic is resubscribed
with the weaker QoS; the old subscription is kept until the new one has matched every publisher, and a
message both deliver (same source timestamp, sequence number and bytes) is written once.

SIGINT/SIGTERM finalize the bag (summary, footer, final metadata). The writer closes a chunk and flushes
at least every ``flush_period`` seconds, so after a crash (SIGKILL) everything up to the last flush is
readable with :func:`cert_mppi_ros.data.bag.read_bag`, and ``recorder --repair BAG`` turns such a bag
into a complete one, skipping damaged chunks but keeping every readable one (no ROS needed; nor for
``recorder --info BAG``). A file that is not a bag (empty, random bytes) is an error (exit 2).
"""

from __future__ import annotations

import sys
import time as wallclock
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.data.bag import (
    PARAMS_KEY,
    BagError,
    BagInfo,
    BagWriter,
    MessageDefinition,
    bag_info,
    find_message_definition,
    qos_profile,
    repair_bag,
)
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.diagnostics import TASKS, DiagnosticsReporter
from cert_mppi_ros.ros.params import SCHEDULING_SPECS, ParamSpec, declare
from cert_mppi_ros.ros.runtime import wall_timer

ROSOUT = "/rosout"
# what the recorder records by default: the demo's topics (topics.RECORDED), the clock and every node's log
DEFAULT_TOPICS = (*topics.RECORDED, topics.CLOCK, ROSOUT)
DEPTH = 100  # subscription queue depth at least (a lockstep burst or a slow disk must not overwrite)
ROSOUT_DEPTH = 1000  # rcl's /rosout publishers keep 1000 (transient local, lifespan 10 s): take them all
RETIRE_AFTER = 0.5  # s a superseded subscription lives on after its successor matched every publisher
RETIRE_TIMEOUT = 5.0  # s after which it goes regardless
DEDUPE_WINDOW = 10_000  # messages remembered while two subscriptions of one topic overlap

DESCRIPTION = """Record topics to a rosbag2-compatible MCAP bag directory (metadata.yaml + .mcap) that rosbags,
the mcap readers, ros2 bag and Foxglove open. Any type whose definition is found (rosbags' store, else the
installed .msg files) is recorded; the publishers' offered QoS is stored and matched (reliable/best effort,
transient local/volatile, a late publisher with a weaker QoS included). SIGINT/SIGTERM finalize the bag; a
crash leaves everything up to the last flush readable. Without ROS: `recorder --info BAG` prints a bag's
topics and counts, `recorder --repair BAG` completes a bag that a crash cut off or whose chunks are partly
damaged (every readable chunk is kept, the original stays beside it). Exit: --info 0 complete, 1
truncated/damaged; --repair 0 repaired or already complete; 2 not a bag (missing, empty, not MCAP)."""

SPECS = (
    ParamSpec("output", "", "bag directory to create (must not exist); empty: bags/run_<UTC time>"),
    ParamSpec(
        "topics",
        list(DEFAULT_TOPICS),
        "topics to record (default: the demo's, /clock and /rosout)",
        array_of="string",
    ),
    ParamSpec(
        "flush_period", 0.5, "close a chunk and flush at least this often [s wall]", low=0.01, high=60.0
    ),
    ParamSpec("compression", "zstd", "chunk compression", choices=("zstd", "none")),
    ParamSpec("fsync", False, "fsync at every flush (survives power loss)"),
    ParamSpec("discovery_period", 0.2, "how often to look for new topics and publishers [s]", low=0.01),
    ParamSpec("params_file", "", "a YAML file stored in the bag's custom_data (the run's node parameters)"),
    ParamSpec("custom_data", [], "extra 'key=value' strings stored in custom_data", array_of="string"),
    *SCHEDULING_SPECS,  # thread_priority, cpu_affinity (docs/ros.md, "Real-time scheduling")
)


def _policy(enum: Any, value: Any) -> str:
    """rmw's name of a QoS policy value (``keep_last``, ``best_effort``, ...; ``unknown`` if not one)."""
    try:
        return enum(value).name.lower()
    except ValueError:
        return "unknown"


def offered_profile(profile: QoSProfile) -> dict[str, Any]:
    """A publisher's QoS (from ``get_publishers_info_by_topic``) in rosbag2's metadata layout.

    As the graph reports it: history ``unknown`` and depth 0 (DDS discovery does not carry them), unset
    deadlines and lease durations as ``RMW_DURATION_INFINITE`` ({sec: 9223372036, nsec: 854775807}).
    """
    return qos_profile(
        history=_policy(HistoryPolicy, profile.history),
        depth=profile.depth,
        reliability=_policy(ReliabilityPolicy, profile.reliability),
        durability=_policy(DurabilityPolicy, profile.durability),
        deadline_ns=profile.deadline.nanoseconds,
        lifespan_ns=profile.lifespan.nanoseconds,
        liveliness=_policy(LivelinessPolicy, profile.liveliness),
        liveliness_lease_duration_ns=profile.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions,
    )


def _reliable(info: Any) -> bool:
    return info.qos_profile.reliability == ReliabilityPolicy.RELIABLE


def _latched(info: Any) -> bool:
    return info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL


@dataclass
class _Recording:
    """One recorded topic: its type, subscriptions (newest last) and the publishers seen."""

    topic: str
    msgtype: str
    cls: type
    definition: MessageDefinition
    depth: int
    subs: list[tuple[Any, bool, bool]] = field(default_factory=list)  # (subscription, reliable, latched)
    endpoints: dict[tuple[int, ...], dict[str, Any]] = field(default_factory=dict)  # gid -> offered QoS
    added: bool = False  # a channel of the bag
    since: float = 0.0  # monotonic time of the newest subscription
    matched_at: float | None = None  # when the newest one had matched every publisher
    dedupe: OrderedDict | None = None  # while subscriptions overlap: keys of the messages written
    dedupe_until: float = 0.0
    duplicates: int = 0

    def qos(self) -> str:
        _, reliable, latched = self.subs[-1]
        return f"{'reliable' if reliable else 'best_effort'}/{'transient_local' if latched else 'volatile'}"


class RecorderNode(Node):
    """Subscribe raw to the chosen topics and append every message to a :class:`BagWriter`."""

    def __init__(self) -> None:
        super().__init__("recorder")
        v = declare(self, SPECS)
        self.values = v
        output = v["output"] or f"bags/run_{wallclock.strftime('%Y%m%d_%H%M%S', wallclock.gmtime())}"
        custom = {}
        for item in v["custom_data"]:
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise ConfigError(f"custom_data entry {item!r} must look like 'key=value'")
            custom[key] = value
        if v["params_file"]:
            file = Path(v["params_file"])
            if not file.is_file():
                raise ConfigError(f"params_file={str(file)!r} does not exist")
            text = file.read_text("utf8")
            yaml.safe_load(text)  # refuse a file that is not YAML before recording anything
            custom[PARAMS_KEY] = text
        self.wanted = list(dict.fromkeys(v["topics"]))
        if not self.wanted:
            raise ConfigError("topics is empty: nothing to record")
        self.writer = BagWriter(
            output,
            flush_period=v["flush_period"],
            compression=v["compression"],
            fsync=v["fsync"],
            custom_data=custom,
        )
        self.recordings: dict[str, _Recording] = {}
        self.skipped: dict[str, str] = {}  # topic -> why it is not recorded
        self.resubscribed = 0
        self.dirty = False
        self.diag = DiagnosticsReporter(self, TASKS["recorder"])
        self.diag.report("OK", f"recording to {self.writer.path}", output=str(self.writer.path))
        self.discover()
        wall_timer(self, v["discovery_period"], self.discover)
        wall_timer(self, v["flush_period"], self.flush)

    # -- discovery ---------------------------------------------------------------------------------
    def discover(self) -> None:
        """Subscribe to wanted topics that appeared, follow the publishers of those recorded."""
        graph = dict(self.get_topic_names_and_types())
        for topic in self.wanted:
            if topic in self.skipped:
                continue
            rec = self.recordings.get(topic)
            if rec is None:
                self._start(topic, graph)
            else:
                self._follow(rec)
        recorded = self.recordings.values()
        self.diag.update(
            recording=len(self.recordings),
            waiting_for=",".join(t for t in self.wanted if t not in self.recordings and t not in self.skipped)
            or "-",
            # topics with at least one matched publisher
            matched=",".join(r.topic for r in recorded if r.subs[-1][0].get_publisher_count()) or "-",
            qos=",".join(f"{r.topic}={r.qos()}" for r in recorded) or "-",
            resubscribed=self.resubscribed,
            duplicates_dropped=sum(r.duplicates for r in recorded),
        )

    def _start(self, topic: str, graph: dict[str, list[str]]) -> None:
        types = graph.get(topic) or ([topics.TYPES[topic]] if topic in topics.TYPES else [])
        if not types:
            return
        publishers = self.get_publishers_info_by_topic(topic)
        if not publishers and topic not in topics.TYPES:
            return  # only subscribers so far: wait for a publisher, then request what it offers
        msgtype = types[0]
        try:
            cls = topics.message_class(msgtype)
            definition = find_message_definition(msgtype)
        except (ValueError, BagError) as exc:
            self._skip(topic, msgtype, str(exc))
            return
        if len(types) > 1:
            self.get_logger().warning(f"{topic} has publishers of {types}: recording {msgtype} only")
        hashes = {str(p.topic_type_hash) for p in publishers} - {definition.type_hash}
        if any(h.startswith("RIHS01_") for h in hashes):
            self.diag.report(
                "WARN",
                f"recording to {self.writer.path}; {topic}: the {msgtype} definition found "
                f"({definition.source}) has hash {definition.type_hash}, its publishers "
                f"{sorted(hashes)}: readers may mis-decode it",
            )
        expected = qos.for_topic(topic) if topic in topics.TYPES else None
        depth = ROSOUT_DEPTH if topic == ROSOUT else max(DEPTH, expected.depth if expected else 0)
        rec = _Recording(topic, msgtype, cls, definition, depth)
        if publishers:  # what every publisher offers, as ros2 bag record requests it
            reliable = all(_reliable(p) for p in publishers)
            latched = all(_latched(p) for p in publishers)
        else:  # one of ours, before its publisher is up: what that publisher will offer
            assert expected is not None
            reliable = expected.reliability == ReliabilityPolicy.RELIABLE
            latched = expected.durability == DurabilityPolicy.TRANSIENT_LOCAL
        try:
            self._note(rec, publishers)
        except BagError as exc:  # the bag refused the topic
            self._skip(topic, msgtype, str(exc))
            return
        self._subscribe(rec, reliable, latched)
        self.recordings[topic] = rec

    def _follow(self, rec: _Recording) -> None:
        """Note new publishers; resubscribe with a weaker QoS if one offers less; retire superseded
        subscriptions once their successor has matched every publisher."""
        publishers = self.get_publishers_info_by_topic(rec.topic)
        self._note(rec, publishers)
        _, reliable, latched = rec.subs[-1]
        want_reliable = reliable and all(_reliable(p) for p in publishers)
        want_latched = latched and all(_latched(p) for p in publishers)
        if (want_reliable, want_latched) != (reliable, latched):
            before = rec.qos()
            self._subscribe(rec, want_reliable, want_latched)
            rec.dedupe = rec.dedupe if rec.dedupe is not None else OrderedDict()
            self.resubscribed += 1
            self.get_logger().info(
                f"{rec.topic}: a publisher offers less than {before}: resubscribed {rec.qos()}"
            )
        now = wallclock.monotonic()
        if len(rec.subs) > 1:
            if rec.matched_at is None and rec.subs[-1][0].get_publisher_count() >= len(publishers):
                rec.matched_at = now
            if (rec.matched_at is not None and now - rec.matched_at >= RETIRE_AFTER) or (
                now - rec.since >= RETIRE_TIMEOUT
            ):
                for sub, _, _ in rec.subs[:-1]:
                    self.destroy_subscription(sub)
                rec.subs = rec.subs[-1:]
                rec.dedupe_until = now + RETIRE_AFTER  # the successor's queue may still hold copies
        elif rec.dedupe is not None and now >= rec.dedupe_until:
            rec.dedupe = None

    def _note(self, rec: _Recording, publishers: list) -> None:
        """Record the offered QoS of publishers not seen before (a returning publisher with the same
        profile takes the place of the one that left); the topic joins the bag at its first match."""
        live = {tuple(p.endpoint_gid) for p in publishers}
        new = [p for p in publishers if tuple(p.endpoint_gid) not in rec.endpoints]
        for p in new:
            profile = offered_profile(p.qos_profile)
            gone = next((g for g, q in rec.endpoints.items() if g not in live and q == profile), None)
            if gone is not None:
                del rec.endpoints[gone]
            rec.endpoints[tuple(p.endpoint_gid)] = profile
        if not new:
            return
        if not rec.added:
            self._add(rec)
        else:
            self.writer.set_offered_qos(rec.topic, list(rec.endpoints.values()))
            self.dirty = True  # metadata.yaml is rewritten at the next flush

    def _add(self, rec: _Recording) -> None:
        self.writer.add_topic(
            rec.topic, rec.msgtype, offered_qos=list(rec.endpoints.values()), definition=rec.definition
        )
        rec.added = True

    def _subscribe(self, rec: _Recording, reliable: bool, latched: bool) -> None:
        profile = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=rec.depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        # rclpy annotates callback as (msg) -> None, but it also calls a two-argument (msg, info) callback
        sub = self.create_subscription(rec.cls, rec.topic, self._callback(rec), profile, raw=True)  # type: ignore[arg-type]
        rec.subs.append((sub, reliable, latched))
        rec.since, rec.matched_at = wallclock.monotonic(), None

    def _callback(self, rec: _Recording) -> Callable[[bytes, dict], None]:
        def on_message(data: bytes, info: dict) -> None:  # two arguments: rclpy passes the message info
            self.on_message(rec, data, info)

        return on_message

    def _skip(self, topic: str, msgtype: str, reason: str) -> None:
        self.skipped[topic] = f"{msgtype}: {reason}"
        self.get_logger().warning(f"not recording {topic} ({msgtype}): {reason}")
        self.diag.report(
            "WARN",
            f"recording to {self.writer.path}; cannot record {topic} ({msgtype}): {reason}",
            skipped="; ".join(f"{t} ({why})" for t, why in self.skipped.items()),
        )

    # -- messages ----------------------------------------------------------------------------------
    def on_message(self, rec: _Recording, data: bytes, info: dict) -> None:
        """Write one message (once, while two subscriptions of its topic overlap)."""
        sent = info.get("source_timestamp") or 0
        if rec.dedupe is not None and sent and info.get("publication_sequence_number") is not None:
            key = (sent, info["publication_sequence_number"], len(data), hash(data))
            if key in rec.dedupe:
                rec.duplicates += 1
                return
            rec.dedupe[key] = None
            if len(rec.dedupe) > DEDUPE_WINDOW:
                rec.dedupe.popitem(last=False)
        if not rec.added:  # a message before the graph showed its publisher
            self._note(rec, self.get_publishers_info_by_topic(rec.topic))
            if not rec.added:
                self._add(rec)
        now = wallclock.time_ns()
        self.writer.write(rec.topic, data, now, sent or now)
        self.dirty = True

    def flush(self) -> None:
        if self.dirty and not self.writer.closed:
            self.writer.flush()
            self.dirty = False
            info = self.writer.info()
            self.diag.update(messages=info.message_count)

    def close(self) -> None:
        for rec in self.recordings.values():
            if not rec.added and not self.writer.closed:
                self._add(rec)  # listed with 0 messages: it was subscribed, nothing was published
        info = self.writer.close()
        self.get_logger().info(
            f"bag {info.path} closed: {info.message_count} messages on {len(info.topics)} topics"
        )


def _print_info(info: BagInfo) -> None:
    print(
        f"bag: {info.path}  complete: {info.complete}  duration: {info.duration_s:.3f} s  "
        f"messages: {info.message_count} in {info.chunks} chunks"
    )
    if info.problems:
        print(f"  problems: {info.problems}")
    for topic in info.topics:
        print(f"  {topic.name}  {topic.msgtype}  {topic.count}")


def _offline(argv: list[str]) -> int | None:
    """``--info BAG`` / ``--repair BAG`` (no ROS); None if neither was asked for.

    Exit status: ``--info`` 0 for a complete bag, 1 for a truncated or damaged one (the problems are
    printed); ``--repair`` 0 when the bag is complete afterwards (what was skipped is printed); both 2
    for a path that is not a bag (missing, empty, not MCAP) or cannot be read, with a one-line error.
    """
    for flag in ("--info", "--repair"):
        if flag in argv:
            i = argv.index(flag)
            if i + 1 >= len(argv):
                print(f"recorder: error: {flag} needs a bag directory", file=sys.stderr)
                return 2
            from cert_mppi_ros.core.errors import CertMppiError

            try:
                info = repair_bag(argv[i + 1]) if flag == "--repair" else bag_info(argv[i + 1])
            except CertMppiError as exc:
                print(f"recorder: error: {exc}", file=sys.stderr)
                return 2
            except OSError as exc:
                print(
                    f"recorder: error: {exc.filename or argv[i + 1]}: {exc.strerror or exc}", file=sys.stderr
                )
                return 2
            before = info.repaired_from
            if flag == "--repair" and before is None:
                print(f"bag: {info.path} is complete; nothing to repair")
            elif before is not None:
                print(
                    f"repaired {info.path}: kept {info.message_count} messages from {before.chunks} readable "
                    f"chunks; skipped: {before.problems}; original kept as {info.backup}"
                )
            _print_info(info)
            return 0 if info.complete else 1
    return None


def main(argv: list[str] | None = None) -> int:
    from cert_mppi_ros.ros.runtime import run_node, wants_help

    argv = list(sys.argv[1:] if argv is None else argv)
    if not wants_help(argv):
        status = _offline(argv)
        if status is not None:
            return status
    return run_node(RecorderNode, "recorder", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
