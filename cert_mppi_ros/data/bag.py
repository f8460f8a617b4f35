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
type store, so the readers here need neither rclpy nor a ROS installation. A type outside the store is
looked up in the installed interface packages (``<share>/<pkg>/msg/<Type>.msg``, dependencies included:
:func:`find_message_definition`) and registered with the codec; reading a bag registers the schemas it
carries, so its messages decode on a machine without the package.
"""

from __future__ import annotations

import importlib.util
import io
import os
import re
import shutil
import time as wallclock
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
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
MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "cert_mppi_ros.data.bag"
MAX_CHUNK_BYTES = 1 << 31  # a chunk claiming more uncompressed bytes than this is treated as damaged
_FOOTER_BYTES = 1 + 8 + 20  # opcode, length, summary start, summary offset start, crc
_STORE_TYPES: frozenset[str] | None = None  # the types rosbags' Jazzy store ships (set by typestore())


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
    """Summary of a bag. ``complete`` is False for a file that ends before its footer (a crash) or that has
    damaged chunks or records; :attr:`problems` says which. ``repaired_from`` / ``backup``: set by
    :func:`repair_bag` (the original's info, i.e. what the repair skipped, and where the original is)."""

    path: Path
    topics: tuple[TopicInfo, ...]
    start_ns: int
    end_ns: int
    complete: bool
    custom_data: dict[str, str] = field(default_factory=dict)
    chunks: int = 0  # chunks read
    footer: bool = True
    truncated_bytes: int = 0  # an incomplete record at the end (a crash mid-write)
    skipped_chunks: int = 0  # damaged chunks skipped
    skipped_messages: int | None = 0  # messages in them, from their message indexes (None: unknown)
    damaged_records: int = 0
    orphan_messages: int = 0  # readable messages whose channel definition was lost (not returned)
    repaired_from: BagInfo | None = None
    backup: Path | None = None

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    def count(self, topic: str) -> int:
        return next((t.count for t in self.topics if t.name == topic), 0)

    @property
    def problems(self) -> str:
        """One line saying why the bag is not complete ('' if it is)."""
        return _problems(
            self.footer,
            self.truncated_bytes,
            self.skipped_chunks,
            self.skipped_messages,
            self.damaged_records,
            self.orphan_messages,
        )


@cache
def typestore() -> Any:
    """The ``rosbags`` type store of ROS 2 Jazzy (message definitions, CDR (de)serialization)."""
    from rosbags.typesys import Stores, get_typestore

    global _STORE_TYPES
    store = get_typestore(Stores.ROS2_JAZZY)
    _STORE_TYPES = frozenset(store.types)
    return store


def normalize_msgtype(msgtype: str) -> str:
    """``nav_msgs/Odometry`` or ``nav_msgs/msg/Odometry`` -> ``nav_msgs/msg/Odometry``."""
    parts = msgtype.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"message type {msgtype!r}: expected 'package/msg/Type'")
    return "/".join(parts)


class MessageDefinition(NamedTuple):
    """A message type's complete ``ros2msg`` definition (the MCAP schema) and where it came from."""

    msgtype: str  # pkg/msg/Type
    text: str  # the type's definition, then each dependency after a '=' * 80 / 'MSG: pkg/Type' delimiter
    type_hash: str  # RIHS01_<sha256>, as ``ros2 topic info -v`` shows it
    source: str  # STORE_SOURCE, or the .msg file it was read from


STORE_SOURCE = "rosbags Jazzy type store"
_DELIMITER = "=" * 80
_DEFINITIONS: dict[str, MessageDefinition] = {}


def message_definition(msgtype: str) -> tuple[str, str]:
    """(ros2msg definition text with its dependencies, RIHS01 type hash) of ``msgtype``."""
    found = find_message_definition(msgtype)
    return found.text, found.type_hash


