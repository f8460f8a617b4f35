"""rosbag2-compatible MCAP bags: a crash-tolerant writer, a reader, bag info and repair (no rclpy).

A bag is a directory, as ``ros2 bag record -s mcap`` makes it::

    BAG/metadata.yaml      rosbag2 metadata, version 9 (rewritten at every flush, final at close)
    BAG/BAG.mcap           MCAP, profile ``ros2``, CDR messages, ``ros2msg`` schemas, chunked (zstd)

``rosbags.rosbag2.Reader``, ``mcap``'s readers, ``ros2 bag`` and Foxglove open a closed bag. Messages are
the serialized CDR bytes exactly as they travelled over DDS, so writing never deserializes.

Crash tolerance: :class:`BagWriter` closes the current chunk and flushes the file at least every
``flush_period`` seconds (and whenever a chunk reaches ``chunk_size`` bytes). After a crash (SIGKILL, power
is another matter: flushes are not fsync'ed unless ``fsync=True``) the file holds every complete chunk;
:func:`read_bag` reads such a truncated file up to its last complete chunk, and :func:`repair_bag`
rewrites it as a complete bag (summary, footer and metadata) that every reader opens.

Message definitions (the schema text) and the pure-Python CDR codec come from ``rosbags``' Jazzy
type store, so the readers here need neither rclpy nor a ROS installation.
"""

from __future__ import annotations

import io
import os
import time as wallclock
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, NamedTuple

import yaml

from ..core.errors import CertMppiError

ROSBAG2_VERSION = 9
PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
METADATA = "metadata.yaml"
PARAMS_KEY = "cert_mppi_ros.params"  # custom_data key holding the node parameters of the recorded run


class BagError(CertMppiError, ValueError):
    """A bag is missing, malformed, truncated where that is not allowed, or written out of order."""


class BagMessage(NamedTuple):
    """One recorded message: ``log_time`` / ``publish_time`` in nanoseconds, ``data`` the CDR bytes."""

    topic: str
    msgtype: str
    log_time: int
    publish_time: int
    data: bytes


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, ROS type (``pkg/msg/Type``) and how many messages it holds."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class BagInfo:
    """Summary of a bag. ``complete`` is False for a file that ends before its footer (a crash)."""

    path: Path
    topics: tuple[TopicInfo, ...]
    start_ns: int
    end_ns: int
    complete: bool
    custom_data: dict[str, str] = field(default_factory=dict)

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    def count(self, topic: str) -> int:
        return next((t.count for t in self.topics if t.name == topic), 0)


