"""Bag writer/reader round trips, crash tolerance and repair (no ROS processes)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__String as String

from cert_mppi_ros.data import bag
from cert_mppi_ros.data.bag import BagError, BagWriter, bag_info, read_bag, repair_bag

STRING = "std_msgs/msg/String"


def _write(path, n=50, flush_every=0, **kwargs):
    writer = BagWriter(path, **kwargs)
    writer.add_topic("/a", STRING)
    writer.add_topic("/b", "std_msgs/String", transient_local=True, depth=1)
    for i in range(n):
        writer.write("/a" if i % 2 == 0 else "/b", bag.serialize(String(data=f"m{i}"), STRING), 1_000 + i)
        if flush_every and (i + 1) % flush_every == 0:
            writer.flush()
    return writer


def test_round_trip_rosbags_and_mcap_readers(tmp_path):
    writer = _write(tmp_path / "b", custom_data={"k": "v"})
    info = writer.close()
    assert info.complete and info.message_count == 50 and info.count("/a") == 25

    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "b") as reader:
        assert reader.message_count == 50
        assert {c.topic: c.msgcount for c in reader.connections} == {"/a": 25, "/b": 25}
        texts = [bag.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()]
        assert reader.ros_distro == "jazzy"
    assert texts == [f"m{i}" for i in range(50)]

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(tmp_path / "b" / "b.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        decoded = [m.data for _, _, _, m in reader.iter_decoded_messages()]
        assert reader.get_summary().statistics.message_count == 50
    assert decoded == texts
    assert [m.data for m in read_bag(tmp_path / "b", ["/b"])][:1] == [
        bag.serialize(String(data="m1"), STRING)
    ]
    assert bag_info(tmp_path / "b").custom_data == {"k": "v"}


def test_truncated_file_reads_up_to_last_flushed_chunk_and_repairs(tmp_path):
    writer = _write(tmp_path / "b", n=40, flush_every=10, compression="none")
    # simulate a crash: the file as it is on disk now (4 complete chunks), plus a partial record
    shutil.copy(writer.mcap_path, tmp_path / "copy.mcap")
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    data = (tmp_path / "copy.mcap").read_bytes()
    (crashed / "crashed.mcap").write_bytes(data + b"\x06\x00\x01")  # a chunk opcode cut off mid-length
    shutil.copy(tmp_path / "b" / "metadata.yaml", crashed / "metadata.yaml")
    writer.close()

    with pytest.raises(BagError, match="truncated"):
        list(read_bag(crashed / "crashed.mcap", allow_truncated=False))
    texts = [bag.deserialize(m.data, m.msgtype).data for m in read_bag(crashed / "crashed.mcap")]
    assert texts == [f"m{i}" for i in range(40)]
    assert not bag_info(crashed / "crashed.mcap").complete

    # metadata.yaml names b.mcap; point it at the crashed file like a recorder's own directory would
    meta = (crashed / "metadata.yaml").read_text().replace("b.mcap", "crashed.mcap")
    (crashed / "metadata.yaml").write_text(meta)
    info = repair_bag(crashed)
    assert info.complete and info.message_count == 40
    from rosbags.rosbag2 import Reader

    with Reader(crashed) as reader:
        assert reader.message_count == 40
    assert (crashed / "crashed.mcap.truncated").is_file()


def test_unflushed_tail_is_lost_but_the_rest_reads(tmp_path):
    writer = _write(tmp_path / "b", n=30, flush_every=20, compression="zstd", flush_period=3600.0)
    data = writer.mcap_path.read_bytes()  # 20 flushed, 10 still in the open chunk (in memory)
    crashed = tmp_path / "c.mcap"
    crashed.write_bytes(data)
    writer.close()
    assert len(list(read_bag(crashed))) == 20


def test_writer_refuses_bad_use(tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "exists")
    writer = BagWriter(tmp_path / "w")
    with pytest.raises(BagError, match="not in the ROS 2 Jazzy type store"):
        writer.add_topic("/x", "no_pkg/msg/Nothing")
    with pytest.raises(BagError, match="was not added"):
        writer.write("/x", b"\x00\x01\x00\x00", 1)
    writer.add_topic("/x", STRING)
    with pytest.raises(BagError, match="was added as"):
        writer.add_topic("/x", "std_msgs/msg/Float64")
    writer.close()
    with pytest.raises(BagError, match="closed"):
        writer.write("/x", b"", 1)
    with pytest.raises(BagError, match="does not exist"):
        list(read_bag(tmp_path / "missing"))
    with pytest.raises(BagError, match="cannot decode"):
        bag.deserialize(b"\x00\x01\x00\x00\xff", "nav_msgs/msg/Odometry")


def test_metadata_is_rewritten_at_each_flush(tmp_path):
    writer = _write(tmp_path / "b", n=10)
    writer.flush()
    import yaml

    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == 10 and meta["storage_identifier"] == "mcap"
    writer.close()
    assert np.isclose(bag_info(tmp_path / "b").duration_s, 9e-9)


def _fake_package(root):
    """fake_msgs/msg/Thing (a relative and two store dependencies) and fake_msgs/msg/Part under ``root``."""
    msg = root / "fake_msgs" / "msg"
    msg.mkdir(parents=True)
    (msg / "Thing.msg").write_text(
        "# a type no store knows\nstd_msgs/Header header\nPart[] parts  # same package\n"
        "float64 LIMIT=1.5\nstring label\n"
    )
    (msg / "Part.msg").write_text("int32 id\ngeometry_msgs/Point where\n")
    return root


def test_a_type_outside_the_store_is_read_from_its_msg_files_and_decodes_everywhere(tmp_path):
    roots = [_fake_package(tmp_path / "share")]
    found = bag.find_message_definition("fake_msgs/msg/Thing", roots)
    assert found.source == str(roots[0] / "fake_msgs" / "msg" / "Thing.msg")
    assert found.text.startswith("# a type no store knows\nstd_msgs/Header header\n")
    names = [line for line in found.text.splitlines() if line.startswith("MSG: ")]
    # depth first, dependencies sorted, each once (as rosbag2's LocalMessageDefinitionSource writes them)
    assert names == [
        "MSG: fake_msgs/Part",
        "MSG: geometry_msgs/Point",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    assert found.text.count("=" * 80 + "\n") == 4 and found.type_hash.startswith("RIHS01_")

    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    thing = bag.typestore().types["fake_msgs/msg/Thing"]
    part = bag.typestore().types["fake_msgs/msg/Part"]
    point = bag.typestore().types["geometry_msgs/msg/Point"]
    header = bag.typestore().types["std_msgs/msg/Header"]
    time_ = bag.typestore().types["builtin_interfaces/msg/Time"]
    msg = thing(
        header=header(stamp=time_(sec=3, nanosec=4), frame_id="map"),
        parts=[part(id=7, where=point(x=1.0, y=2.0, z=3.0))],
        label="x",
    )
    data = bag.serialize(msg, "fake_msgs/msg/Thing")
    writer = BagWriter(tmp_path / "b")
    writer.add_topic(
        "/thing",
        "fake_msgs/msg/Thing",
        offered_qos=[bag.qos_profile(reliability="best_effort")],
        definition=found,
    )
    writer.write("/thing", data, 10)
    writer.close()

    # rosbags, with a store of its own: the definition comes from the bag
    from rosbags.rosbag2 import Reader

    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(tmp_path / "b") as reader:
        (conn,) = reader.connections
        assert (
            conn.msgtype == "fake_msgs/msg/Thing"
            and conn.ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"
        )
        store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        decoded = [store.deserialize_cdr(raw, conn.msgtype) for _, _, raw in reader.messages()]
    assert decoded[0].parts[0].where.y == 2.0 and decoded[0].header.frame_id == "map"

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(tmp_path / "b" / "b.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        (m,) = [m for _, _, _, m in reader.iter_decoded_messages()]
    assert m.parts[0].id == 7 and m.header.stamp.sec == 3 and m.label == "x"
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["topics_with_message_count"][0]["topic_metadata"]["type_description_hash"] == found.type_hash


def test_a_missing_definition_names_the_type_and_where_it_was_looked_for(tmp_path):
    roots = [_fake_package(tmp_path / "share")]
    with pytest.raises(
        BagError, match=r"'fake_msgs/msg/Nope' is not in the ROS 2 Jazzy type store.*Nope\.msg"
    ):
        bag.find_message_definition("fake_msgs/msg/Nope", roots)
    (roots[0] / "fake_msgs" / "msg" / "Broken.msg").write_text("fake_msgs/Gone gone\n")
    with pytest.raises(BagError, match=r"'fake_msgs/msg/Gone' \(a field type of fake_msgs/msg/Broken\)"):
        bag.find_message_definition("fake_msgs/msg/Broken", roots)
    (roots[0] / "fake_msgs" / "msg" / "Garbage.msg").write_text("int32[ oops\n")
    with pytest.raises(BagError, match=r"Garbage.msg.*does not parse"):
        bag.find_message_definition("fake_msgs/msg/Garbage", roots)


def test_an_installed_type_outside_the_store_is_found_beside_its_python_package():
    # nav_msgs/msg/Goals (Jazzy) is not in rosbags' store; the ROS wheels install its .msg under share/
    assert "nav_msgs/msg/Goals" not in bag._store_types()
    found = bag.find_message_definition("nav_msgs/msg/Goals")
    assert found.source.endswith("share/nav_msgs/msg/Goals.msg")
    import json

    # rosidl's own hash of it, shipped beside the .msg (what its publishers advertise on the graph)
    hashes = json.loads(Path(found.source).with_suffix(".json").read_text())["type_hashes"]
    assert found.type_hash == next(h["hash_string"] for h in hashes if h["type_name"] == found.msgtype)
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Goals
    from rclpy.serialization import serialize_message

    goals = Goals(goals=[PoseStamped(), PoseStamped()])
    goals.goals[1].pose.position.x = 4.5
    goals.header.frame_id = "map"
    decoded = bag.deserialize(serialize_message(goals), found.msgtype)  # rclpy's CDR, our codec
    assert decoded.goals[1].pose.position.x == 4.5 and decoded.header.frame_id == "map"


def test_offered_qos_profiles_are_stored_in_rosbag2s_layout_and_late_ones_reach_metadata(tmp_path):
    writer = BagWriter(tmp_path / "q")
    first = bag.qos_profile(
        history="unknown", depth=0, durability="transient_local", lifespan_ns=10_000_000_000
    )
    writer.add_topic("/t", STRING, offered_qos=[first])
    late = bag.qos_profile(reliability="best_effort", deadline_ns=2**63 - 1)
    writer.set_offered_qos("/t", [first, late])
    writer.write("/t", bag.serialize(String(data="a"), STRING), 5)
    writer.close()
    meta = yaml.safe_load((tmp_path / "q" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    profiles = meta["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"]
    assert [list(p) for p in profiles] == [list(bag.QOS_KEYS)] * 2
    assert profiles[0]["durability"] == "transient_local" and profiles[0]["lifespan"] == {
        "sec": 10,
        "nsec": 0,
    }
    assert profiles[1]["reliability"] == "best_effort"
    assert profiles[1]["deadline"] == {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE
    from mcap.reader import make_reader

    with open(tmp_path / "q" / "q.mcap", "rb") as handle:
        (channel,) = make_reader(handle).get_summary().channels.values()
    assert yaml.safe_load(channel.metadata["offered_qos_profiles"]) == [first]  # channels are immutable
    assert channel.metadata["topic_type_hash"] == bag.message_definition(STRING)[1]
    with pytest.raises(BagError, match=r"offered_qos_profiles\[0\] lacks \['history'"):
        bag.qos_yaml([{"depth": 1}])
    with pytest.raises(BagError, match="QoS reliability=None"):
        bag.qos_profile(reliability=None)


def test_a_crashed_bag_of_a_type_outside_the_store_repairs_with_its_own_schema(tmp_path):
    found = bag.find_message_definition("fake_msgs/msg/Thing", [_fake_package(tmp_path / "share")])
    writer = BagWriter(tmp_path / "b", compression="none")
    writer.add_topic("/thing", found.msgtype, definition=found)
    thing = bag.typestore().types[found.msgtype]
    header = bag.typestore().types["std_msgs/msg/Header"]
    time_ = bag.typestore().types["builtin_interfaces/msg/Time"]
    for i in range(3):
        msg = thing(header=header(stamp=time_(sec=i, nanosec=0), frame_id="f"), parts=[], label=str(i))
        writer.write("/thing", bag.serialize(msg, found.msgtype), 100 + i)
    writer.flush()
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    (crashed / "crashed.mcap").write_bytes(writer.mcap_path.read_bytes())  # no summary, no footer
    writer.close()
    info = repair_bag(crashed)  # the schema comes from the file: no search roots needed
    assert info.complete and info.count("/thing") == 3
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(crashed / "crashed.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        schema = next(iter(reader.get_summary().schemas.values()))
        labels = [m.label for _, _, _, m in reader.iter_decoded_messages()]
    assert schema.data.decode() == found.text and labels == ["0", "1", "2"]
    meta = yaml.safe_load((crashed / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["topics_with_message_count"][0]["topic_metadata"]["type_description_hash"] == found.type_hash