def find_message_definition(
    msgtype: str, search_roots: Sequence[str | Path] | None = None
) -> MessageDefinition:
    """The definition of ``msgtype``: from the Jazzy type store, else from the installed ``.msg`` files.

    A type outside the store is read from ``<share>/<pkg>/msg/<Type>.msg`` with every dependency, as
    ``ros2 bag record`` writes it (the type's file, then each dependency's file after a delimiter,
    depth first, sorted), the share directories being those of :func:`interface_share_dirs`, or the
    ``search_roots`` given (each holding ``<pkg>/msg/<Type>.msg``); a dependency without a file that the
    store knows is taken from the store. The types found are registered with the codec, so
    :func:`deserialize` decodes them. Raises :class:`BagError` naming the type (and the dependency) whose
    definition was not found, and where it was looked for.
    """
    msgtype = normalize_msgtype(msgtype)
    if search_roots is None and msgtype in _DEFINITIONS:
        return _DEFINITIONS[msgtype]
    store = typestore()
    if msgtype in _store_types():
        text, _ = store.generate_msgdef(msgtype, ros_version=2)
        found = MessageDefinition(msgtype, text, store.hash_rihs01(msgtype), STORE_SOURCE)
        _DEFINITIONS[msgtype] = found
        return found
    roots = None if search_roots is None else [Path(r) for r in search_roots]
    sections: list[tuple[str, str]] = []  # (pkg/msg/Type, its .msg text), root type first
    root_file = ""
    seen: set[str] = set()

    def visit(name: str, needed_by: str) -> None:
        nonlocal root_file
        seen.add(name)
        file = _msg_file(name, roots)
        if file is not None:
            text = file.read_text("utf8")
            root_file = root_file or str(file)
        elif name in _store_types():  # a dependency without a file that the store knows
            text = store.generate_msgdef(name, ros_version=2)[0].split(f"\n{_DELIMITER}\n")[0]
        else:
            where = _searched(name, roots)
            if name == msgtype:
                raise BagError(
                    f"message type {msgtype!r} is not in the ROS 2 Jazzy type store and its definition "
                    f"was not found ({where})"
                )
            raise BagError(
                f"message type {msgtype!r}: the definition of {name!r} (a field type of {needed_by}) "
                f"was not found ({where})"
            )
        try:
            fields = _parse_msg(text, name)[name][1]
        except Exception as exc:  # rosbags' parser raises its own errors on a malformed file
            raise BagError(
                f"message type {msgtype!r}: the definition of {name!r} ({file or STORE_SOURCE}) "
                f"does not parse: {exc}"
            ) from None
        sections.append((name, text))
        for dep in sorted(_field_types(fields)):
            if dep not in seen:
                visit(dep, name)

    visit(msgtype, msgtype)
    text = sections[0][1].rstrip("\n") + "\n"
    for name, body in sections[1:]:
        text += f"{_DELIMITER}\nMSG: {_short_name(name)}\n{body.rstrip(chr(10))}\n"
    found = MessageDefinition(msgtype, text, register_definition(msgtype, text), root_file)
    if search_roots is None:
        _DEFINITIONS[msgtype] = found
    return found


def register_definition(msgtype: str, text: str) -> str:
    """Make ``msgtype`` and its dependencies known to the codec from a ``ros2msg`` definition (such as a
    bag's schema); types already known are kept. Returns the RIHS01 hash. Raises :class:`BagError`."""
    msgtype = normalize_msgtype(msgtype)
    store = typestore()
    try:
        types = _parse_msg(text, msgtype)
        store.register({name: t for name, t in types.items() if name not in store.types})
        return store.hash_rihs01(msgtype)
    except Exception as exc:
        raise BagError(f"message type {msgtype!r}: its definition does not parse or resolve: {exc}") from None


def interface_share_dirs(package: str) -> list[Path]:
    """Share directories that may hold ``package``'s interface files, in search order: the ament index
    (``AMENT_PREFIX_PATH``, as on a sourced ROS install or colcon workspace), then the install prefix of
    its Python package (``PREFIX/lib/pythonX.Y/site-packages/<pkg>`` -> ``PREFIX/share/<pkg>``, as a venv
    with the ROS wheels or an unsourced ``/opt/ros/jazzy`` lays them out)."""
    found: list[Path] = []
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import get_package_share_directory

            found.append(Path(get_package_share_directory(package)))
        except Exception:  # not installed there, or ament_index_python missing
            pass
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    for location in (spec.submodule_search_locations or []) if spec else []:
        for prefix in list(Path(location).resolve().parents)[:5]:
            share = prefix / "share" / package
            if share.is_dir():
                found.append(share)
                break
    return list(dict.fromkeys(found))


def _store_types() -> frozenset[str]:
    """The types the Jazzy store ships (not those registered since from .msg files or bags)."""
    typestore()
    assert _STORE_TYPES is not None
    return _STORE_TYPES