@cache
def typestore() -> Any:
    """The ``rosbags`` type store of ROS 2 Jazzy (message definitions, CDR (de)serialization)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def normalize_msgtype(msgtype: str) -> str:
    """``nav_msgs/Odometry`` or ``nav_msgs/msg/Odometry`` -> ``nav_msgs/msg/Odometry``."""
    parts = msgtype.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"message type {msgtype!r}: expected 'package/msg/Type'")
    return "/".join(parts)


@cache
def message_definition(msgtype: str) -> tuple[str, str]:
    """(ros2msg definition text with its dependencies, RIHS01 type hash) of ``msgtype``."""
    msgtype = normalize_msgtype(msgtype)
    store = typestore()
    if msgtype not in store.types:
        raise BagError(f"message type {msgtype!r} is not in the ROS 2 Jazzy type store")
    text, _ = store.generate_msgdef(msgtype, ros_version=2)
    return text, store.hash_rihs01(msgtype)


def deserialize(data: bytes, msgtype: str) -> Any:
    """Decode CDR bytes into a ``rosbags`` message object (attributes as in the ROS message)."""
    try:
        return typestore().deserialize_cdr(data, normalize_msgtype(msgtype))
    except Exception as exc:  # the codec raises assorted built-ins on bad data
        raise BagError(f"cannot decode a {msgtype} message of {len(data)} bytes: {exc}") from None


def serialize(message: Any, msgtype: str) -> bytes:
    """Encode a ``rosbags`` message object as little-endian CDR bytes."""
    return bytes(typestore().serialize_cdr(message, normalize_msgtype(msgtype)))


def _qos_yaml(reliable: bool = True, transient_local: bool = False, depth: int = 10) -> str:
    """``offered_qos_profiles`` as rosbag2 (metadata version 9) serializes them."""
    profile = {
        "history": "keep_last",
        "depth": int(depth),
        "reliability": "reliable" if reliable else "best_effort",
        "durability": "transient_local" if transient_local else "volatile",
        "deadline": {"sec": 0, "nsec": 0},
        "lifespan": {"sec": 0, "nsec": 0},
        "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 0, "nsec": 0},
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], default_flow_style=False).strip()


class BagWriter:
    """Write a rosbag2 MCAP bag directory; use as a context manager or call :meth:`close`.

    Parameters
    ----------
    path : the bag directory; it must not exist (like ``ros2 bag record -o``).
    flush_period : seconds [s] between forced chunk closes; bounds what a crash loses.
    chunk_size : bytes of messages after which a chunk is closed regardless of time.
    compression : ``"zstd"`` or ``"none"``.
    fsync : also ``os.fsync`` at each flush (survives power loss, costs a disk round trip).
    custom_data : string pairs stored in ``metadata.yaml``'s ``custom_data`` and as MCAP metadata.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        flush_period: float = 0.5,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        fsync: bool = False,
        custom_data: dict[str, str] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"bag {str(self.path)!r} exists already; choose another output directory")
        if not (flush_period > 0):
            raise BagError(f"flush_period={flush_period!r} must be > 0 seconds")
        if compression not in ("zstd", "none"):
            raise BagError(f"compression={compression!r}: expected 'zstd' or 'none'")
        custom_data = dict(custom_data or {})
        for key, value in custom_data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise BagError(f"custom_data[{key!r}]={value!r}: keys and values must be strings")
        self.path.mkdir(parents=True)
        self.mcap_path = self.path / f"{self.path.name}.mcap"
        self.flush_period = float(flush_period)
        self.fsync = bool(fsync)
        self.custom_data = custom_data
        self._file = open(self.mcap_path, "xb")  # closed in close()
        self._writer = Writer(
            self._file,
            chunk_size=int(chunk_size),
            compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE,
        )
        self._writer.start(profile=PROFILE, library="cert_mppi_ros.data.bag")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}  # topic -> (channel id, msgtype, qos yaml)
        self._counts: dict[str, int] = {}
        self._start_ns = 2**63 - 1
        self._end_ns = 0
        self._last_flush = wallclock.monotonic()
        self._closed = False
        self._write_metadata()

    # -- topics and messages -------------------------------------------------------------------
    def add_topic(
        self,
        topic: str,
        msgtype: str,
        *,
        reliable: bool = True,
        transient_local: bool = False,
        depth: int = 10,
    ) -> None:
        """Register ``topic`` of type ``msgtype`` (``pkg/msg/Type``); QoS as the publisher offered it."""
        self._check_open()
        msgtype = normalize_msgtype(msgtype)
        if topic in self._channels:
            if self._channels[topic][1] != msgtype:
                raise BagError(f"topic {topic!r} was added as {self._channels[topic][1]}, not {msgtype}")
            return
        if msgtype not in self._schemas:
            text, _ = message_definition(msgtype)
            self._schemas[msgtype] = self._writer.register_schema(msgtype, SCHEMA_ENCODING, text.encode())
        qos = _qos_yaml(reliable, transient_local, depth)
        channel = self._writer.register_channel(
            topic, MESSAGE_ENCODING, self._schemas[msgtype], {"offered_qos_profiles": qos}
        )
        self._channels[topic] = (channel, msgtype, qos)
        self._counts[topic] = 0

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> None:
        """Append one CDR-serialized message; ``log_time`` [ns] is when it was received."""
        self._check_open()
        if topic not in self._channels:
            raise BagError(f"topic {topic!r} was not added to bag {str(self.path)!r}")
        log_time = int(log_time)
        if log_time < 0:
            raise BagError(f"log_time={log_time} ns must be >= 0")
        self._writer.add_message(
            self._channels[topic][0],
            log_time,
            bytes(data),
            int(log_time if publish_time is None else publish_time),
        )
        self._counts[topic] += 1
        self._start_ns = min(self._start_ns, log_time)
        self._end_ns = max(self._end_ns, log_time)
        if wallclock.monotonic() - self._last_flush >= self.flush_period:
            self.flush()

    def flush(self) -> None:
        """Close the current chunk, flush the file (fsync if asked) and refresh ``metadata.yaml``."""
        self._check_open()
        self._writer.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self._write_metadata()
        self._last_flush = wallclock.monotonic()

    def close(self) -> BagInfo:
        """Write the summary, footer and final ``metadata.yaml``; idempotent. Returns the bag's info."""
        if not self._closed:
            self._writer.add_metadata(
                "rosbag2",
                {"serialized_metadata": yaml.safe_dump(self._metadata()["rosbag2_bagfile_information"])},
            )
            self._writer.finish()
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
            self._file.close()
            self._write_metadata()
            self._closed = True
        return self.info()

    def info(self) -> BagInfo:
        topics = tuple(TopicInfo(t, c[1], self._counts[t]) for t, c in self._channels.items())
        start = self._start_ns if self._end_ns else 0
        return BagInfo(self.path, topics, start, self._end_ns, self._closed, dict(self.custom_data))

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {str(self.path)!r} is closed")

    def _metadata(self) -> dict:
        return _metadata_dict(
            self.mcap_path.name,
            [(t, c[1], c[2], self._counts[t]) for t, c in self._channels.items()],
            self._start_ns if self._end_ns else 0,
            self._end_ns,
            self.custom_data,
        )

    def _write_metadata(self) -> None:
        _write_yaml_atomic(self.path / METADATA, self._metadata())


