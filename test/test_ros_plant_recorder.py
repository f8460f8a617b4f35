"""Plant and recorder as real processes over DDS: lockstep determinism, bags, SIGINT/SIGKILL, bad input."""

from __future__ import annotations

import itertools
import signal
import time

import numpy as np
import pytest

from cert_mppi_ros.data.bag import bag_info, deserialize, read_bag, repair_bag
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.scenario import double_lane_change_scenario
from cert_mppi_ros.plants.simulate import run_closed_loop
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.conversions import (
    stamp_to_ns,
    state_from_odometry,
    status_level,
    status_values,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.ros.gate import is_call_stamp
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(11)
COMMAND = np.array([0.04, 0.5])


@pytest.fixture
def ros(tmp_path):
    domain = domain_id_for(offset=next(_offsets) * 7)
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        yield launch, probe


def _statuses(diags, name):
    return [s for _, a in diags for s in a.status if is_node_status(s.name, name)]


def _answer_calls(probe, command=COMMAND):
    """Act as a controller: answer every call-step state with ``command``."""
    pub = probe.publisher(topics.COMMAND)

    def on_state(msg):
        stamp = stamp_to_ns(msg.header.stamp)
        if is_call_stamp(stamp, 0.02, 20.0):
            pub.publish(vector_from_array(command, stamp, "base_link"))

    probe.node.create_subscription(
        topics.message_class(topics.TYPES[topics.ODOM_TRUE]), topics.ODOM_TRUE, on_state, 200
    )


def test_lockstep_plant_matches_offline_closed_loop_and_records_a_bag(ros, tmp_path):
    launch, probe = ros
    truth = probe.subscribe(topics.ODOM_TRUE)
    _answer_calls(probe)
    bag_dir = tmp_path / "bag"
    launch.start("recorder", {"output": str(bag_dir), "flush_period": 0.2})
    launch.start(
        "plant",
        {"duration": 2.0, "wait_for": ["/plant/odom_true:2", "/plant/odom_measured:1"], "start_delay": 0.5},
    )
    assert probe.spin_until(
        lambda: truth and stamp_to_ns(truth[-1][1].header.stamp) >= 2_000_000_000, 40, launch.check_alive
    ), "the lockstep plant did not finish"
    probe.spin(0.5)
    states = np.array([state_from_odometry(m, "bicycle") for _, m in truth])

    class Constant:
        def reset(self):
            pass

        def command(self, time, state, extrinsic):
            return COMMAND

    offline = run_closed_loop(make_plant("bicycle"), double_lane_change_scenario(duration=2.0), Constant())
    assert states.shape == offline.states.shape
    states[:, 2] = np.unwrap(states[:, 2])
    np.testing.assert_allclose(states, offline.states, atol=1e-9)

    assert probe.spin_until(lambda: probe.node.count_subscribers("/rosout") >= 1, 10, launch.check_alive)
    probe.node.get_logger().info("while recording")  # /rosout is recorded by default
    probe.spin(0.5)
    assert launch.stop("recorder") == 0  # SIGINT finalizes the bag
    info = bag_info(bag_dir)
    assert info.complete
    assert info.count(topics.ODOM_TRUE) == 101 and info.count(topics.ODOM_MEASURED) == 101
    assert info.count(topics.REFERENCE_PATH) == 1
    from rosbags.rosbag2 import Reader

    with Reader(bag_dir) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts[topics.CONTROL_APPLIED] == 101
    applied = [deserialize(m.data, m.msgtype) for m in read_bag(bag_dir, [topics.CONTROL_APPLIED])]
    assert applied[0].vector.x == 0.0 and applied[-1].vector.x == pytest.approx(COMMAND[0])
    measured = [deserialize(m.data, m.msgtype) for m in read_bag(bag_dir, [topics.ODOM_MEASURED])]
    assert measured[10].pose.covariance[0] == pytest.approx(0.1**2)  # koopman.training's default R
    # recorded by default besides the demo's topics: the plant's clock and every node's log
    clock = [deserialize(m.data, m.msgtype).clock for m in read_bag(bag_dir, [topics.CLOCK])]
    assert clock and clock[-1].sec == 2 and clock[-1].nanosec == 0, clock[-1:]
    logs = [deserialize(m.data, m.msgtype) for m in read_bag(bag_dir, ["/rosout"])]
    assert [log.msg for log in logs if log.name == probe.node.get_name()] == ["while recording"]
    # what the plant's publishers offered, as the graph reports it (rosbag2's layout)
    import yaml

    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    offered = {
        t["topic_metadata"]["name"]: [
            (p["reliability"], p["durability"]) for p in t["topic_metadata"]["offered_qos_profiles"]
        ]
        for t in meta["topics_with_message_count"]
    }
    assert offered[topics.ODOM_TRUE] == [("reliable", "volatile")]
    assert offered[topics.REFERENCE_PATH] == [("reliable", "transient_local")]
    assert ("reliable", "transient_local") in offered["/rosout"]  # rcl's /rosout publishers


def test_recorder_sigterm_finalizes_and_sigkill_leaves_a_readable_bag(ros, tmp_path):
    launch, probe = ros
    pub = probe.publisher(topics.EXTRINSIC)
    for name, sig in (("term", signal.SIGTERM), ("kill", signal.SIGKILL)):
        bag_dir = tmp_path / name
        rec = launch.start(
            "recorder",
            {"output": str(bag_dir), "flush_period": 0.2, "topics": [topics.EXTRINSIC]},
            name=f"rec_{name}",
        )
        assert probe.wait_for_subscribers(topics.EXTRINSIC, 1, 20), launch.nodes[f"rec_{name}"].log()
        sent = 0
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            pub.publish(vector_from_array([0.9, 1.0], sent * 20_000_000))
            sent += 1
            probe.spin(0.01)
        probe.spin(0.6)  # > flush_period: everything sent is flushed
        rec.signal(sig)
        rec.process.wait(10)
        if sig == signal.SIGTERM:
            assert rec.process.returncode == 0
            info = bag_info(bag_dir)
            assert info.complete and info.count(topics.EXTRINSIC) == sent
        else:
            info = bag_info(bag_dir)
            assert not info.complete
            got = [deserialize(m.data, m.msgtype).header.stamp for m in read_bag(bag_dir)]
            assert len(got) == sent, f"SIGKILL lost flushed messages: {len(got)} of {sent}"
            assert repair_bag(bag_dir).complete
            from rosbags.rosbag2 import Reader

            with Reader(bag_dir) as reader:
                assert reader.message_count == sent


def test_plant_drops_bad_commands_and_stays_up(ros):
    launch, probe = ros
    diags = probe.subscribe(topics.DIAGNOSTICS)
    truth = probe.subscribe(topics.ODOM_TRUE)
    pub = probe.publisher(topics.COMMAND)
    launch.start("plant", {"duration": 1.0, "wait_for": ["/plant/odom_true:1"]})
    assert probe.spin_until(lambda: len(truth) >= 1, 120, launch.check_alive)  # step 0, awaiting command 0
    probe.wait_for_subscribers(topics.COMMAND, 1, 10)
    bad = [
        vector_from_array([0.0, 0.0], 0, "map"),  # wrong frame
        vector_from_array([0.0, 0.0], 0, "base_link"),
    ]
    bad[1].vector.y = float("nan")
    for msg in bad:
        pub.publish(msg)
    assert probe.spin_until(
        lambda: any(
            "dropped_frame_id" in status_values(s) and "dropped_non_finite" in status_values(s)
            for s in _statuses(diags, "plant")
        ),
        10,
        launch.check_alive,
    ), "the plant did not report the dropped commands"
    assert len(truth) == 1, "a bad command advanced the lockstep plant"
    pub.publish(vector_from_array([0.0, 0.0], 0, "base_link"))
    assert probe.spin_until(lambda: len(truth) >= 4, 10, launch.check_alive)  # steps 1, 2 and 3 follow
    pub.publish(vector_from_array([0.0, 0.0], 0, "base_link"))  # step 0 is past now: stale
    assert probe.spin_until(
        lambda: any("dropped_stale" in status_values(s) for s in _statuses(diags, "plant")),
        10,
        launch.check_alive,
    )
    assert launch.nodes["plant"].alive()
    assert any(status_level(s) == "WARN" for s in _statuses(diags, "plant"))


def test_repair_of_a_live_recording_with_a_damaged_chunk_keeps_every_intact_chunk(ros, tmp_path):
    import random
    import subprocess
    import sys

    from mcap.reader import make_reader

    launch, probe = ros
    pub = probe.publisher(topics.EXTRINSIC)
    bag_dir = tmp_path / "live"
    rec = launch.start(
        "recorder",
        {"output": str(bag_dir), "flush_period": 0.1, "topics": [topics.EXTRINSIC]},
        name="rec_live",
    )
    assert probe.wait_for_subscribers(topics.EXTRINSIC, 1, 20), launch.nodes["rec_live"].log()
    sent = 0
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        pub.publish(vector_from_array([0.9, 1.0], sent * 20_000_000))
        sent += 1
        probe.spin(0.01)
    probe.spin(0.5)
    rec.signal(signal.SIGTERM)
    assert rec.process.wait(10) == 0
    file = bag_dir / "live.mcap"
    with open(file, "rb") as handle:
        chunks = make_reader(handle).get_summary().chunk_indexes
    assert len(chunks) >= 5, f"only {len(chunks)} chunks in 2 s at flush_period 0.1 s"
    bad = chunks[len(chunks) // 2]
    stamps = [(m.log_time, deserialize(m.data, m.msgtype).header.stamp) for m in read_bag(bag_dir)]
    assert len(stamps) == sent
    kept = [s for t, s in stamps if not bad.message_start_time <= t <= bad.message_end_time]
    assert 0 < len(kept) < sent
    data = bytearray(file.read_bytes())
    first = bad.chunk_start_offset + 9 + 40 + len(bad.compression) + 8  # the compressed data
    for at in random.Random(3).sample(range(first, first + bad.compressed_size), 4):
        data[at] ^= 0xFF
    file.write_bytes(bytes(data))

    proc = subprocess.run(
        [sys.executable, "-m", "cert_mppi_ros.nodes.recorder", "--repair", str(bag_dir)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"kept {len(kept)} messages" in proc.stdout and f"({sent - len(kept)} messages)" in proc.stdout
    info = bag_info(bag_dir)
    assert info.complete and info.count(topics.EXTRINSIC) == len(kept)
    assert [deserialize(m.data, m.msgtype).header.stamp for m in read_bag(bag_dir)] == kept
    assert (bag_dir / "live.mcap.damaged").is_file()