def _parse_msg(text: str, msgtype: str) -> dict[str, Any]:
    from rosbags.typesys import get_types_from_msg

    return get_types_from_msg(text, msgtype)


def _field_types(fields: list) -> set[str]:
    """The message types (``pkg/msg/Type``) that ``fields`` (rosbags field definitions) refer to."""
    from rosbags.typesys.base import Nodetype

    found: set[str] = set()
    for _, (kind, detail) in fields:
        if kind == Nodetype.NAME:
            found.add(detail)
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) and detail[0][0] == Nodetype.NAME:
            found.add(detail[0][1])
    return found


def _short_name(msgtype: str) -> str:
    pkg, _, name = msgtype.split("/")
    return f"{pkg}/{name}"


def _msg_file(msgtype: str, roots: list[Path] | None) -> Path | None:
    pkg, kind, name = msgtype.split("/")
    if kind != "msg" or not re.fullmatch(r"[A-Za-z0-9_]+", pkg + name):
        return None
    shares = [r / pkg for r in roots] if roots is not None else interface_share_dirs(pkg)
    return next((s / "msg" / f"{name}.msg" for s in shares if (s / "msg" / f"{name}.msg").is_file()), None)


def _searched(msgtype: str, roots: list[Path] | None) -> str:
    pkg, _, name = msgtype.split("/")
    shares = [r / pkg for r in roots] if roots is not None else interface_share_dirs(pkg)
    if shares:
        return f"no msg/{name}.msg in {', '.join(str(s) for s in shares)}"
    try:
        spec = importlib.util.find_spec(pkg)
    except (ImportError, ValueError):
        spec = None
    where = ", ".join(spec.submodule_search_locations or []) if spec else "not importable"
    return (
        f"no share directory of package {pkg!r}: AMENT_PREFIX_PATH is "
        f"{os.environ.get('AMENT_PREFIX_PATH') or 'unset'} and none is above its Python package ({where})"
    )


def deserialize(data: bytes, msgtype: str) -> Any:
    """Decode CDR bytes into a ``rosbags`` message object (attributes as in the ROS message)."""
    try:
        return typestore().deserialize_cdr(data, normalize_msgtype(msgtype))
    except Exception as exc:  # the codec raises assorted built-ins on bad data
        raise BagError(f"cannot decode a {msgtype} message of {len(data)} bytes: {exc}") from None


def serialize(message: Any, msgtype: str) -> bytes:
    """Encode a ``rosbags`` message object as little-endian CDR bytes."""
    return bytes(typestore().serialize_cdr(message, normalize_msgtype(msgtype)))


QOS_KEYS = (
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
)


