"""Bag writer/reader round trips, crash tolerance and repair (no ROS processes)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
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
