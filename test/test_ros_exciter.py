"""The exciter on a vehicle we did not build, recorded the way docs/exciter.md says: the ``exciter`` and
``recorder`` executables (remaps and parameters only) on the foreign slip bicycle (test/foreign_vehicle.py,
wall clock, best-effort odometry), 20 s of excitation, the stop, the hold; then the bag through
``cert_mppi_ros.data.from_bag`` into a dataset."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from foreign_vehicle import ForeignVehicleNode

from cert_mppi_ros.data.bag import bag_info, deserialize, read_bag
from cert_mppi_ros.data.from_bag import BagConversion, bag_dataset, convert_bag
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import stamp_to_ns, state_from_odometry, status_values
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = [pytest.mark.ros, pytest.mark.slow]
_offsets = itertools.count(911)
ODOM, CMD = "/vehicle/odom", "/vehicle/cmd"
DURATION = 20.0
# a small area: 8 m/s, 3 m/s^2 lateral (the reference turns back at ~27 m from the start, within 85 m)
PARAMS = {
    "duration": DURATION,
    "seed": 3,
    "min_speed": 3.0,
    "max_speed": 8.0,
    "max_accel": 1.5,
    "max_decel": 3.0,
    "max_lateral_accel": 3.0,
    "steer_limit": 0.5,
    "geofence_radius": 90.0,
    "wheelbase": 2.5,  # the slip bicycle's l_front + l_rear
    "resume_after_stale": True,  # a loaded test machine may starve the odometry for 0.3 s
}


def test_the_exciter_prints_its_help_without_starting_ros(capsys):
    from cert_mppi_ros.nodes import exciter

    assert exciter.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: exciter ")
    for spec in exciter.SPECS:
        assert f"  {spec.name} (default " in out


def _exciter_statuses(diags: list) -> list:
    return [s for _, a in diags for s in a.status if is_node_status(s.name, "exciter")]


def _bad_odometry(vehicle: ForeignVehicleNode) -> list:
    """Three malformed odometry messages: NaN, a wrong frame, an impossible speed."""
    import time

    from cert_mppi_ros.ros.conversions import odometry_from_state

    state = vehicle.plant.state[:4].copy()
    out = []
    for change in ("nan", "frame", "speed"):
        msg = odometry_from_state(state, time.time_ns(), "bicycle")
        if change == "nan":
            msg.pose.pose.position.x = math.nan
        elif change == "frame":
            msg.header.frame_id = "map"
        else:
            msg.twist.twist.linear.x = 400.0
        out.append(msg)
    return out


def test_the_exciter_drives_a_foreign_vehicle_and_its_bag_becomes_a_dataset(tmp_path):
    from nav_msgs.msg import Path as PathMsg

    domain = domain_id_for(offset=next(_offsets) * 7)
    bag_dir = tmp_path / "bag"
    with Launch(domain, tmp_path / "logs") as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        references: list = []
        probe.node.create_subscription(PathMsg, "/excitation/reference", references.append, qos.LATCHED)
        vehicle = ForeignVehicleNode(probe.node, np.array([[0.0, 0.0], [1.0, 0.0]]), speed=0.0, seed=5)
        launch.start("recorder", {"output": str(bag_dir), "flush_period": 0.2, "topics": [ODOM, CMD]})
        recorder = launch.nodes["recorder"]
        assert probe.spin_until(
            lambda: vehicle.pub_odom.get_subscription_count() >= 1, 60, launch.check_alive
        ), recorder.log()
        launch.start("exciter", PARAMS, wiring=False, remaps={"odom": ODOM, "cmd": CMD})
        assert probe.spin_until(lambda: len(vehicle.command_stamps) > 0, 60, launch.check_alive), (
            launch.nodes["exciter"].log()
        )
        vehicle.running = True

        def mode() -> str:
            found = _exciter_statuses(diags)
            return status_values(found[-1]).get("mode", "") if found else ""

        assert probe.spin_until(lambda: mode() == "done", DURATION + 20.0, launch.check_alive), (
            mode(),
            launch.nodes["exciter"].log()[-2000:],
        )
        done_commands = len(vehicle.command_stamps)
        for msg in _bad_odometry(vehicle):  # after the excitation: they must not cut its segment
            vehicle.pub_odom.publish(msg)
            probe.spin(0.05)
        probe.spin(2.0)  # the hold command goes on at rest
        held = len(vehicle.command_stamps) - done_commands
        statuses = _exciter_statuses(diags)
        assert launch.stop("recorder") == 0  # SIGINT finalizes the bag
        assert launch.nodes["exciter"].alive()
        assert launch.stop("exciter") == 0

    # the diagnostics went waiting/exciting -> stopping -> done, and counted the malformed odometry
    modes = [m for m, _ in itertools.groupby(status_values(s).get("mode") for s in statuses)]
    assert "exciting" in modes and modes[-1] == "done", modes
    assert modes.index("exciting") < modes.index("done")
    final = status_values(statuses[-1])
    assert int(final["malformed"]) >= 3, final
    assert {"dropped_non_finite", "dropped_frame_id", "dropped_implausible"} <= set(final), final
    assert held >= 20, held  # ~20 Hz of hold commands after done

    # the vehicle: inside the geofence, never backwards, at rest at the end, and it was excited
    states = np.array([s for _, s, _ in vehicle.log])
    assert np.hypot(states[:, 0], states[:, 1]).max() <= PARAMS["geofence_radius"]
    assert states[:, 3].min() >= -0.05, states[:, 3].min()
    assert abs(states[-1, 3]) < 0.1
    assert states[:, 3].max() >= PARAMS["min_speed"] + 1.0
    # the reference it was given: anchored at the start, inside the geofence
    assert references, "no excitation/reference"
    ref = np.array([[p.pose.position.x, p.pose.position.y] for p in references[-1].poses])
    assert np.hypot(*ref[0]) < 0.5 and np.hypot(ref[:, 0], ref[:, 1]).max() <= PARAMS["geofence_radius"] - 5.0

    # the bag: every command within the envelope at the speed the exciter saw
    info = bag_info(bag_dir)
    assert info.complete, info.problems
    odom = [deserialize(m.data, m.msgtype) for m in read_bag(bag_dir, [ODOM])]
    odom_t = np.array([stamp_to_ns(m.header.stamp) for m in odom])
    speeds = np.array(
        [
            state_from_odometry(m, "bicycle")[3] if math.isfinite(m.pose.pose.position.x) else np.nan
            for m in odom
        ]
    )
    commands = [deserialize(m.data, m.msgtype) for m in read_bag(bag_dir, [CMD])]
    assert len(commands) >= 20 * DURATION * 0.9
    wheelbase, lateral, steer_limit = PARAMS["wheelbase"], PARAMS["max_lateral_accel"], PARAMS["steer_limit"]
    for msg in commands:
        stamp = stamp_to_ns(msg.header.stamp)
        steer, accel = msg.vector.x, msg.vector.y
        assert msg.header.frame_id == "base_link"
        assert -PARAMS["max_decel"] - 1e-9 <= accel <= PARAMS["max_accel"] + 1e-9
        recent = speeds[(odom_t <= stamp) & (odom_t >= stamp - 350_000_000)]
        recent = recent[np.isfinite(recent) & (np.abs(recent) < 40.0)]
        v = float(np.abs(recent).min()) if len(recent) else 0.0  # the most lenient the exciter could see
        cap = min(steer_limit, math.atan(wheelbase * lateral / max(v * v, 1e-12)))
        assert abs(steer) <= cap + 1e-9, (steer, cap, v)

    # the dataset: one segment of >= 10 s (back-to-back windows), as `cert-mppi dataset --from-bag` makes it
    config = BagConversion(odom=ODOM, cmd=CMD)
    _, summary = convert_bag(bag_dir, config)
    starts = np.array(summary["window_start_ns"])
    step = round(config.window * 1e9)
    runs = [len(list(g)) for k, g in itertools.groupby(np.diff(starts) == step) if k]
    longest = (max(runs) + 1 if runs else min(len(starts), 1)) * config.window
    assert longest >= 10.0, summary
    out = bag_dataset([bag_dir], config, tmp_path / "dataset")
    manifest = json.loads((out / "manifest.json").read_text())
    print(
        f"\nexciter on the foreign vehicle: modes {modes}, speed {states[:, 3].min():.3f}..{states[:, 3].max():.2f} "
        f"m/s, radius <= {np.hypot(states[:, 0], states[:, 1]).max():.1f} m, interventions "
        f"{final.get('interventions')}, longest segment {longest:g} s, {summary['windows']} windows"
    )
    assert manifest["trajectories"] == summary["windows"] >= 5