def qos_profile(
    *,
    history: str = "keep_last",
    depth: int = 10,
    reliability: str = "reliable",
    durability: str = "volatile",
    deadline_ns: int = 0,
    lifespan_ns: int = 0,
    liveliness: str = "automatic",
    liveliness_lease_duration_ns: int = 0,
    avoid_ros_namespace_conventions: bool = False,
) -> dict[str, Any]:
    """One QoS profile in rosbag2's metadata layout (version 9): policies as rmw's strings
    (``keep_last``, ``best_effort``, ``transient_local``, ``unknown``, ...), durations as ``{sec, nsec}``
    (``RMW_DURATION_INFINITE`` is ``{sec: 9223372036, nsec: 854775807}``), in rosbag2's key order."""
    for name, value in (
        ("history", history),
        ("reliability", reliability),
        ("durability", durability),
        ("liveliness", liveliness),
    ):
        if not isinstance(value, str) or not value:
            raise BagError(f"QoS {name}={value!r}: expected an rmw policy name such as 'reliable'")
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": _rmw_time(deadline_ns),
        "lifespan": _rmw_time(lifespan_ns),
        "liveliness": liveliness,
        "liveliness_lease_duration": _rmw_time(liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


def _rmw_time(ns: int) -> dict[str, int]:
    ns = int(ns)
    if ns < 0:
        raise BagError(f"QoS duration {ns} ns must be >= 0")
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def qos_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """``offered_qos_profiles`` as rosbag2 stores it in an MCAP channel's metadata (a YAML list)."""
    rows = []
    for i, p in enumerate(profiles):
        missing = [k for k in QOS_KEYS if k not in p]
        if missing:
            raise BagError(f"offered_qos_profiles[{i}] lacks {missing}: build it with qos_profile()")
        rows.append({k: p[k] for k in QOS_KEYS})
    return yaml.safe_dump(rows, default_flow_style=False, sort_keys=False).strip() if rows else "[]"


def _qos_yaml(reliable: bool = True, transient_local: bool = False, depth: int = 10) -> str:
    """The QoS of a publisher of ours, when the offered one is not known (writer callers, repairs)."""
    return qos_yaml(
        [
            qos_profile(
                depth=depth,
                reliability="reliable" if reliable else "best_effort",
                durability="transient_local" if transient_local else "volatile",
            )
        ]
    )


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
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._file.flush()  # the magic and header are on disk at once: a crash leaves a readable bag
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
        offered_qos: Sequence[Mapping[str, Any]] | None = None,
        definition: MessageDefinition | None = None,
    ) -> None:
        """Register ``topic`` of type ``msgtype`` (``pkg/msg/Type``).

        ``offered_qos``: the publishers' QoS profiles (:func:`qos_profile` dicts, one per publisher, as
        ``ros2 bag record`` stores them); without it, one profile from ``reliable`` /
        ``transient_local`` / ``depth``. ``definition``: the schema (default: :func:`find_message_definition`).
        """
        self._check_open()
        msgtype = normalize_msgtype(msgtype)
        if topic in self._channels:
            if self._channels[topic][1] != msgtype:
                raise BagError(f"topic {topic!r} was added as {self._channels[topic][1]}, not {msgtype}")
            return
        if definition is None:
            definition = find_message_definition(msgtype)
        elif definition.msgtype != msgtype:
            raise BagError(f"topic {topic!r}: definition of {definition.msgtype} given for {msgtype}")
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._writer.register_schema(
                msgtype, SCHEMA_ENCODING, definition.text.encode()
            )
        qos = _qos_yaml(reliable, transient_local, depth) if offered_qos is None else qos_yaml(offered_qos)
        channel = self._writer.register_channel(
            topic,
            MESSAGE_ENCODING,
            self._schemas[msgtype],
            {"offered_qos_profiles": qos, "topic_type_hash": definition.type_hash},
        )
        self._channels[topic] = (channel, msgtype, qos)
        self._counts[topic] = 0

    def set_offered_qos(self, topic: str, offered_qos: Sequence[Mapping[str, Any]]) -> None:
        """Replace ``topic``'s offered QoS profiles in ``metadata.yaml`` (from the next flush on), e.g. when
        a publisher joins late. The MCAP channel keeps the profiles it was added with (MCAP channels are
        immutable); ``metadata.yaml`` and the final ``rosbag2`` metadata record carry the new list."""
        self._check_open()
        if topic not in self._channels:
            raise BagError(f"topic {topic!r} was not added to bag {str(self.path)!r}")
        channel, msgtype, _ = self._channels[topic]
        self._channels[topic] = (channel, msgtype, qos_yaml(offered_qos))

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
                        "type_description_hash": _type_hash(msgtype),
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


def _type_hash(msgtype: str) -> str:
    """RIHS01 hash of a type the codec knows ('' if it does not: its definition was lost)."""
    store = typestore()
    try:
        return store.hash_rihs01(msgtype) if msgtype in store.types else ""
    except Exception:
        return ""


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


@dataclass
class _Scan:
    """What one pass over an MCAP file found besides its messages (filled in while reading)."""

    file: Path
    size: int = 0
    library: str = ""
    schemas: dict[int, str] = field(default_factory=dict)
    schema_texts: dict[str, str] = field(default_factory=dict)  # type -> its ros2msg schema in the file
    channels: dict[int, tuple[str, str, dict[str, str]]] = field(default_factory=dict)  # topic, type, meta
    footer: bool = False  # the footer and the closing magic were reached
    chunks: int = 0  # chunks read
    skipped_chunks: int = 0
    skipped_messages: int | None = 0  # what the message indexes of the skipped chunks name (None: unknown)
    damaged_records: int = 0  # records outside chunks that did not parse, or unreadable stretches
    truncated_bytes: int = 0  # bytes of a record cut off at the end of the file
    orphans: int = 0  # messages on a channel whose definition was lost with a damaged chunk


class _Summary(NamedTuple):
    chunk_offsets: list[int]
    schemas: dict[int, str]
    channels: dict[int, Any]
    schema_texts: dict[str, str]


def _u64(buf: Any, at: int) -> int:
    return int.from_bytes(buf[at : at + 8], "little")


