"""The committed reference bags: readable by rosbags and mcap, and replayed through fresh estimator and
controller processes to within the replay tolerances (a changed model or controller fails here)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cert_mppi_ros.data.bag import PARAMS_KEY, bag_info
from cert_mppi_ros.nodes import topics
from cert_mppi_ros.nodes.launch import domain_id_for
from cert_mppi_ros.nodes.replay import replay_bag

BAGS = Path(__file__).resolve().parent.parent / "bags"
REFERENCE = ("reference_bicycle", "reference_duffing")


@pytest.mark.parametrize("name", REFERENCE)
def test_reference_bag_is_a_complete_rosbag2_mcap_bag(name):
    bag = BAGS / name
    info = bag_info(bag)
    assert info.complete and PARAMS_KEY in info.custom_data
    for topic in (
        topics.ODOM_MEASURED,
        topics.CONTROL_APPLIED,
        topics.EXTRINSIC,
        topics.ESTIMATE,
        topics.COMMAND,
    ):
        assert info.count(topic) > 0, topic
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        assert reader.message_count == info.message_count
    from mcap.reader import make_reader

    with open(bag / f"{name}.mcap", "rb") as handle:
        assert make_reader(handle).get_summary().statistics.message_count == info.message_count


@pytest.mark.ros
@pytest.mark.parametrize("name", REFERENCE)
def test_reference_bag_replays_within_tolerance(name, tmp_path):
    report = replay_bag(
        BAGS / name, log_dir=tmp_path / "logs", domain_id=domain_id_for(offset=97 + len(name))
    )
    assert report.ok, (
        f"{report.text()}\n\nIf the change of the model or controller is intended, re-record the reference "
        "bags with the commands in bags/README.md."
    )