def _metadata_dict(
    file_name: str,
    topics: list[tuple[str, str, str, int]],
    start_ns: int,
    end_ns: int,
    custom: dict[str, str],
) -> dict:
    """rosbag2 metadata version 9 for one MCAP file; ``topics`` rows are (name, type, qos yaml, count)."""
    duration = max(0, end_ns - start_ns)
    count = sum(row[3] for row in topics)
    return {
        "rosbag2_bagfile_information": {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "relative_file_paths": [file_name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start_ns},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": name,
                        "type": msgtype,
                        "serialization_format": MESSAGE_ENCODING,
                        "offered_qos_profiles": yaml.safe_load(qos) if qos else [],
                        "type_description_hash": message_definition(msgtype)[1],
                    },
                    "message_count": n,
                }
                for name, msgtype, qos, n in topics
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [
                {
                    "path": file_name,
                    "starting_time": {"nanoseconds_since_epoch": start_ns},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": dict(custom) or None,
            "ros_distro": "jazzy",
        }
    }


def _write_yaml_atomic(file: Path, data: dict) -> None:
    tmp = file.with_name(f".{file.name}.tmp")
    tmp.write_text(yaml.safe_dump(data, default_flow_style=False, sort_keys=False), "utf8")
    tmp.replace(file)


# -- reading -----------------------------------------------------------------------------------------
def _mcap_file(path: str | Path) -> Path:
    path = Path(path)
    if path.is_file() and path.suffix == ".mcap":
        return path
    if not path.is_dir():
        raise BagError(f"bag {str(path)!r} does not exist")
    meta = path / METADATA
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text("utf8"))["rosbag2_bagfile_information"]
            files = [path / Path(f).name for f in info["relative_file_paths"]]
        except Exception as exc:
            raise BagError(f"{meta}: not rosbag2 metadata ({exc})") from None
        if info.get("storage_identifier") != "mcap" or len(files) != 1:
            raise BagError(f"{meta}: expected one MCAP file, got {info.get('storage_identifier')} {files}")
        if not files[0].is_file():
            raise BagError(f"{meta} names {files[0].name}, which is missing")
        return files[0]
    found = sorted(path.glob("*.mcap"))
    if len(found) != 1:
        raise BagError(f"bag {str(path)!r}: expected one .mcap file, found {[f.name for f in found]}")
    return found[0]


def _custom_data(path: Path) -> dict[str, str]:
    meta = path / METADATA if path.is_dir() else path.parent / METADATA
    if not meta.is_file():
        return {}
    try:
        info = yaml.safe_load(meta.read_text("utf8"))["rosbag2_bagfile_information"]
    except Exception:
        return {}
    return {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}