def _parse_record(opcode: int, content: bytes) -> Any:
    """One MCAP record outside a chunk (None for an opcode that is not read here)."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, ChunkIndex, DataEnd, Footer, Header, Message, MessageIndex, Schema

    readers: dict[int, Callable[[ReadDataStream], Any]] = {
        Opcode.HEADER: Header.read,
        Opcode.FOOTER: Footer.read,
        Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read,
        Opcode.MESSAGE_INDEX: MessageIndex.read,
        Opcode.CHUNK_INDEX: ChunkIndex.read,
        Opcode.DATA_END: DataEnd.read,
    }
    stream = ReadDataStream(io.BytesIO(content))
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(content))
    return readers[opcode](stream) if opcode in readers else None


def _chunk_records(content: bytes) -> list[Any]:
    """The records of one chunk record's content; raises on any damage (CRC, compression, structure)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    chunk = Chunk.read(ReadDataStream(io.BytesIO(content)))
    if chunk.compression not in ("", "zstd", "lz4") or chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(f"chunk header: compression {chunk.compression!r}, {chunk.uncompressed_size} bytes")
    return breakup_chunk(chunk, validate_crc=True)


def _summary(buf: Any, size: int) -> _Summary | None:
    """Chunk offsets, schemas and channels from a complete file's summary section (None if unreadable)."""
    from mcap.records import Channel, ChunkIndex, Schema

    at = size - len(MAGIC) - _FOOTER_BYTES
    if (
        at < len(MAGIC)
        or buf[size - len(MAGIC) : size] != MAGIC
        or buf[at] != 0x02
        or _u64(buf, at + 1) != 20
    ):
        return None
    start = _u64(buf, at + 9)
    if not len(MAGIC) <= start <= at:
        return None
    found = _Summary([], {}, {}, {})
    pos = start
    try:
        while pos + 9 <= at:
            opcode, end = buf[pos], pos + 9 + _u64(buf, pos + 1)
            if end > at:
                break
            record = _parse_record(opcode, bytes(buf[pos + 9 : end]))
            if isinstance(record, ChunkIndex):
                found.chunk_offsets.append(record.chunk_start_offset)
            elif isinstance(record, Schema):
                found.schemas[record.id] = record.name
                found.schema_texts.setdefault(record.name, _schema_text(record))
            elif isinstance(record, Channel):
                found.channels[record.id] = record
            pos = end
    except Exception:  # a damaged summary: use what was read before it
        pass
    found.chunk_offsets.sort()
    return found


def _looks_like_chunk(buf: Any, at: int, size: int) -> bool:
    """Whether a well-formed chunk record header starts at ``at`` (the CRC is checked when it is read)."""
    if buf[at] != 0x06 or at + 9 + 40 > size:
        return False
    length = _u64(buf, at + 1)
    if at + 9 + length > size:
        return False
    base = at + 9 + 28
    name_len = int.from_bytes(buf[base : base + 4], "little")
    if name_len > 4 or bytes(buf[base + 4 : base + 4 + name_len]) not in (b"", b"zstd", b"lz4"):
        return False
    data_len = _u64(buf, base + 4 + name_len)
    return 28 + 4 + name_len + 8 + data_len == length


def _next_chunk(buf: Any, size: int, start: int, known: list[int]) -> int | None:
    """Offset of the first chunk record at or after ``start``: from the summary, else by scanning."""
    if known:
        return next((o for o in known if o >= start and _looks_like_chunk(buf, o, size)), None)
    at = start
    while (at := buf.find(b"\x06", at, max(start, size - 9))) >= 0:
        if _looks_like_chunk(buf, at, size):
            return at
        at += 1
    return None


def _metadata_topics(file: Path) -> list[tuple[str, str]]:
    """(topic, type) rows of ``metadata.yaml`` beside ``file``, in its order ([] if none)."""
    meta = file.parent / METADATA
    try:
        info = yaml.safe_load(meta.read_text("utf8"))["rosbag2_bagfile_information"]
        return [
            (str(t["topic_metadata"]["name"]), str(t["topic_metadata"]["type"]))
            for t in info.get("topics_with_message_count") or []
        ]
    except Exception:
        return []


