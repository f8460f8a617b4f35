"""Fail safe on bad files (issue 12, items 9, 11 and 13): damaged and garbage bags, bad waypoint and
parameter files, truncated replays. Each error is one line naming the file, with exit status 2."""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__String as String

from cert_mppi_ros.data import bag
from cert_mppi_ros.data.bag import BagError, BagWriter, bag_info, read_bag, repair_bag

STRING = "std_msgs/msg/String"
BAGS = Path(__file__).resolve().parent.parent / "bags"


def _make_bag(path: Path, n: int = 100, per_chunk: int = 10) -> list[str]:
    """A closed bag of ``n`` strings on two topics, one chunk per ``per_chunk`` messages; the texts."""
    writer = BagWriter(path, flush_period=3600.0)
    writer.add_topic("/a", STRING)
    writer.add_topic("/b", STRING, transient_local=True, depth=1)
    texts = [f"m{i}" for i in range(n)]
    for i, text in enumerate(texts):
        writer.write("/a" if i % 2 == 0 else "/b", bag.serialize(String(data=text), STRING), 1_000 + i)
        if (i + 1) % per_chunk == 0:
            writer.flush()
    writer.close()
    return texts


def _chunks(file: Path) -> list:
    from mcap.reader import make_reader

    with open(file, "rb") as handle:
        return list(make_reader(handle).get_summary().chunk_indexes)


def _damage(file: Path, chunk, seed: int, count: int = 6) -> None:
    """Flip ``count`` bytes inside the compressed data of ``chunk`` (a ChunkIndex of ``file``)."""
    data = bytearray(file.read_bytes())
    header = 9 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8  # record header, chunk fields
    first = chunk.chunk_start_offset + header
    rng = random.Random(seed)
    for at in rng.sample(range(first, first + chunk.compressed_size), count):
        data[at] ^= 0xFF
    file.write_bytes(bytes(data))


def _texts(path) -> list[str]:
    return [bag.deserialize(m.data, m.msgtype).data for m in read_bag(path)]