def _records(file: Path, allow_truncated: bool) -> Iterator[tuple[Any, bool]]:
    """MCAP records in file order; the last item is (None, complete)."""
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader

    with open(file, "rb") as handle:
        reader = StreamReader(handle, validate_crcs=True)
        complete = False
        try:
            for record in reader.records:
                if isinstance(record, Footer):
                    complete = True
                yield record, True
        except Exception as exc:
            # a record cut short raises mcap's EndOfFile (or a struct error inside a partial record), a
            # damaged chunk a CRC error; a complete file never gets here: its footer is the last record.
            if not allow_truncated:
                raise BagError(
                    f"{file}: truncated or corrupt MCAP ({type(exc).__name__}: {exc}); "
                    "read it with allow_truncated=True or repair it with repair_bag()"
                ) from None
        yield None, complete


def read_bag(
    path: str | Path, topics: Iterable[str] | None = None, *, allow_truncated: bool = True
) -> Iterator[BagMessage]:
    """Yield the messages of a bag (directory or ``.mcap`` file) in file order (= arrival order).

    A file cut off by a crash is read up to its last complete chunk when ``allow_truncated`` (else
    :class:`BagError`). ``topics`` restricts the output to those topic names.
    """
    from mcap.records import Channel, Message, Schema

    file = _mcap_file(path)
    wanted = None if topics is None else set(topics)
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    for record, _ in _records(file, allow_truncated):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
        elif isinstance(record, Message):
            if record.channel_id not in channels:
                raise BagError(f"{file}: message on unknown channel {record.channel_id}")
            topic, msgtype = channels[record.channel_id]
            if wanted is None or topic in wanted:
                yield BagMessage(topic, msgtype, record.log_time, record.publish_time, bytes(record.data))


def bag_info(path: str | Path) -> BagInfo:
    """Scan a bag (complete or truncated) and summarize its topics, counts and time span."""
    from mcap.records import Channel, Message, Schema

    file = _mcap_file(path)
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    counts: dict[int, int] = {}
    start, end, complete = 2**63 - 1, 0, False
    for record, flag in _records(file, allow_truncated=True):
        if record is None:
            complete = flag
        elif isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
            counts.setdefault(record.id, 0)
        elif isinstance(record, Message):
            counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
            start, end = min(start, record.log_time), max(end, record.log_time)
    topics = tuple(TopicInfo(channels[c][0], channels[c][1], counts.get(c, 0)) for c in channels)
    return BagInfo(file.parent, topics, start if end else 0, end, complete, _custom_data(file.parent))


def repair_bag(path: str | Path) -> BagInfo:
    """Rewrite a bag whose MCAP file was cut off (a crashed recorder) as a complete bag, in place.

    Everything up to the last complete chunk is kept; the original file is kept beside it as
    ``<name>.mcap.truncated``. A complete bag is left untouched. Returns the repaired bag's info.
    """
    from mcap.writer import CompressionType, Writer

    file = _mcap_file(path)
    info = bag_info(file.parent)
    if info.complete:
        return info
    bag_dir = file.parent
    messages = list(read_bag(file, allow_truncated=True))
    types = {t.name: t.msgtype for t in info.topics}
    backup = file.with_name(file.name + ".truncated")
    file.replace(backup)
    buffer = io.BytesIO()
    writer = Writer(buffer, compression=CompressionType.ZSTD)
    writer.start(profile=PROFILE, library="cert_mppi_ros.data.bag (repaired)")
    schema_ids: dict[str, int] = {}
    channel_ids: dict[str, int] = {}
    qos = _qos_yaml()
    for topic, msgtype in types.items():
        if msgtype not in schema_ids:
            text, _ = message_definition(msgtype)
            schema_ids[msgtype] = writer.register_schema(msgtype, SCHEMA_ENCODING, text.encode())
        channel_ids[topic] = writer.register_channel(
            topic, MESSAGE_ENCODING, schema_ids[msgtype], {"offered_qos_profiles": qos}
        )
    for m in messages:
        writer.add_message(channel_ids[m.topic], m.log_time, m.data, m.publish_time)
    writer.finish()
    file.write_bytes(buffer.getvalue())
    counts = {t: 0 for t in types}
    for m in messages:
        counts[m.topic] += 1
    start = min((m.log_time for m in messages), default=0)
    end = max((m.log_time for m in messages), default=0)
    custom = _custom_data(bag_dir)
    _write_yaml_atomic(
        bag_dir / METADATA,
        _metadata_dict(file.name, [(t, types[t], qos, counts[t]) for t in types], start, end, custom),
    )
    return bag_info(bag_dir)