def _scan_messages(file: Path, scan: _Scan) -> Iterator[tuple[int, Any]]:
    """Yield (channel id, mcap Message) in file order, skipping damaged chunks; fills in ``scan``.

    Raises :class:`BagError` (naming the file) for a file that is not MCAP at all: empty, without the
    magic, or without a header record. A damaged chunk (CRC, compression or structure) is skipped and
    reading resumes at the next chunk (from the summary's chunk index if the file has one, else by
    scanning for the next well-formed chunk record); a record cut off at the end is a truncation.
    """
    import mmap

    from mcap.opcode import Opcode
    from mcap.records import Channel, DataEnd, Footer, Header, Message, MessageIndex, Schema

    opcodes = frozenset(int(o) for o in Opcode)
    with open(file, "rb") as handle:
        size = scan.size = os.fstat(handle.fileno()).st_size
        if size < len(MAGIC):
            raise BagError(f"{file}: not an MCAP file ({size} bytes{': empty' if not size else ''})")
        with mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            if buf[: len(MAGIC)] != MAGIC:
                raise BagError(
                    f"{file}: not an MCAP file (it starts with {bytes(buf[:8])!r}, not the MCAP magic)"
                )
            summary = _summary(buf, size)
            known = summary.chunk_offsets if summary else []
            for name, text in (summary.schema_texts if summary else {}).items():
                scan.schema_texts.setdefault(name, text)
            fallback = _metadata_topics(file)
            pos = len(MAGIC)
            lost: list[int] | None = None  # message-index counts after the chunk just skipped

            def settle() -> None:  # account for the messages of the chunk just skipped
                nonlocal lost
                if lost is not None:
                    if not lost:
                        scan.skipped_messages = None  # no message index after it: unknown
                    elif scan.skipped_messages is not None:
                        scan.skipped_messages += sum(lost)
                lost = None

            while pos < size:
                if size - pos < 9:
                    scan.truncated_bytes = size - pos
                    break
                opcode, end = buf[pos], pos + 9 + _u64(buf, pos + 1)
                if pos == len(MAGIC) and (opcode != Opcode.HEADER or end > size):
                    raise BagError(f"{file}: not an MCAP file (no header record after the magic)")
                if opcode not in opcodes or end > size:
                    resume = _next_chunk(buf, size, pos + 1, known)
                    if resume is None and opcode in opcodes:
                        scan.truncated_bytes = size - pos  # the last record, cut off
                    else:
                        scan.damaged_records += 1  # a damaged record header: skip to the next chunk
                    settle()
                    if resume is None:
                        break
                    pos = resume
                    continue
                content = bytes(buf[pos + 9 : end])
                if opcode == Opcode.CHUNK:
                    try:
                        records = _chunk_records(content)
                    except Exception:
                        settle()
                        scan.skipped_chunks += 1
                        lost = []  # its message indexes follow it and say what was lost
                        pos = end
                        continue
                    settle()
                    scan.chunks += 1
                else:
                    try:
                        record = _parse_record(opcode, content)
                    except Exception:
                        scan.damaged_records += 1
                        pos = end
                        continue
                    if isinstance(record, MessageIndex):
                        if lost is not None:
                            lost.append(len(record.records))
                        pos = end
                        continue
                    settle()
                    records = [record]
                for record in records:
                    if isinstance(record, Header):
                        scan.library = record.library
                    elif isinstance(record, Schema):
                        scan.schemas.setdefault(record.id, record.name)
                        scan.schema_texts.setdefault(record.name, _schema_text(record))
                    elif isinstance(record, Channel):
                        if record.id not in scan.channels:
                            msgtype = (
                                scan.schemas.get(record.schema_id)
                                or (summary.schemas.get(record.schema_id, "") if summary else "")
                                or dict(fallback).get(record.topic, "")  # its schema was in a lost chunk
                            )
                            scan.channels[record.id] = (record.topic, msgtype, dict(record.metadata))
                    elif isinstance(record, Message):
                        if record.channel_id not in scan.channels:
                            if summary and record.channel_id in summary.channels:
                                c = summary.channels[record.channel_id]
                                scan.channels[record.channel_id] = (
                                    c.topic,
                                    summary.schemas.get(c.schema_id, ""),
                                    dict(c.metadata),
                                )
                            elif scan.library.startswith(LIBRARY) and 0 < record.channel_id <= len(fallback):
                                # our writer numbers channels 1, 2, ... in the order metadata.yaml lists them
                                topic, msgtype = fallback[record.channel_id - 1]
                                scan.channels[record.channel_id] = (topic, normalize_msgtype(msgtype), {})
                            else:
                                scan.orphans += 1
                                continue
                        if not scan.channels[record.channel_id][1]:
                            scan.orphans += 1  # a channel whose message type was lost
                            continue
                        yield record.channel_id, record
                    elif isinstance(record, Footer):
                        scan.footer = bytes(buf[end : end + len(MAGIC)]) == MAGIC
                        if not scan.footer:
                            scan.truncated_bytes = size - end
                    elif isinstance(record, DataEnd):
                        pass
                if scan.footer:
                    break
                pos = end
            settle()