def _recorder(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cert_mppi_ros.nodes.recorder", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_repair_skips_a_damaged_middle_chunk_and_keeps_every_intact_one(tmp_path):
    texts = _make_bag(tmp_path / "b")
    file = tmp_path / "b" / "b.mcap"
    chunks = _chunks(file)
    assert len(chunks) == 10
    bad = chunks[len(chunks) // 2]
    lost = {t for i, t in enumerate(texts) if bad.message_start_time <= 1_000 + i <= bad.message_end_time}
    assert len(lost) == 10
    kept = [t for t in texts if t not in lost]
    _damage(file, bad, seed=5)

    info = bag_info(tmp_path / "b")
    assert not info.complete
    assert (info.skipped_chunks, info.skipped_messages, info.chunks) == (1, len(lost), len(chunks) - 1)
    assert "1 damaged chunk skipped (10 messages)" in info.problems
    assert _texts(tmp_path / "b") == kept  # reading resumes at the next chunk
    with pytest.raises(BagError, match="damaged chunk"):
        list(read_bag(tmp_path / "b", allow_truncated=False))

    original = file.read_bytes()
    proc = _recorder("--repair", str(tmp_path / "b"))
    assert proc.returncode == 0, proc.stderr
    assert (
        f"kept {len(kept)} messages" in proc.stdout and "1 damaged chunk skipped (10 messages)" in proc.stdout
    )
    assert (tmp_path / "b" / "b.mcap.damaged").read_bytes() == original
    repaired = bag_info(tmp_path / "b")
    assert repaired.complete and repaired.message_count == len(kept)
    assert _texts(tmp_path / "b") == kept
    assert [m.data for m in read_bag(tmp_path / "b", allow_truncated=False)]
    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "b") as reader:
        assert reader.message_count == len(kept)
        qos = {c.topic: c.ext.offered_qos_profiles[0].durability.name for c in reader.connections}
    assert qos["/b"].lower() == "transient_local"  # the recorded QoS survives the repair
    assert _recorder("--info", str(tmp_path / "b")).returncode == 0


def test_damaged_first_chunk_of_a_crashed_recording_keeps_the_later_chunks(tmp_path):
    """The first chunk holds the channel definitions; a cut-off file has no summary to repeat them."""
    texts = _make_bag(tmp_path / "b", n=60)
    file = tmp_path / "b" / "b.mcap"
    chunks = _chunks(file)
    _damage(file, chunks[0], seed=1)
    cut = chunks[4].chunk_start_offset + chunks[4].chunk_length // 2  # crash in the middle of chunk 4
    file.write_bytes(file.read_bytes()[:cut])
    expected = texts[10:40]  # chunks 1, 2, 3
    info = bag_info(tmp_path / "b")
    assert not info.complete and not info.footer and info.truncated_bytes > 0
    assert info.skipped_chunks == 1 and info.skipped_messages == 10
    assert _texts(tmp_path / "b") == expected
    proc = _recorder("--info", str(tmp_path / "b"))
    assert proc.returncode == 1 and "truncated" in proc.stdout and "damaged chunk" in proc.stdout
    repaired = repair_bag(tmp_path / "b")
    assert repaired.complete and repaired.message_count == len(expected)
    assert repaired.repaired_from is not None and repaired.repaired_from.skipped_chunks == 1
    assert _texts(tmp_path / "b") == expected


@pytest.mark.parametrize("kind", ["random", "empty"])
def test_garbage_files_are_an_error_naming_the_file(tmp_path, kind):
    bag_dir = tmp_path / "g"
    bag_dir.mkdir()
    file = bag_dir / "g.mcap"
    content = random.Random(12).randbytes(5000) if kind == "random" else b""
    file.write_bytes(content)
    for flag in ("--info", "--repair"):
        proc = _recorder(flag, str(bag_dir))
        assert proc.returncode == 2, (flag, proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and str(file) in lines[0] and "not an MCAP file" in lines[0], proc.stderr
        assert "complete: True" not in proc.stdout
    for call in (lambda: list(read_bag(file)), lambda: bag_info(file), lambda: repair_bag(bag_dir)):
        with pytest.raises(BagError, match="not an MCAP file") as err:
            call()
        assert str(file) in str(err.value) and "\n" not in str(err.value)
    assert file.read_bytes() == content and sorted(p.name for p in bag_dir.iterdir()) == ["g.mcap"]


def test_a_recording_is_readable_from_its_first_moment(tmp_path):
    writer = BagWriter(tmp_path / "r")
    writer.add_topic("/a", STRING)
    try:
        info = bag_info(tmp_path / "r")  # a crash now (nothing flushed yet) leaves this on disk
        assert info.message_count == 0 and not info.complete and "truncated" in info.problems
    finally:
        writer.close()
    assert bag_info(tmp_path / "r").complete


def _one_line_error(capsys, argv: list[str]) -> str:
    """Run ``cert-mppi argv``; assert exit 2 with a one-line error and no traceback; return the line."""
    from cert_mppi_ros.cli.main import main

    status = main(argv)
    err = capsys.readouterr().err.strip()
    assert status == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_track_path_binary_file_is_a_one_line_error(tmp_path, capsys):
    file = tmp_path / "path.csv"
    file.write_bytes(b"x,y\n" + bytes(range(256)) * 4)
    line = _one_line_error(capsys, ["track", "--path", str(file), "--quiet"])
    assert str(file) in line and "not a text CSV" in line


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ("0,0\n1e300,0\n", r":3: x=1e\+300 m is beyond the bound \|x\|, \|y\| <= 1e\+06 m"),
        ("0,0\n1e8,0\n", r":3: x=1e\+08 m is beyond the bound"),
        ("0,0\n9e5,0\n-9e5,0\n", r"path length 2\.7e\+06 m exceeds the maximum 100000 m"),
    ],
    ids=["1e300", "1e8", "too-long"],
)
def test_track_path_far_coordinates_are_a_one_line_error(tmp_path, capsys, rows, message):
    import re

    file = tmp_path / "far.csv"
    file.write_text("x,y\n" + rows)
    line = _one_line_error(capsys, ["track", "--path", str(file), "--quiet"])
    assert str(file) in line and re.search(message, line), line


def test_demo_config_with_bad_yaml_is_a_one_line_error_naming_file_and_line(tmp_path, capsys):
    config = tmp_path / "config"
    config.mkdir()
    (config / "plant.yaml").write_text("plant:\n  ros__parameters:\n    duration: [1.0, 2.0\n    rate: 50\n")
    args = ["demo", "--config", str(config), "--bags", str(tmp_path / "bags"), "--name", "x", "--no-plot"]
    line = _one_line_error(capsys, args)
    assert str(config / "plant.yaml") in line and "line 4" in line and "not valid YAML" in line
    (config / "plant.yaml").write_text("- just\n- a list\n")
    line = _one_line_error(capsys, args)
    assert str(config / "plant.yaml") in line and "expected a mapping" in line
    (config / "plant.yaml").write_bytes(b"plant: \xff\xfe\n")
    assert "not UTF-8" in _one_line_error(capsys, args)
    assert not (tmp_path / "bags" / "x").exists()  # nothing started, nothing recorded
