"""The recorder the ROS way, as a real process over DDS: offered QoS matched and stored, /clock and /rosout,
a type outside rosbags' store, a late publisher with a weaker QoS, a type without a definition."""

from __future__ import annotations

import itertools
import os
import sys

import pytest
import yaml

from cert_mppi_ros.data import bag
from cert_mppi_ros.data.bag import bag_info, deserialize, read_bag
from cert_mppi_ros.nodes.recorder import DEFAULT_TOPICS, ROSOUT
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import status_level, status_values
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(311)
BEST_EFFORT = "/qos_test/best_effort"
LATCHED = "/qos_test/latched"
GOALS = "/qos_test/goals"  # nav_msgs/msg/Goals: not in rosbags' Jazzy store
WANTED = [BEST_EFFORT, LATCHED, GOALS, topics.CLOCK, ROSOUT]


def _profile(reliable: bool, latched: bool, depth: int):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _recorder_statuses(diags):
    return [s for _, a in diags for s in a.status if is_node_status(s.name, "recorder")]


def _metadata_topics(bag_dir):
    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}


def test_default_topics_add_clock_and_rosout_to_the_demos():
    assert DEFAULT_TOPICS[: len(topics.RECORDED)] == topics.RECORDED
    assert topics.CLOCK in DEFAULT_TOPICS and ROSOUT in DEFAULT_TOPICS


