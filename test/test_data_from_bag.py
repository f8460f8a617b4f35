"""Datasets from recorded bags (cert_mppi_ros.data.from_bag): a committed reference bag reproduces its
states and applied controls; a foreign vehicle's jittery bag with a gap, a NaN and a command outage is cut
where it must be; bad input is one clear error; the result trains (one epoch, end to end)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foreign_vehicle import SlipBicycle

from cert_mppi_ros.core.errors import ArtifactError, ConfigError, DatasetError
from cert_mppi_ros.core.files import sha256_file
from cert_mppi_ros.data.bag import BagWriter, deserialize, read_bag
from cert_mppi_ros.data.dataset import Dataset
from cert_mppi_ros.data.from_bag import BagConversion, bag_dataset, convert_bag
from cert_mppi_ros.ros.conversions import array_from_vector, stamp_to_ns, state_from_odometry

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "bags" / "reference_bicycle"


def _sorted(bag: Path, topic: str, read) -> tuple[np.ndarray, np.ndarray]:
    rows = sorted(
        (stamp_to_ns(m.header.stamp), read(m))
        for m in (deserialize(x.data, x.msgtype) for x in read_bag(bag, [topic]))
    )
    return np.array([t for t, _ in rows]), np.array([v for _, v in rows])


def test_the_reference_bag_converts_to_its_own_states_and_applied_controls(tmp_path):
    config = BagConversion(
        odom="/plant/odom_true", cmd="/controller/command", extrinsic="/plant/extrinsic", window=1.0
    )
    out = bag_dataset([REFERENCE], config, tmp_path / "ds")
    data = Dataset(out)
    shard = data.load()
    assert shard.states.shape == (3, 51, 4) and shard.controls.shape == (3, 50, 2)
    _, states = _sorted(REFERENCE, "/plant/odom_true", lambda m: state_from_odometry(m, "bicycle"))
    states[:, 2] = np.unwrap(states[:, 2])
    _, applied = _sorted(REFERENCE, "/plant/control_applied", lambda m: array_from_vector(m, 2))
    _, xi = _sorted(REFERENCE, "/plant/extrinsic", lambda m: array_from_vector(m, 2))
    for j in range(3):  # windows back to back: grid points 50 j .. 50 j + 50
        np.testing.assert_array_equal(shard.states[j], states[50 * j : 50 * j + 51].astype(np.float32))
        # the command held from t_k is what the plant applied over [t_k, t_k+1) (stamped t_k+1)
        np.testing.assert_array_equal(shard.controls[j], applied[50 * j + 1 : 50 * j + 51].astype(np.float32))
        np.testing.assert_array_equal(shard.extrinsic[j], xi[50 * j : 50 * j + 50].astype(np.float32))
    (source,) = data.manifest["source_bags"]
    assert source["sha256"] == sha256_file(REFERENCE / "reference_bicycle.mcap")
    assert source["used_s"] == pytest.approx(3.0) and source["windows"] == 3
    assert data.manifest["spec"]["source"] == "bags"


GAP = (10.0, 10.3)  # no odometry
NAN_AT = 20.0  # one odometry message with x = NaN
OUTAGE = (25.0, 26.0)  # no command


def _foreign_bag(path: Path, seconds: float = 30.0, seed: int = 0) -> dict[str, np.ndarray]:
    """Drive the foreign vehicle (test/foreign_vehicle.py) with a dithered command at ~20 Hz and write its
    odometry (~50 Hz, sample intervals 20 ms +- 4 ms, wall-clock stamps) and commands to a bag, with an
    odometry gap, a NaN message and a command outage. Returns the samples (t [s], state) and commands."""
    from rclpy.serialization import serialize_message

    from cert_mppi_ros.ros.conversions import odometry_from_state, vector_from_array

    rng = np.random.default_rng(seed)
    car = SlipBicycle()
    car.state[3] = 8.0
    writer = BagWriter(path)
    writer.add_topic("/car/odom", "nav_msgs/msg/Odometry")
    writer.add_topic("/car/cmd", "geometry_msgs/msg/Vector3Stamped")
    t0 = 1_800_000_000_000_000_000  # wall-clock epoch
    command, next_command, now = np.zeros(2), 0.0, 0.0
    samples, commands = [], []
    while now < seconds:
        if now >= next_command:  # the driver's command, held by the vehicle until the next
            command = np.array(
                [0.15 * math.sin(0.7 * now) + 0.03 * rng.standard_normal(), 0.5 * math.sin(0.3 * now)]
            )
            next_command += 0.05
            if not OUTAGE[0] <= now < OUTAGE[1]:
                stamp = t0 + round(now * 1e9)
                writer.write(
                    "/car/cmd", serialize_message(vector_from_array(command, stamp, "base_link")), stamp
                )
                commands.append((now, command.copy()))
        dt = 0.02 + rng.uniform(-0.004, 0.004)
        car.step(command, dt)
        now += dt
        state = car.state[:4].copy()
        samples.append((now, state))
        if GAP[0] <= now < GAP[1]:
            continue
        stamp = t0 + round(now * 1e9)
        msg = odometry_from_state(state, stamp, "bicycle")
        if abs(now - NAN_AT) < 0.012:
            msg.pose.pose.position.x = float("nan")
        writer.write("/car/odom", serialize_message(msg), stamp)
    writer.close()
    return {
        "t": np.array([t for t, _ in samples]),
        "x": np.array([x for _, x in samples]),
        "cmd_t": np.array([t for t, _ in commands]),
        "cmd": np.array([c for _, c in commands]),
    }


def test_a_foreign_vehicles_bag_is_aligned_and_cut_at_gaps_nans_and_command_outages(tmp_path):
    truth = _foreign_bag(tmp_path / "car")
    config = BagConversion(odom="/car/odom", cmd="/car/cmd", window=2.0)
    arrays, summary = convert_bag(tmp_path / "car", config)
    assert summary["segments"] == 3  # the gap and the NaN cut the odometry in three
    assert summary["non_finite_messages"] == 1
    windows = summary["windows"]
    assert 9 <= windows <= 13 and arrays["states"].shape == (windows, 101, 4)
    from cert_mppi_ros.plants import make_plant

    plant = make_plant("bicycle")
    t0 = 1_800_000_000_000_000_000
    for states, controls, start_ns in zip(
        arrays["states"], arrays["controls"], summary["window_start_ns"], strict=True
    ):
        times = (start_ns - t0) * 1e-9 + 0.02 * np.arange(101)
        start, end = times[0], times[-1]
        assert not (start < GAP[1] and end > GAP[0]), (start, end)  # no window across the gap
        assert not (start <= NAN_AT + 0.012 and end >= NAN_AT - 0.012), (start, end)
        # nor over the outage, once the last command before it is older than command_timeout
        assert not (start < OUTAGE[1] and end - 0.02 > OUTAGE[0] + config.command_timeout), (start, end)
        # the states are the odometry interpolated linearly onto the grid
        for i in range(4):
            expected = np.interp(times, truth["t"], truth["x"][:, i])
            np.testing.assert_allclose(states[:, i], expected, rtol=0, atol=1e-6)
        # the controls: the newest command at or before each grid point, clipped to the plant's limits
        index = np.searchsorted(truth["cmd_t"], times[:-1] + 1e-9, side="right") - 1
        np.testing.assert_allclose(controls, plant.clip_control(truth["cmd"][index]), rtol=0, atol=1e-12)
    out = bag_dataset([tmp_path / "car"], config, tmp_path / "ds")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["trajectories"] == windows
    assert "constant [0.9, 0.0]" in manifest["extrinsic"]
    # the vehicle's actuation delay: a command acts command_delay after its stamp
    delayed = BagConversion(odom="/car/odom", cmd="/car/cmd", window=2.0, command_delay=0.07)
    arrays, summary = convert_bag(tmp_path / "car", delayed)
    for controls, start_ns in zip(arrays["controls"], summary["window_start_ns"], strict=True):
        times = (start_ns - t0) * 1e-9 + 0.02 * np.arange(100)
        index = np.searchsorted(truth["cmd_t"], times - 0.07 + 1e-9, side="right") - 1
        np.testing.assert_allclose(controls, plant.clip_control(truth["cmd"][index]), rtol=0, atol=1e-12)
    with pytest.raises(
        ConfigError, match=r"command_delay=0\.6 must be a finite number in \[0, command_timeout"
    ):
        BagConversion(odom="/o", cmd="/c", command_delay=0.6)


def test_bad_input_is_one_clear_error(tmp_path):
    with pytest.raises(DatasetError, match=r"no topic /plant/odom .*the bag has"):
        bag_dataset([REFERENCE], BagConversion(odom="/plant/odom", cmd="/controller/command"), tmp_path / "a")
    with pytest.raises(
        DatasetError, match="/plant/extrinsic is geometry_msgs/msg/Vector3Stamped, expected nav_msgs"
    ):
        bag_dataset(
            [REFERENCE], BagConversion(odom="/plant/extrinsic", cmd="/controller/command"), tmp_path / "b"
        )
    with pytest.raises(DatasetError, match=r"no usable window of 4 s in 3\.0 s"):
        bag_dataset(
            [REFERENCE],
            BagConversion(odom="/plant/odom_true", cmd="/controller/command", window=4.0),
            tmp_path / "c",
        )
    assert not (tmp_path / "c").exists() and not (tmp_path / ".c.partial").exists()
    with pytest.raises(ConfigError, match=r"window=0\.03 s must be a whole number"):
        BagConversion(odom="/o", cmd="/c", window=0.03)
    with pytest.raises(ConfigError, match="odom='odom' must be an absolute topic"):
        BagConversion(odom="odom", cmd="/c")
    with pytest.raises(ConfigError, match="extrinsic_default"):
        BagConversion(odom="/o", cmd="/c", extrinsic_default=(0.9,))


def test_cli_converts_and_a_residual_trains_one_epoch_on_it(tmp_path):
    """End to end: a recorded bag -> `cert-mppi dataset --from-bag ... --vehicle` -> `cert-mppi train
    residual --epochs 1` writes a loadable model whose nominal plant has the vehicle's parameters (from
    the manifest), recorded in its artifact; commands are clipped to the vehicle's own limits."""
    _foreign_bag(tmp_path / "car", seconds=24.0)
    cli = [sys.executable, "-m", "cert_mppi_ros.cli.main"]
    done = subprocess.run(
        [
            *cli,
            "dataset",
            "--from-bag",
            str(tmp_path / "car"),
            "--odom",
            "/car/odom",
            "--cmd",
            "/car/cmd",
            "--vehicle",
            "steer_limit=0.2",
            "--vehicle",
            "wheelbase=2.5",
            "--out",
            str(tmp_path / "ds"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "trajectories x 100 steps from 1 bag(s)" in done.stdout
    dataset = Dataset(tmp_path / "ds")
    assert dataset.plant_parameters["steer_limit"] == 0.2 and dataset.plant_parameters["wheelbase"] == 2.5
    steering = np.abs(dataset.load().controls[..., 0])
    assert steering.max() == pytest.approx(0.2, abs=1e-6)  # the bag's steering exceeds 0.2 rad: clipped
    done = subprocess.run(
        [
            *cli,
            "train",
            "residual",
            "--benchmark",
            "bicycle",
            "--data",
            str(tmp_path / "ds"),
            "--out",
            str(tmp_path / "model"),
            "--epochs",
            "1",
            "--quiet",
            "--no-checkpoint",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    from cert_mppi_ros.neural.residual import load_residual

    model = load_residual(tmp_path / "model" / "residual_bicycle.safetensors", benchmark="bicycle")
    assert model.metadata["weights"]["sha256"]
    assert model.plant.params.steer_limit == 0.2 and model.metadata["plant_parameters"]["steer_limit"] == 0.2
    # the training record regenerates the dataset with the same vehicle parameters
    assert "steer_limit=0.2" in model.metadata["training"]["data"]["command"]
    bad = subprocess.run(
        [*cli, "dataset", "--from-bag", str(tmp_path / "car"), "--odom", "/car/odom", "--cmd", "/car/cmd"]
        + ["--vehicle", "wheelbase:2.7", "--out", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and "--vehicle 'wheelbase:2.7': expected NAME=NUMBER" in bad.stderr, bad.stderr


def test_a_koopman_model_fits_on_a_bag_dataset_and_its_lifted_estimator_is_certified(tmp_path):
    """Koopman EDMD on a dataset converted from bags: the model fits and its lifted-measurement estimator
    is certified, its noise covariance averaged over states of the bag that the model keeps
    (covered by its digest; a bag dataset has no generator to simulate its distribution again)."""
    config = BagConversion(
        odom="/plant/odom_true", cmd="/controller/command", extrinsic="/plant/extrinsic", window=1.0
    )
    bag_dataset([REFERENCE], config, tmp_path / "ds")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "cert_mppi_ros.cli.main",
            "train",
            "koopman",
            "--data",
            str(tmp_path / "ds"),
            "--out",
            str(tmp_path / "k.npz"),
            "--degree",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "Traceback" not in done.stderr, done.stderr[-2000:]
    assert (tmp_path / "k.npz").is_file()
    assert done.returncode == 0, done.stderr[-2000:]
    from cert_mppi_ros.koopman.estimator import reference_states
    from cert_mppi_ros.koopman.model import KoopmanModel

    model = KoopmanModel.load(tmp_path / "k.npz")
    states = reference_states(model)  # states of the bag, kept in the model (no generator)
    assert 10 <= len(states) <= 500 and np.isfinite(states).all()
    assert states[:, 3].min() > 5.0  # the recorded car's speeds (10 m/s episode), not a simulated spread
    certificate = json.loads((tmp_path / "k.estimator.cert.json").read_text())
    assert certificate["feasible"] is True, certificate["message"]
    assert certificate["model_sha256"] == sha256_file(tmp_path / "k.npz")
    # the reference states are part of the model: editing them breaks its digest
    with np.load(tmp_path / "k.npz") as data:
        payload = {k: data[k] for k in data.files}
    meta = json.loads(str(payload["metadata"][()]))
    meta["reference_states"][0][3] += 1.0
    payload["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez(tmp_path / "edited.npz", **payload)
    with pytest.raises(ArtifactError, match="digest"):
        KoopmanModel.load(tmp_path / "edited.npz")
