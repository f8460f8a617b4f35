"""``recorder`` node: record topics to a rosbag2 MCAP bag (``metadata.yaml`` + ``.mcap``).

Messages are written as the serialized bytes that arrived (no deserialization), with the wall-clock
receive time as log time, like ``ros2 bag record``. Topic types come from the graph (or
:data:`cert_mppi_ros.nodes.topics.TYPES` for ours); a topic that appears later is picked up when it does.
Latched topics are subscribed transient-local, so their last message is recorded even if it was
published before the recorder started.

SIGINT/SIGTERM finalize the bag (summary, footer, final metadata). The writer closes a chunk and flushes
at least every ``flush_period`` seconds, so after a crash (SIGKILL) everything up to the last flush is
readable with :func:`cert_mppi_ros.data.bag.read_bag`, and ``recorder --repair BAG`` turns such a bag
into a complete one, skipping damaged chunks but keeping every readable one (no ROS needed; nor for
``recorder --info BAG``). A file that is not a bag (empty, random bytes) is an error (exit 2).
"""

from __future__ import annotations

import sys
import time as wallclock
from pathlib import Path

import yaml
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy

from ..core.errors import ConfigError
from ..data.bag import PARAMS_KEY, BagInfo, BagWriter, bag_info, repair_bag
from . import qos, topics
from .diagnostics import DiagnosticsReporter
from .params import ParamSpec, declare
from .runtime import wall_timer

DESCRIPTION = """Record topics to a rosbag2-compatible MCAP bag directory (metadata.yaml + .mcap) that rosbags,
the mcap readers, ros2 bag and Foxglove open. SIGINT/SIGTERM finalize the bag; a crash leaves everything
up to the last flush readable. Without ROS: `recorder --info BAG` prints a bag's topics and counts,
`recorder --repair BAG` completes a bag that a crash cut off or whose chunks are partly damaged (every
readable chunk is kept, the original stays beside it). Exit: --info 0 complete, 1 truncated/damaged;
--repair 0 repaired or already complete; 2 not a bag (missing, empty, not MCAP)."""

SPECS = (
    ParamSpec("output", "", "bag directory to create (must not exist); empty: bags/run_<UTC time>"),
    ParamSpec("topics", list(topics.RECORDED), "topics to record", array_of="string"),
    ParamSpec(
        "flush_period", 0.5, "close a chunk and flush at least this often [s wall]", low=0.01, high=60.0
    ),
    ParamSpec("compression", "zstd", "chunk compression", choices=("zstd", "none")),
    ParamSpec("fsync", False, "fsync at every flush (survives power loss)"),
    ParamSpec("discovery_period", 0.2, "how often to look for topics not yet subscribed [s]", low=0.01),
    ParamSpec("params_file", "", "a YAML file stored in the bag's custom_data (the run's node parameters)"),
    ParamSpec("custom_data", [], "extra 'key=value' strings stored in custom_data", array_of="string"),
)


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
        self.writer = BagWriter(
            output,
            flush_period=v["flush_period"],
            compression=v["compression"],
            fsync=v["fsync"],
            custom_data=custom,
        )
        self.wanted = list(dict.fromkeys(v["topics"]))
        if not self.wanted:
            raise ConfigError("topics is empty: nothing to record")
        self.subscriptions_by_topic: dict[str, object] = {}
        self.dirty = False
        self.diag = DiagnosticsReporter(self)
        self.diag.report("OK", f"recording to {self.writer.path}", output=str(self.writer.path))
        self.discover()
        wall_timer(self, v["discovery_period"], self.discover)
        wall_timer(self, v["flush_period"], self.flush)

    def discover(self) -> None:
        graph = dict(self.get_topic_names_and_types())
        for topic in self.wanted:
            if topic in self.subscriptions_by_topic:
                continue
            types = graph.get(topic) or ([topics.TYPES[topic]] if topic in topics.TYPES else [])
            if not types:
                continue
            msgtype = types[0]
            profile = qos.for_topic(topic)
            latched = topic in topics.LATCHED or any(
                info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                for info in self.get_publishers_info_by_topic(topic)
            )
            if latched:
                profile = qos.LATCHED
            try:
                cls = topics.message_class(msgtype)
                self.writer.add_topic(
                    topic, msgtype, reliable=True, transient_local=latched, depth=profile.depth
                )
            except ValueError as exc:
                self.diag.report("WARN", f"cannot record {topic}: {exc}")
                self.subscriptions_by_topic[topic] = None
                continue
            self.subscriptions_by_topic[topic] = self.create_subscription(
                cls, topic, lambda data, t=topic: self.on_message(t, data), profile, raw=True
            )
        waiting = [t for t in self.wanted if t not in self.subscriptions_by_topic]
        matched = [
            t
            for t, sub in self.subscriptions_by_topic.items()
            if sub is not None and sub.get_publisher_count()
        ]
        self.diag.update(
            recording=len(self.subscriptions_by_topic),
            waiting_for=",".join(waiting) or "-",
            matched=",".join(matched) or "-",  # topics with at least one matched publisher
        )

    def on_message(self, topic: str, data: bytes) -> None:
        self.writer.write(topic, data, wallclock.time_ns())
        self.dirty = True

    def flush(self) -> None:
        if self.dirty and not self.writer.closed:
            self.writer.flush()
            self.dirty = False
            info = self.writer.info()
            self.diag.update(messages=info.message_count)

    def close(self) -> None:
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
            from ..core.errors import CertMppiError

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
    from .runtime import run_node, wants_help

    argv = list(sys.argv[1:] if argv is None else argv)
    if not wants_help(argv):
        status = _offline(argv)
        if status is not None:
            return status
    return run_node(RecorderNode, "recorder", DESCRIPTION, SPECS, argv)


if __name__ == "__main__":
    sys.exit(main())