def _problems(footer: bool, truncated: int, chunks: int, lost: int | None, records: int, orphans: int) -> str:
    """One line saying what is wrong with a bag ('' if nothing)."""
    out = []
    if not footer:
        out.append(
            "truncated: no footer (the recording was cut off"
            + (
                f"; its last {truncated} bytes are an incomplete record)"
                if truncated
                else " after its last chunk)"
            )
        )
    elif truncated:
        out.append(f"truncated: {truncated} bytes missing after the footer")
    if chunks:
        what = "message count unknown" if lost is None else f"{lost} messages"
        out.append(f"{chunks} damaged chunk{'s' if chunks != 1 else ''} skipped ({what})")
    if records:
        out.append(f"{records} damaged record{'s' if records != 1 else ''} skipped")
    if orphans:
        out.append(f"{orphans} messages on channels whose definition was lost")
    return "; ".join(out)


def read_bag(
    path: str | Path, topics: Iterable[str] | None = None, *, allow_truncated: bool = True
) -> Iterator[BagMessage]:
    """Yield the messages of a bag (directory or ``.mcap`` file) in file order (= arrival order).

    A file cut off by a crash is read up to its last complete chunk, and a damaged chunk is skipped
    (reading resumes at the next one), when ``allow_truncated``; otherwise either raises
    :class:`BagError` after the messages before it. A file that is not MCAP (empty, no magic, no header)
    always raises :class:`BagError`. ``topics`` restricts the output to those topic names.
    """
    file = _mcap_file(path)
    wanted = None if topics is None else set(topics)
    scan = _Scan(file)
    known: set[str] = set()
    for channel_id, record in _scan_messages(file, scan):
        topic, msgtype, _ = scan.channels[channel_id]
        if wanted is None or topic in wanted:
            if msgtype not in known:
                known.add(msgtype)
                _register_schema(scan, msgtype)
            yield BagMessage(topic, msgtype, record.log_time, record.publish_time, bytes(record.data))
    if not allow_truncated:
        problems = _scan_problems(scan)
        if problems:
            raise BagError(
                f"{file}: truncated or damaged MCAP ({problems}); "
                "read it with allow_truncated=True or repair it with repair_bag()"
            )


def _schema_text(record: Any) -> str:
    return bytes(record.data).decode("utf8", errors="replace") if record.encoding == SCHEMA_ENCODING else ""


def _register_schema(scan: _Scan, msgtype: str) -> None:
    """Let :func:`deserialize` decode ``msgtype`` from the schema the bag carries (types outside the
    store); a schema that does not parse is left out (decoding then names the type)."""
    text = scan.schema_texts.get(msgtype, "")
    if text and msgtype not in typestore().types:
        try:
            register_definition(msgtype, text)
        except BagError:
            pass


def _scan_problems(scan: _Scan) -> str:
    return _problems(
        scan.footer,
        scan.truncated_bytes,
        scan.skipped_chunks,
        scan.skipped_messages,
        scan.damaged_records,
        scan.orphans,
    )


def _info_from_scan(scan: _Scan, counts: dict[int, int], start: int, end: int) -> BagInfo:
    topics = tuple(
        TopicInfo(scan.channels[c][0], scan.channels[c][1], counts.get(c, 0)) for c in sorted(scan.channels)
    )
    return BagInfo(
        scan.file.parent,
        topics,
        start if end else 0,
        end,
        not _scan_problems(scan),
        _custom_data(scan.file.parent),
        chunks=scan.chunks,
        footer=scan.footer,
        truncated_bytes=scan.truncated_bytes,
        skipped_chunks=scan.skipped_chunks,
        skipped_messages=scan.skipped_messages,
        damaged_records=scan.damaged_records,
        orphan_messages=scan.orphans,
    )


