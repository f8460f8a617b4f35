"""``cert-mppi echo TOPIC``: print a topic's messages as YAML (what ``ros2 topic echo`` does; ros2cli is
not available from wheels). ``--bag BAG`` prints the topic's messages from a recorded bag instead."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "echo",
        help="print a topic's messages as YAML (like `ros2 topic echo`), live or from a bag",
        description="Subscribe to TOPIC (type and durability taken from its publishers, so a latched topic "
        "such as /certificate/status prints its last message at once) and print each message as YAML "
        "separated by '---'. Exit status 0, or 1 when --timeout passes without the requested messages.",
    )
    parser.add_argument("topic", help="topic name, e.g. /certificate/status")
    parser.add_argument("--count", type=int, default=0, help="exit after this many messages (default: never)")
    parser.add_argument("--once", action="store_true", help="same as --count 1")
    parser.add_argument(
        "--timeout", type=float, default=0.0, help="give up after this many seconds (0: never)"
    )
    parser.add_argument("--type", default="", help="message type (pkg/msg/Type) if no publisher is up yet")
    parser.add_argument("--bag", default="", help="read TOPIC from this bag directory instead of from DDS")
    parser.add_argument("--no-arr", action="store_true", help="print arrays longer than 16 as '<N values>'")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    count = 1 if args.once else int(args.count)
    if args.bag:
        return _echo_bag(args, count)
    return _echo_live(args, count)


def to_plain(msg: object, short_arrays: bool = False) -> object:
    """A message (rclpy or rosbags) as plain dicts/lists/numbers for YAML; byte fields become integers."""
    import dataclasses

    import numpy as np

    if hasattr(msg, "get_fields_and_field_types"):
        return {name: to_plain(getattr(msg, name), short_arrays) for name in msg.get_fields_and_field_types()}
    if dataclasses.is_dataclass(msg) and not isinstance(msg, type):
        return {
            f.name: to_plain(getattr(msg, f.name), short_arrays)
            for f in dataclasses.fields(msg)
            if not f.name.startswith("__") and not f.name.isupper()  # skip constants
        }
    if isinstance(msg, bytes | bytearray):
        return msg[0] if len(msg) == 1 else list(msg)
    if isinstance(msg, np.ndarray) or (hasattr(msg, "tolist") and not isinstance(msg, str)):
        values = np.asarray(msg).tolist()
        if short_arrays and isinstance(values, list) and len(values) > 16:
            return f"<{len(values)} values>"
        return values
    if isinstance(msg, list | tuple):
        if short_arrays and len(msg) > 16 and not hasattr(msg[0], "get_fields_and_field_types"):
            return f"<{len(msg)} values>"
        return [to_plain(m, short_arrays) for m in msg]
    if isinstance(msg, np.generic):
        return msg.item()
    return msg


def _dump(msg: object, short: bool) -> str:
    import yaml

    return yaml.safe_dump(to_plain(msg, short), sort_keys=False, default_flow_style=None, width=100)


def _echo_bag(args: argparse.Namespace, count: int) -> int:
    from ..data.bag import BagError, deserialize, read_bag

    printed = 0
    for message in read_bag(args.bag, [args.topic]):
        print(_dump(deserialize(message.data, message.msgtype), args.no_arr) + "---", flush=True)
        printed += 1
        if count and printed >= count:
            break
    if printed == 0:
        raise BagError(f"bag {args.bag!r} holds no message on {args.topic!r}")
    return 0


def _echo_live(args: argparse.Namespace, count: int) -> int:
    import os
    import time

    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from cert_mppi_ros.ros import topics

    from ..core.errors import ConfigError

    rclpy.init()
    try:
        node = rclpy.create_node(f"cert_mppi_echo_{os.getpid()}")
        start = time.monotonic()
        deadline = start + args.timeout if args.timeout > 0 else float("inf")
        msgtype = args.type or None
        while msgtype is None and time.monotonic() < min(deadline, start + 5.0):
            found = dict(node.get_topic_names_and_types()).get(args.topic)
            if found:
                msgtype = found[0]
                break
            rclpy.spin_once(node, timeout_sec=0.1)
        msgtype = msgtype or topics.TYPES.get(args.topic)
        if msgtype is None:
            raise ConfigError(f"topic {args.topic!r} has no publisher yet; give its type with --type")
        try:
            cls = topics.message_class(msgtype)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        infos = node.get_publishers_info_by_topic(args.topic)
        latched = args.topic in topics.LATCHED or any(
            i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos
        )
        best_effort = bool(infos) and all(
            i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos
        )
        profile = QoSProfile(
            depth=10,
            reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        printed = [0]

        def on_message(msg: object) -> None:
            if count and printed[0] >= count:
                return
            print(_dump(msg, args.no_arr) + "---", flush=True)
            printed[0] += 1

        node.create_subscription(cls, args.topic, on_message, profile)
        while (not count or printed[0] < count) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        node.destroy_node()
        if count and printed[0] < count:
            return 1
        return 0
    finally:
        rclpy.try_shutdown()