def test_recorder_matches_and_stores_offered_qos_records_clock_rosout_and_a_non_store_type(tmp_path):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Goals
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain, name="qos_probe") as probe:
        node = probe.node
        diags = probe.subscribe(topics.DIAGNOSTICS)
        be_pub = node.create_publisher(String, BEST_EFFORT, _profile(False, False, 5))
        tl_pub = node.create_publisher(String, LATCHED, _profile(True, True, 1))
        goals_pub = node.create_publisher(Goals, GOALS, _profile(True, False, 10))
        clock_pub = node.create_publisher(Clock, topics.CLOCK, _profile(True, False, 10))
        tl_pub.publish(String(data="latched before the recorder started"))
        node.get_logger().info("qos-test marker before")  # /rosout keeps it (transient local, 10 s)
        bag_dir = tmp_path / "bag"
        launch.start("recorder", {"output": str(bag_dir), "flush_period": 0.2, "topics": WANTED})
        pubs = (be_pub, tl_pub, goals_pub, clock_pub)
        assert probe.spin_until(
            lambda: all(p.get_subscription_count() >= 1 for p in pubs) and node.count_subscribers(ROSOUT),
            30,
            launch.check_alive,
        ), launch.nodes["recorder"].log()
        probe.spin(0.3)
        for i in range(20):
            be_pub.publish(String(data=f"be {i}"))
            clock_pub.publish(Clock(clock=type(Clock().clock)(sec=i)))
            if i < 5:
                goals = Goals(goals=[PoseStamped(), PoseStamped()])
                goals.goals[1].pose.position.x = float(i)
                goals.header.frame_id = "map"
                goals_pub.publish(goals)
            probe.spin(0.02)
        node.get_logger().info("qos-test marker after")

        # a late publisher offering less (best effort, volatile): the recorder resubscribes to get it too
        late_pub = node.create_publisher(String, LATCHED, _profile(False, False, 10))
        assert probe.spin_until(lambda: late_pub.get_subscription_count() >= 1, 30, launch.check_alive), (
            launch.nodes["recorder"].log()
        )
        for i in range(3):  # while the old subscription still overlaps the new one: written once
            tl_pub.publish(String(data=f"latched again {i}"))
        for i in range(5):
            late_pub.publish(String(data=f"late {i}"))
            probe.spin(0.02)
        probe.spin(1.5)  # > RETIRE_AFTER + a discovery period + a flush
        graph_hash = str(node.get_publishers_info_by_topic(GOALS)[0].topic_type_hash)
        assert launch.stop("recorder") == 0
        probe.spin(0.5)

    info = bag_info(bag_dir)
    assert info.complete, info.problems
    meta = _metadata_topics(bag_dir)
    assert set(meta) == set(WANTED)
    offered = {t: m["topic_metadata"]["offered_qos_profiles"] for t, m in meta.items()}
    for profiles in offered.values():
        assert profiles and all(list(p) == list(bag.QOS_KEYS) for p in profiles)
    # DDS discovery does not carry history/depth: rosbag2 stores them as the graph reports them
    assert [(p["reliability"], p["durability"], p["history"], p["depth"]) for p in offered[BEST_EFFORT]] == [
        ("best_effort", "volatile", "unknown", 0)
    ]
    assert [(p["reliability"], p["durability"]) for p in offered[LATCHED]] == [
        ("reliable", "transient_local"),
        ("best_effort", "volatile"),  # the late publisher, added
    ]
    assert [(p["reliability"], p["durability"]) for p in offered[topics.CLOCK]] == [("reliable", "volatile")]
    # rcl's /rosout publishers: reliable, transient local, lifespan 10 s (the probe's and the recorder's)
    assert len(offered[ROSOUT]) >= 2
    assert all(
        (p["reliability"], p["durability"], p["lifespan"])
        == ("reliable", "transient_local", {"sec": 10, "nsec": 0})
        for p in offered[ROSOUT]
    )
    assert all(p["deadline"] == {"sec": 9223372036, "nsec": 854775807} for p in offered[BEST_EFFORT])

    texts = [deserialize(m.data, m.msgtype).data for m in read_bag(bag_dir, [BEST_EFFORT])]
    assert texts == [f"be {i}" for i in range(20)]
    latched = [deserialize(m.data, m.msgtype).data for m in read_bag(bag_dir, [LATCHED])]
    assert latched.count("latched before the recorder started") == 1
    assert sorted(t for t in latched if t.startswith("latched again")) == [
        f"latched again {i}" for i in range(3)
    ]
    assert [t for t in latched if t.startswith("late")] == [f"late {i}" for i in range(5)]
    assert [deserialize(m.data, m.msgtype).clock.sec for m in read_bag(bag_dir, [topics.CLOCK])] == list(
        range(20)
    )
    logs = [deserialize(m.data, m.msgtype) for m in read_bag(bag_dir, [ROSOUT])]
    mine = [log.msg for log in logs if log.name == "qos_probe"]
    assert "qos-test marker before" in mine and "qos-test marker after" in mine
    assert any(log.name == "recorder" for log in logs)

    statuses = _recorder_statuses(diags)
    last = status_values(statuses[-1])
    assert int(last["resubscribed"]) >= 1
    assert (
        f"{LATCHED}=best_effort/volatile" in last["qos"]
        and f"{BEST_EFFORT}=best_effort/volatile" in last["qos"]
    )
    assert f"{ROSOUT}=reliable/transient_local" in last["qos"]
    print(f"measured: duplicates dropped {last['duplicates_dropped']}, resubscribed {last['resubscribed']}")

    # nav_msgs/Goals: schema from the installed .msg, read back by rosbags (own store) and mcap_ros2
    assert meta[GOALS]["message_count"] == 5
    assert meta[GOALS]["topic_metadata"]["type_description_hash"] == graph_hash
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    assert "nav_msgs/msg/Goals" not in store.types
    with Reader(bag_dir) as reader:
        (conn,) = [c for c in reader.connections if c.topic == GOALS]
        assert conn.msgdef.data.startswith("# An array of navigation goals")
        assert "MSG: geometry_msgs/PoseStamped" in conn.msgdef.data
        store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        xs = [
            store.deserialize_cdr(raw, conn.msgtype).goals[1].pose.position.x
            for _, _, raw in reader.messages([conn])
        ]
    assert xs == [float(i) for i in range(5)]
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(bag_dir / "bag.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        decoded = [m for _, _, _, m in reader.iter_decoded_messages(topics=[GOALS])]
    assert [m.goals[1].pose.position.x for m in decoded] == xs and decoded[0].header.frame_id == "map"


def test_a_type_without_a_definition_is_reported_and_skipped_and_the_rest_recorded(tmp_path):
    """nav_msgs as a Python package without its share directory (a stub in front of the real one that
    still imports its classes): the recorder can subscribe but finds no Goals.msg."""
    from nav_msgs.msg import Goals
    from std_msgs.msg import String

    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    stub = tmp_path / "prefix" / "lib" / version / "site-packages"
    (stub / "nav_msgs").mkdir(parents=True)
    (stub / "nav_msgs" / "__init__.py").write_text(
        "import pkgutil\n__path__ = pkgutil.extend_path(__path__, __name__)\n"
    )
    env = {
        "PYTHONPATH": os.pathsep.join(filter(None, [str(stub), os.environ.get("PYTHONPATH")])),
        "AMENT_PREFIX_PATH": "",  # no ament index either: nothing knows where Goals.msg is
    }
    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs", env=env) as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        goals_pub = probe.node.create_publisher(Goals, GOALS, 10)
        be_pub = probe.node.create_publisher(String, BEST_EFFORT, _profile(False, False, 5))
        bag_dir = tmp_path / "bag"
        launch.start(
            "recorder", {"output": str(bag_dir), "flush_period": 0.2, "topics": [GOALS, BEST_EFFORT]}
        )

        def warned():
            return any(
                status_level(s) == "WARN" and "nav_msgs/msg/Goals" in s.message
                for s in _recorder_statuses(diags)
            )

        assert probe.spin_until(warned, 30, launch.check_alive), launch.nodes["recorder"].log()
        assert probe.spin_until(lambda: be_pub.get_subscription_count() >= 1, 30, launch.check_alive)
        probe.spin(0.3)
        for i in range(10):
            goals_pub.publish(Goals())
            be_pub.publish(String(data=f"be {i}"))
            probe.spin(0.02)
        probe.spin(0.5)
        assert launch.nodes["recorder"].alive()
        assert goals_pub.get_subscription_count() == 0  # skipped: not subscribed
        assert launch.stop("recorder") == 0
    warning = next(s for s in _recorder_statuses(diags) if status_level(s) == "WARN")
    assert f"cannot record {GOALS} (nav_msgs/msg/Goals)" in warning.message
    assert "Goals.msg" in warning.message or "share directory" in warning.message
    assert warning.message.startswith("recording to ")  # the driver's "is it recording" check still holds
    assert GOALS in status_values(warning)["skipped"]
    info = bag_info(bag_dir)
    assert info.complete and info.count(BEST_EFFORT) == 10 and GOALS not in {t.name for t in info.topics}