def bag_info(path: str | Path) -> BagInfo:
    """Scan a bag (complete, truncated or with damaged chunks) and summarize its topics, counts, time span
    and what is wrong with it (:attr:`BagInfo.problems`). Raises :class:`BagError` for a non-MCAP file."""
    file = _mcap_file(path)
    scan = _Scan(file)
    counts: dict[int, int] = {}
    start, end = 2**63 - 1, 0
    for channel_id, record in _scan_messages(file, scan):
        counts[channel_id] = counts.get(channel_id, 0) + 1
        start, end = min(start, record.log_time), max(end, record.log_time)
    return _info_from_scan(scan, counts, start, end)


def _backup_path(file: Path, suffix: str) -> Path:
    backup = file.with_name(file.name + suffix)
    n = 1
    while backup.exists():
        backup = file.with_name(f"{file.name}{suffix}.{n}")
        n += 1
    return backup


def repair_bag(path: str | Path) -> BagInfo:
    """Rewrite a bag that a crash cut off or whose chunks are partly damaged as a complete bag, in place.

    Every readable chunk is kept (a damaged one is skipped, reading resumes at the next), and so is
    everything up to the point a crash cut the file off. The repaired file is written beside the
    original and then renamed over it; the original stays as ``<name>.mcap.truncated`` (cut off) or
    ``<name>.mcap.damaged`` (damaged chunks or records), so a repair never leaves the bag unreadable. A
    complete bag is left untouched. Returns the repaired bag's info, with ``repaired_from`` (the
    original's info: what was skipped) and ``backup`` set. A file that is not MCAP raises
    :class:`BagError` and is left alone.
    """
    file = _mcap_file(path)
    bag_dir = file.parent
    scan = _Scan(file)
    messages = list(_scan_messages(file, scan))
    counts: dict[int, int] = {}
    for channel_id, _ in messages:
        counts[channel_id] = counts.get(channel_id, 0) + 1
    times = [m.log_time for _, m in messages]
    before = _info_from_scan(scan, counts, min(times, default=0), max(times, default=0))
    if before.complete:
        return before
    tmp = file.with_name(f".{file.name}.repairing")
    rows: list[tuple[str, str, str, int]] = []
    try:
        _write_repaired(tmp, scan, messages, counts, rows)
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing half-written is left beside the bag
        raise
    damaged = before.skipped_chunks or before.damaged_records or before.orphan_messages
    backup = _backup_path(file, ".damaged" if damaged else ".truncated")
    try:
        os.link(file, backup)  # keep the original under a new name; the bag's own name stays readable
    except OSError:
        shutil.copy2(file, backup)
    tmp.replace(file)
    _write_yaml_atomic(
        bag_dir / METADATA,
        _metadata_dict(file.name, rows, before.start_ns, before.end_ns, _custom_data(bag_dir)),
    )
    return replace(bag_info(bag_dir), repaired_from=before, backup=backup)


def _write_repaired(
    tmp: Path,
    scan: _Scan,
    messages: list[tuple[int, Any]],
    counts: dict[int, int],
    rows: list[tuple[str, str, str, int]],
) -> None:
    """Write ``messages`` as a complete MCAP file ``tmp`` (fsync'ed); appends the metadata rows."""
    from mcap.writer import CompressionType, Writer

    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=f"{LIBRARY} (repaired)")
        schema_ids: dict[str, int] = {}
        channel_ids: dict[int, int] = {}
        for old_id in sorted(scan.channels):
            topic, msgtype, meta = scan.channels[old_id]
            if not msgtype:
                continue  # its type was lost: its messages were counted as orphans
            msgtype = normalize_msgtype(msgtype)
            if msgtype not in schema_ids:
                text = scan.schema_texts.get(msgtype) or message_definition(msgtype)[0]
                _register_schema(scan, msgtype)  # its hash for metadata.yaml
                schema_ids[msgtype] = writer.register_schema(msgtype, SCHEMA_ENCODING, text.encode())
            qos = meta.get("offered_qos_profiles") or _qos_yaml()
            channel_meta = {"offered_qos_profiles": qos}
            if meta.get("topic_type_hash"):
                channel_meta["topic_type_hash"] = meta["topic_type_hash"]
            channel_ids[old_id] = writer.register_channel(
                topic, MESSAGE_ENCODING, schema_ids[msgtype], channel_meta
            )
            rows.append((topic, msgtype, qos, counts.get(old_id, 0)))
        for channel_id, m in messages:
            writer.add_message(channel_ids[channel_id], m.log_time, bytes(m.data), m.publish_time)
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
