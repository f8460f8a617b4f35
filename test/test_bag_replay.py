"""The committed reference bags: readable by rosbags and mcap, and replayed through fresh estimator and
controller processes to within the replay tolerances (a changed model or controller fails here)."""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cert_mppi_ros.data.bag import PARAMS_KEY, bag_info
from cert_mppi_ros.ros import topics
from cert_mppi_ros.rostools.launch import domain_id_for
from cert_mppi_ros.rostools.replay import Comparison, ReplayReport, _load, recorded_episode_steps, replay_bag

BAGS = Path(__file__).resolve().parent.parent / "bags"
REFERENCE = ("reference_bicycle", "reference_duffing")
_offsets = itertools.count(171)


def _truncated_copy(tmp_path: Path, name: str, fraction: float = 0.5) -> Path:
    """A copy of reference bag ``name`` whose .mcap is cut after ``fraction`` of its bytes."""
    bag = tmp_path / name
    shutil.copytree(BAGS / name, bag)
    file = bag / f"{name}.mcap"
    data = file.read_bytes()
    file.write_bytes(data[: int(len(data) * fraction)])
    return bag


def _replay_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cert_mppi_ros.cli.main", "replay", *args],
        capture_output=True,
        text=True,
        timeout=150,
    )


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
    if not report.ok and _platform_rounding_only(report):
        return  # the same code and models on another CPU: see _platform_rounding_only
    assert report.ok, (
        f"{report.text()}\n\nIf the change of the model or controller is intended, re-record the reference "
        "bags with the commands in bags/README.md."
    )


def _platform_rounding_only(report: ReplayReport) -> bool:
    """Whether a failed replay differs only by the platform's floating-point rounding.

    That holds when every recorded code and model hash is the replaying one (nothing that computes changed),
    everything but the MPPI command agrees within tolerance, and the commands agree until a first
    divergence of rounding size (< 1e-4). A compiled MPPI on another CPU (AVX-512 vs AVX2 summation order)
    differs by about 1e-6 at some step, and its warm start then carries the difference on (measured: the
    Intel-recorded bag replayed on an AMD EPYC first differs by 2e-5 at 1.10 s). A changed model or
    controller changes a hash and is compared strictly."""
    if not report.hashes or any(recorded != replayed for recorded, replayed in report.hashes.values()):
        return False
    if report.truncated or any(not c.ok for c in report.comparisons if c.name != "controller command"):
        return False
    command = next(c for c in report.comparisons if c.name == "controller command")
    if command.first_failure is None or command.missing:
        return False
    _, recorded, replayed = command.first_failure
    return max(abs(a - b) for a, b in zip(recorded, replayed, strict=True)) < 1e-4


@pytest.mark.parametrize("name", REFERENCE)
def test_truncated_bag_has_fewer_readable_steps_than_its_episode(name, tmp_path):
    episode = bag_info(BAGS / name).count(topics.ODOM_MEASURED)
    params, steps, *_ = _load(BAGS / name)
    assert len(steps) == recorded_episode_steps(BAGS / name, params) == episode
    bag = _truncated_copy(tmp_path, name)
    params, steps, *_ = _load(bag)
    assert recorded_episode_steps(bag, params) == episode  # from the plant's /diagnostics
    assert 0 < len(steps) < 0.6 * episode
    assert "truncated" in bag_info(bag).problems


def test_report_of_a_truncated_bag_is_not_a_pass():
    agree = Comparison("estimate state", 1e-6)
    agree.add(0, [1.0], [1.0])
    report = ReplayReport("b", 76, [agree], {}, readable_steps=76, recorded_steps=151)
    assert report.matches and report.truncated and not report.ok
    assert "INCOMPLETE BAG" in report.text() and "76 of 151 recorded plant steps" in report.text()
    assert "PASSED" not in report.text()
    whole = ReplayReport("b", 151, [agree], {}, readable_steps=151, recorded_steps=151)
    assert whole.ok and "PASSED" in whole.text() and "truncated" not in whole.text()


@pytest.mark.ros
def test_replay_of_a_truncated_bag_says_so_and_exits_3(tmp_path):
    name = "reference_bicycle"
    bag = _truncated_copy(tmp_path, name)
    readable = len(_load(bag)[1])
    episode = bag_info(BAGS / name).count(topics.ODOM_MEASURED)
    domain = str(domain_id_for(offset=next(_offsets) * 7))
    proc = _replay_cli(str(bag), "--domain-id", domain, "--logs", str(tmp_path / "logs"))
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "INCOMPLETE BAG" in proc.stdout and "PASSED" not in proc.stdout, proc.stdout
    assert f"{readable} of {episode} recorded plant steps readable" in proc.stdout, proc.stdout
    assert "truncated: no footer" in proc.stdout and "the replayed steps agree" in proc.stdout


@pytest.mark.ros
def test_allow_truncated_still_reports_the_truncation(tmp_path):
    bag = _truncated_copy(tmp_path, "reference_duffing")
    domain = str(domain_id_for(offset=next(_offsets) * 7))
    proc = _replay_cli(
        str(bag), "--steps", "5", "--allow-truncated", "--domain-id", domain, "--logs", str(tmp_path / "l")
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "bag truncated/incomplete" in proc.stdout and "5 steps" in proc.stdout, proc.stdout
