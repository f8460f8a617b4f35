"""Fuzz every input topic of the live nodes (issue 12 acceptance).

"A fuzz test (random, extreme and malformed messages on every input topic for a bounded time) ends with
every node alive, no NaN command published, and bounded RSS."

The plant (real time), estimator, controller and certificate monitor run as their own processes and close
the loop on a private domain; a probe is the foreign publisher. For a bounded time it publishes, seeded
(``SEED``, ``CERT_MPPI_FUZZ_SEED`` overrides), on every input topic of every node (``/clock``,
``/plant/odom_measured``, ``/plant/control_applied``, ``/plant/extrinsic``, ``/estimator/odom``,
``/estimator/residual``, ``/reference/path``, ``/certificate/status``, ``/controller/command``) a mix of
valid messages, random values, extreme values, NaN/inf in every field, wrong frames, empty and huge paths,
covariances that are not positive definite, odd DiagnosticStatus levels and strings, bursts of thousands,
repeated and out-of-order stamps and undecodable bytes, stamped around the plant's time (phase
"malformed"); then stamps far in the future (wall-clock ~1.8e9 s, ``sec = 2**31 - 1``, nanosec out of
range) on every topic and /clock (phase "future"). After each phase the fuzzer is silent and the genuine
loop must resume. The controller runs in its default timer mode, once with pure pursuit and once with
MPPI (M = 64); the fuzz runs once per controller (module-scoped fixture) and the tests below check its
record: nodes alive, commands (``cmd`` and ``cmd_vel``) finite, RSS bounded, drops reported, no callback
error, outputs not stamped with a wrapped stamp, the loop working again after each phase. What the
fuzzer sent is in ``<tmp>/logs/fuzz_actions.txt``, a summary in ``summary.txt``, every node status in
``diagnostics.txt``, next to the node logs.

Heavy part: :func:`_fuzz` (``FUZZ_SECONDS`` + 2 s of traffic per run, 2 huge paths of 10^5 poses, bursts
of 2000); about 25 s per run on a quiet machine, 60-100 s for the file on this loaded 2-core one.
"""

from __future__ import annotations

import gc
import itertools
import math
import os
import re
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cert_mppi_ros.core.paths import double_lane_change
from cert_mppi_ros.plants import get_benchmark
from cert_mppi_ros.ros import qos, topics
from cert_mppi_ros.ros.conversions import (
    odometry_from_state,
    path_from_points,
    stamp_to_ns,
    status_values,
    vector_from_array,
)
from cert_mppi_ros.ros.diagnostics import TASKS
from cert_mppi_ros.rostools.launch import Launch, domain_id_for
from cert_mppi_ros.rostools.probe import Probe

pytestmark = pytest.mark.ros
_offsets = itertools.count(251)

SEED = int(os.environ.get("CERT_MPPI_FUZZ_SEED", "20250612"))
FUZZ_SECONDS = float(os.environ.get("CERT_MPPI_FUZZ_SECONDS", "6"))  # the malformed phase
FUTURE_SECONDS = 2.0  # the far-future phase
RECOVERY_SPAN = 1.5  # s: the genuine loop must run over this long a window after the fuzz
DT = 20_000_000  # 50 Hz in ns
NS = 1_000_000_000
INT32_MAX = 2**31 - 1
UINT32_MAX = 2**32 - 1
# RSS growth allowed per node from after start-up to the end (justification in test_rss_stays_bounded)
RSS_GROWTH_MB = 300.0
CMD_VEL_MAX_SPEED = 100.0  # m/s
RSS_LATE_GROWTH_MB = 60.0  # over the second half of the malformed phase (no huge path is sent there)
# marks of the fuzzer's own messages on topics the probe also listens to (the nodes ignore these fields)
FUZZ_Z = -7777.0  # /controller/command: vector.z (a bicycle command uses x and y only)
FUZZ_CHILD = "fuzz"  # /estimator/odom: child_frame_id (the controller does not read it)

NONFINITE = (math.nan, math.inf, -math.inf)
EXTREME = (1e300, -1e300, 1e-300, -1e-300, 5e-324, 1.7976931348623157e308, -1.7976931348623157e308, -0.0)
# the plant's measurement covariance, computed as the plant does (nodes/plant.py: noise_cov)
PLANT_COV = np.diag(np.asarray(get_benchmark("bicycle").measurement_std, dtype=float) ** 2)
FRAMES = ("", "map", "base_link", "odom ", "ODOM", "/odom", "odom\u00e9", "\u2603" * 300, "x" * 65536)

PATH_KINDS = ("valid", "empty", "one_pose", "duplicate", "far", "nonfinite", "zigzag", "wrong_frame", "long")
NODES = ("plant", "estimator", "controller", "certificate_monitor")
INPUTS = (
    topics.CLOCK,
    topics.ODOM_MEASURED,
    topics.CONTROL_APPLIED,
    topics.EXTRINSIC,
    topics.ESTIMATE,
    topics.RESIDUAL,
    topics.REFERENCE_PATH,
    topics.CERTIFICATE_STATUS,
    topics.COMMAND,
)
# subscriptions each input topic must have before the fuzz starts (/clock: the three use_sim_time nodes;
# the command: the plant and the probe's own collector)
SUBSCRIBERS = {
    topics.CLOCK: 3,
    topics.ODOM_MEASURED: 1,
    topics.CONTROL_APPLIED: 1,
    topics.EXTRINSIC: 2,
    topics.ESTIMATE: 1,
    topics.RESIDUAL: 1,
    topics.REFERENCE_PATH: 1,
    topics.CERTIFICATE_STATUS: 1,
    topics.COMMAND: 2,
}

CONTROLLERS = {
    "pure_pursuit": {"algorithm": "pure_pursuit"},
    # eager MPPI takes ~55 ms a step here (M = 64, T = 2 s): at 20 Hz it cannot keep up with real time on
    # 2 shared cores and only works off a backlog of stale estimates; T = 1 s at 10 Hz fits its period
    "mppi": {"algorithm": "mppi", "samples": 64, "horizon": 1.0, "control_rate": 10.0, "rollouts_shown": 4},
}


def _short(text: object, limit: int = 160) -> str:
    """``repr`` of a value cut to ``limit`` characters (drop reasons echo 64 KB frame_ids)."""
    text = repr(text)
    return text if len(text) <= limit else f"{text[:limit]}...({len(text)} chars)"


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as handle:
        line = next(x for x in handle if x.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


# -- message factories ----------------------------------------------------------------------------------
def _time(sec: int, nanosec: int) -> Any:
    from builtin_interfaces.msg import Time

    return Time(sec=int(sec), nanosec=int(nanosec))


def _split(ns: int) -> tuple[int, int]:
    return ns // NS, ns % NS


class Fuzzer:
    """Seeded generators of messages for every input topic; ``now`` is the plant's latest stamp [ns]."""

    def __init__(self, rng: np.random.Generator) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
        from geometry_msgs.msg import PoseStamped, Vector3Stamped
        from nav_msgs.msg import Odometry
        from nav_msgs.msg import Path as PathMsg
        from rosgraph_msgs.msg import Clock

        self.rng = rng
        # paths and undecodable bytes go through their kinds and topics in a seeded order
        self.order = {"path": rng.permutation(len(PATH_KINDS)), "garbage": rng.permutation(len(INPUTS))}
        self.count = Counter()
        # each positive definite covariance other than the plant's costs two filter rebuilds (0.4-0.6 s each):
        # a few, early in the malformed phase (the fuzzer clears pd_allowed), so the estimator can catch up
        self.pd_budget = 3
        self.pd_allowed = True
        self.huge: Any = None  # the 10^5-pose path, built once
        self.now = 0
        self.future = False
        self.forced: str | None = None  # the top-up's "frame_wrong" or "nonfinite_all" (else seeded choice)
        self.last_stamp: dict[str, Any] = {}
        self.Odometry, self.Vector3Stamped, self.PathMsg, self.Clock = (
            Odometry,
            Vector3Stamped,
            PathMsg,
            Clock,
        )
        self.PoseStamped, self.DiagnosticStatus, self.KeyValue = PoseStamped, DiagnosticStatus, KeyValue

    # random choices
    def pick(self, options: Any) -> Any:
        return options[int(self.rng.integers(len(options)))]

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)

    def value(self, mode: str, valid: float = 0.0, scale: float = 1.0) -> float:
        rng = self.rng
        if mode == "valid":
            return float(valid + scale * rng.normal())
        if mode == "random":
            return float(rng.normal() * 10.0 ** rng.uniform(-300, 300))
        if mode == "extreme":
            return float(self.pick(EXTREME))
        if mode == "nonfinite":
            return float(self.pick(NONFINITE))
        raise AssertionError(mode)

    def stamp(self, topic: str) -> tuple[Any, str]:
        """A header stamp and its kind: around the plant's time, or far in the future (phase future)."""
        sec, nsec = _split(max(self.now, 0))
        if self.future:
            kind = self.pick(("wall_clock", "1.8e9", "int32_max", "int32_max_nsec_max", "plus_1e6_s"))
            stamp = {
                "wall_clock": _split(time.time_ns()),
                "1.8e9": (1_800_000_000 + int(self.rng.integers(1000)), int(self.rng.integers(NS))),
                "int32_max": (INT32_MAX, int(self.rng.integers(NS))),
                "int32_max_nsec_max": (INT32_MAX, UINT32_MAX),
                "plus_1e6_s": (sec + 1_000_000, nsec),
            }[kind]
        else:
            kind = self.pick(
                ("now", "now", "ahead", "ahead", "older", "jitter", "repeat", "zero", "negative", "nsec_oor")
            )
            if kind == "repeat" and topic in self.last_stamp:
                return self.last_stamp[topic], kind
            if kind == "repeat":
                kind = "now"
            ns = {
                "now": self.now,
                "ahead": self.now + DT * int(self.rng.integers(1, 4)),
                "older": self.now - DT * int(self.rng.integers(1, 500)),
                "jitter": self.now + int(self.rng.integers(-5_000_000, 5_000_000)),
                "zero": 0,
            }.get(kind)
            if ns is not None:
                stamp = _split(max(ns, 0))
            elif kind == "negative":
                stamp = (int(self.rng.integers(-(2**31), 0)), int(self.rng.integers(NS)))
            else:  # nanosec out of range, the total still in the plant's past
                stamp = (max(sec - 5, 0), int(self.rng.integers(NS, UINT32_MAX + 1)))
        msg = _time(*stamp)
        self.last_stamp[topic] = msg
        return msg, kind

    def frame(self, valid: str) -> tuple[str, str]:
        if self.forced == "frame_wrong":
            return self.pick(FRAMES), "frame_wrong"
        if self.forced is not None or self.chance(0.85):
            return valid, "frame_ok"
        return self.pick(FRAMES), "frame_wrong"

    # /plant/odom_measured, /estimator/odom
    def odometry(self, topic: str, stamp: Any = None) -> tuple[Any, str]:
        rng = self.rng
        msg = self.Odometry()
        kind_stamp = "shared"
        if stamp is None:
            stamp, kind_stamp = self.stamp(topic)
        msg.header.stamp = stamp
        msg.header.frame_id, kind_frame = self.frame("odom")
        msg.child_frame_id = (
            FUZZ_CHILD if topic == topics.ESTIMATE else self.pick(("base_link", "", "x" * 1000))
        )
        mode = self.pick(("valid", "valid", "valid", "random", "extreme", "nonfinite_one", "nonfinite_all"))
        mode = {"frame_wrong": "valid", "nonfinite_all": "nonfinite_all"}.get(self.forced or "", mode)
        base = "valid" if mode.startswith("nonfinite_one") else mode
        base = "nonfinite" if mode == "nonfinite_all" else base
        pose, twist = msg.pose.pose, msg.twist.twist
        yaw = float(rng.uniform(-4, 4))
        pose.position.x = self.value(base, 10.0 * self.now / NS, 50.0)
        pose.position.y = self.value(base, 0.0, 3.0)
        pose.position.z = self.value(base, 0.0, 0.1)
        pose.orientation.x, pose.orientation.y = self.value(base, 0, 0.01), self.value(base, 0, 0.01)
        pose.orientation.z, pose.orientation.w = (
            self.value(base, math.sin(yaw / 2), 0.01),
            self.value(base, math.cos(yaw / 2), 0.01),
        )
        twist.linear.x = self.value(base, 8.0, 3.0)
        twist.linear.y, twist.linear.z = self.value(base), self.value(base)
        twist.angular.x, twist.angular.y, twist.angular.z = (
            self.value(base),
            self.value(base),
            self.value(base),
        )
        if self.chance(0.1):  # a zero, tiny or huge quaternion
            q = self.pick((0.0, 1e-200, 1e200, 1e-320))
            pose.orientation.x = pose.orientation.y = pose.orientation.z = pose.orientation.w = q
            mode += "+quaternion"
        cov_kind = self.pick(
            ("plant", "plant", "zero", "negative", "asymmetric", "nonfinite", "huge", "random", "pd_other")
        )
        pose_cov, twist_cov = self.covariance(cov_kind)
        msg.pose.covariance, msg.twist.covariance = pose_cov, twist_cov
        if mode == "nonfinite_one":  # one field (any of them, covariance entries included) is NaN or inf
            bad = self.pick(NONFINITE)
            where = int(rng.integers(13 + 72))
            if where < 13:
                fields = [
                    (pose.position, "x"), (pose.position, "y"), (pose.position, "z"),
                    (pose.orientation, "x"), (pose.orientation, "y"), (pose.orientation, "z"),
                    (pose.orientation, "w"), (twist.linear, "x"), (twist.linear, "y"), (twist.linear, "z"),
                    (twist.angular, "x"), (twist.angular, "y"), (twist.angular, "z"),
                ]  # fmt: skip
                obj, name = fields[where]
                setattr(obj, name, bad)
            else:
                block = msg.pose.covariance if where < 13 + 36 else msg.twist.covariance
                block[(where - 13) % 36] = bad
        return msg, f"{mode}/{cov_kind}/{kind_frame}/{kind_stamp}"

    def covariance(self, kind: str) -> tuple[np.ndarray, np.ndarray]:
        rng = self.rng
        cov = PLANT_COV
        if (
            kind == "pd_other" and self.pd_budget > 0 and self.pd_allowed
        ):  # positive definite, not the plant's
            self.pd_budget -= 1
            cov = np.diag(10.0 ** self.rng.uniform(-6, 2, size=4))
        elif kind == "zero":
            cov = np.zeros((4, 4))
        elif kind == "negative":
            cov = np.diag(-np.abs(rng.normal(size=4)))
        elif kind == "asymmetric":
            cov = cov + np.triu(rng.normal(size=(4, 4)), 1)
        elif kind == "nonfinite":
            cov = cov.copy()
            cov[tuple(rng.integers(4, size=2))] = self.pick(NONFINITE)
        elif kind == "huge":
            cov = np.full((4, 4), self.pick((1e300, -1e300, 1.7976931348623157e308)))
        elif kind == "random":  # random entries: almost never positive definite
            cov = rng.normal(size=(4, 4)) * 10.0 ** rng.uniform(-10, 10)
        pose_cov, twist_cov = np.zeros(36), np.zeros(36)
        for i, r in enumerate((0, 1, 5)):
            for j, c in enumerate((0, 1, 5)):
                pose_cov[6 * r + c] = cov[i, j]
        twist_cov[0] = cov[3, 3]
        if kind == "random":
            pose_cov[[14, 21, 28]] = rng.normal(size=3)
        return pose_cov, twist_cov

    # /plant/control_applied, /plant/extrinsic, /estimator/residual, /controller/command
    def vector(self, topic: str, stamp: Any = None) -> tuple[Any, str]:
        msg = self.Vector3Stamped()
        kind_stamp = "shared"
        if stamp is None:
            stamp, kind_stamp = self.stamp(topic)
        msg.header.stamp = stamp
        valid_frame = {
            topics.CONTROL_APPLIED: "base_link",
            topics.EXTRINSIC: "extrinsic",
            topics.RESIDUAL: "estimator",
            topics.COMMAND: "base_link",
        }[topic]
        msg.header.frame_id, kind_frame = self.frame(valid_frame)
        mode = self.pick(("valid", "valid", "random", "extreme", "nonfinite_one", "nonfinite_all"))
        mode = {"frame_wrong": "valid", "nonfinite_all": "nonfinite_all"}.get(self.forced or "", mode)
        base = {"nonfinite_one": "valid", "nonfinite_all": "nonfinite"}.get(mode, mode)
        valid = {
            topics.CONTROL_APPLIED: (0.0, 0.5, 0.0),
            topics.EXTRINSIC: (0.9, 0.0, 0.0),
            topics.RESIDUAL: (0.05, 0.1, 0.0),
            topics.COMMAND: (0.0, 0.0, 0.0),
        }[topic]
        values = [self.value(base, v, 0.3) for v in valid]
        if topic == topics.RESIDUAL:  # the step kind z: 0, 1, 2, or not a kind
            values[2] = float(self.pick((0.0, 0.0, 1.0, 2.0, 3.0, -1.0, 0.5, 1e300, math.nan)))
        if mode == "nonfinite_one":
            values[int(self.rng.integers(3))] = self.pick(NONFINITE)
        if topic == topics.COMMAND:
            values[2] = FUZZ_Z
        msg.vector.x, msg.vector.y, msg.vector.z = values
        return msg, f"{mode}/{kind_frame}/{kind_stamp}"

    # /clock
    def clock(self) -> tuple[Any, str]:
        sec, nsec = _split(max(self.now, 0))
        if self.future:
            kind = self.pick(("int32_max", "int32_max_nsec_max", "1.8e9", "wall_clock"))
            stamp = {
                "int32_max": (INT32_MAX, 999_999_999),
                "int32_max_nsec_max": (INT32_MAX, UINT32_MAX),
                "1.8e9": (1_800_000_000, 0),
                "wall_clock": _split(time.time_ns()),
            }[kind]
        else:
            kind = self.pick(("now", "jitter", "backwards", "zero", "nsec_oor", "negative"))
            jitter = int(self.rng.integers(-5_000_000, 5_000_000))
            stamp = {
                "now": (sec, nsec),
                "jitter": _split(max(self.now + jitter, 0)),
                "backwards": _split(max(self.now - NS * int(self.rng.integers(1, 100)), 0)),
                "zero": (0, 0),
                "nsec_oor": (max(sec - 5, 0), int(self.rng.integers(NS, UINT32_MAX + 1))),
                "negative": (int(self.rng.integers(-(2**31), 0)), int(self.rng.integers(NS))),
            }[kind]
        msg = self.Clock()
        msg.clock = _time(*stamp)
        return msg, kind

    # /certificate/status
    def status(self) -> tuple[Any, str]:
        msg = self.DiagnosticStatus()
        level = self.pick((0, 1, 2, 3, 4, 7, 127, 128, 255))
        msg.level = bytes([level])
        msg.name = self.pick(("certificate_monitor: certificate", "", "\u2603" * 100, "n" * 65536))
        msg.message = self.pick(
            ("certificates hold", "", "ERROR", "\u00e9\u2603\U0001f600" * 50, "m" * 100_000)
        )
        msg.hardware_id = FUZZ_CHILD
        count = self.pick((0, 1, 3, 1000))
        keys = ("gamma", "margin", "", "k" * 1000, "\u2603")
        msg.values = [
            self.KeyValue(key=self.pick(keys), value=self.pick(("nan", "1e309", "-1", "", "x" * 500)))
            for _ in range(count)
        ]
        return msg, f"level_{level}/values_{count}"

    # /reference/path
    def path(self) -> tuple[Any, str]:
        rng = self.rng
        kind = PATH_KINDS[self.order["path"][self.count["path"] % len(PATH_KINDS)]]  # each kind in turn
        self.count["path"] += 1
        frame = "map" if kind == "wrong_frame" else "odom"
        if kind == "valid":
            ref = double_lane_change(140.0)
            return path_from_points(np.stack([ref.x, ref.y], -1), self.now, frame, headings=ref.heading), kind
        points = {
            "empty": np.zeros((0, 2)),
            "one_pose": np.zeros((1, 2)),
            "duplicate": np.zeros((50, 2)),
            "far": np.array([[0.0, 0.0], [self.pick((1e8, -1e300, 1e300, 1.5e6)), 0.0]]),
            "nonfinite": np.array([[0.0, 0.0], [1.0, self.pick(NONFINITE)], [2.0, 0.0]]),
            "zigzag": np.cumsum(rng.normal(size=(500, 2)), axis=0),
            "wrong_frame": np.array([[0.0, 0.0], [100.0, 0.0]]),
            "long": np.array([[0.0, 0.0], [60_000.0, 0.0], [60_000.0, 60_000.0]]),  # 120 km > 100 km
        }[kind]
        msg = self.PathMsg()
        msg.header.stamp, _ = self.stamp(topics.REFERENCE_PATH)
        msg.header.frame_id = frame
        poses = []
        for x, y in points:
            pose = self.PoseStamped()
            pose.pose.position.x, pose.pose.position.y = float(x), float(y)
            pose.pose.orientation.w = 1.0
            poses.append(pose)
        msg.poses = poses
        return msg, kind

    def huge_path(self, count: int = 100_000) -> Any:
        """A random walk of ``count`` poses, 0.5 m apart (50 km for 10^5: under the 100 km limit)."""
        steps = self.rng.normal(size=(count, 2))
        steps *= 0.5 / np.maximum(np.hypot(steps[:, 0], steps[:, 1]), 1e-9)[:, None]
        points = np.cumsum(steps, axis=0)
        msg = self.PathMsg()
        msg.header.frame_id = "odom"
        poses = []
        for x, y in points.tolist():
            pose = self.PoseStamped()
            pose.pose.position.x, pose.pose.position.y = x, y
            pose.pose.orientation.w = 1.0
            poses.append(pose)
        msg.poses = poses
        return msg


# -- the run -------------------------------------------------------------------------------------------
@dataclass
class FuzzRun:
    """What one fuzz run sent and observed (the tests below check it)."""

    controller: str
    seed: int
    log_dir: Path
    sent: Counter = field(default_factory=Counter)  # topic -> messages published
    kinds: Counter = field(default_factory=Counter)  # (topic, kind) -> messages
    refused_by_probe: Counter = field(default_factory=Counter)  # rclpy refused to publish (topic, error)
    commands: list = field(default_factory=list)  # (monotonic, msg) from the controller
    cmd_vel: list = field(default_factory=list)  # (monotonic, TwistStamped) from the controller
    estimates: list = field(default_factory=list)  # (monotonic, msg) from the estimator
    true_states: list = field(default_factory=list)  # (monotonic, msg) /plant/odom_true
    diagnostics: list = field(default_factory=list)  # (monotonic, DiagnosticArray)
    rss_start: dict = field(default_factory=dict)
    rss_mid: dict = field(default_factory=dict)
    rss_end: dict = field(default_factory=dict)
    rss_peak: dict = field(default_factory=dict)
    alive: dict = field(default_factory=dict)  # node -> alive at the end of each phase
    exit_codes: dict = field(default_factory=dict)
    logs: dict = field(default_factory=dict)
    marks: dict = field(default_factory=dict)  # phase -> monotonic time
    recovery: dict = field(default_factory=dict)  # phase -> {check: (ok, detail)}
    callback_errors: dict = field(default_factory=dict)  # phase -> {node: count}
    wall: dict = field(default_factory=dict)
    foreign_nodes: list = field(default_factory=list)  # other nodes that joined our domain (cross-talk)

    def statuses(self, name: str, since: float = 0.0, until: float = math.inf) -> list:
        return [s for t, a in self.diagnostics if since <= t <= until for s in a.status if s.name == name]

    def counters_at(self, node: str, when: float) -> dict[str, int]:
        """The numeric keys of the node's last status on /diagnostics received before ``when``."""
        found = self.statuses(f"{node}: {TASKS[node]}", until=when)
        if not found:
            return {}
        return {k: int(v) for k, v in status_values(found[-1]).items() if re.fullmatch(r"-?\d+", v)}

    def counters(self, node: str, until: float = math.inf) -> dict[str, int]:
        """Largest value of every numeric key of the node's status on /diagnostics up to ``until``."""
        out: dict[str, int] = {}
        for s in self.statuses(f"{node}: {TASKS[node]}", until=until):
            for key, value in status_values(s).items():
                if re.fullmatch(r"-?\d+", value):
                    out[key] = max(out.get(key, 0), int(value))
        return out

    def errors(self, until: float = math.inf) -> dict[str, int]:
        out = {}
        for node in NODES:
            found = self.statuses(f"{node}: runtime", until=until)
            out[node] = max((int(status_values(s).get("callback_errors", 0)) for s in found), default=0)
        return out


def _collector(probe: Probe, topic: str, box: list, depth: int = 20000) -> None:
    """Subscribe with a deep queue (the probe is busy publishing): nothing the nodes publish is lost."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=qos.for_topic(topic).durability,
    )
    cls = topics.message_class(topics.TYPES[topic])
    probe.node.create_subscription(cls, topic, lambda m: box.append((time.monotonic(), m)), profile)


def _others(probe: Probe) -> list[str]:
    """Nodes on the probe's domain other than the probe (and, once started, other than ours)."""
    mine = {probe.node.get_name(), *NODES}
    names = probe.node.get_node_names()
    return sorted(n for n in names if n not in mine) + sorted(n for n in set(names) if names.count(n) > 1)


def _quiet_domain() -> int:
    """A ROS domain no other node uses (domain ids are only 1 to 100, and other test sessions run on this
    machine: a second plant or estimator on our domain would answer our inputs)."""
    for _ in range(10):
        domain = domain_id_for(offset=next(_offsets) * 7)
        with Probe(domain) as probe:
            probe.spin(1.0)
            if not _others(probe):
                return domain
    return domain


def _drain(probe: Probe, budget: float = 0.002) -> None:
    end = time.monotonic() + budget
    while time.monotonic() < end:
        probe.executor.spin_once(timeout_sec=0)


def _start(launch: Launch, controller: str, cov: bool) -> None:
    launch.start(
        "plant",
        {
            "mode": "realtime",
            "duration": 600.0,
            "command_timeout": 0.25,
            "wait_for": [f"{topics.ODOM_MEASURED}:1", f"{topics.COMMAND}:1"],
        },
    )
    launch.start("estimator", {"use_sim_time": True, "use_message_covariance": cov})
    launch.start(
        "controller",
        {
            **CONTROLLERS[controller],
            "use_sim_time": True,
            "startup_grace": 5.0,
            "stale_timeout": 0.4,
            "certificate_timeout": 2.0,
        },
    )
    launch.start("certificate_monitor", {"use_sim_time": True, "status_period": 0.2, "latch_error": False})


def _genuine(run: FuzzRun, since: float) -> dict[str, Any]:
    """Stamps of the estimates and commands the nodes published after ``since`` (monotonic)."""
    estimates = {
        stamp_to_ns(m.header.stamp) for t, m in run.estimates if t >= since and m.child_frame_id != FUZZ_CHILD
    }
    commands = [(t, m) for t, m in run.commands if t >= since and m.vector.z != FUZZ_Z]
    true = [stamp_to_ns(m.header.stamp) for t, m in run.true_states if t >= since]
    return {"estimates": estimates, "commands": commands, "true": true}


def _catch_up(probe: Probe, run: FuzzRun, limit: float = 3.0) -> None:
    """Spin until the probe has worked off what queued up while it was busy publishing: the plant's stamps
    it receives advance at about real time (a backlog advances them much faster)."""
    end = time.monotonic() + limit
    while time.monotonic() < end:
        before = stamp_to_ns(run.true_states[-1][1].header.stamp) if run.true_states else 0
        probe.spin(0.1)
        after = stamp_to_ns(run.true_states[-1][1].header.stamp) if run.true_states else 0
        if after - before <= 0.2 * NS:
            return


def _recover(run: FuzzRun, probe: Probe, launch: Launch, phase: str, timeout: float) -> None:
    """The fuzzer is silent: within ``timeout`` s the genuine loop must run again, judged over the last
    ``RECOVERY_SPAN`` s: the estimator publishes estimates of new plant steps, the controller answers
    them (or, when none come, stops), the plant steps and takes the controller's commands (or, when none
    come, brakes on its own), the monitor publishes its status and counts the new residuals. The
    thresholds are low (the loop runs slower than 50 Hz on a loaded machine): what they catch is a node
    that no longer serves, or serves a stale input as if it were fresh."""
    run.marks[f"{phase}_end"] = time.monotonic()
    _catch_up(probe, run)
    start = time.monotonic()
    plant_now = stamp_to_ns(run.true_states[-1][1].header.stamp) if run.true_states else 0
    checks: dict[str, tuple[bool, str]] = {}

    def evaluate() -> bool:
        now = time.monotonic()
        if now - start < RECOVERY_SPAN:
            return False
        lo = now - RECOVERY_SPAN
        got = _genuine(run, lo)
        recent = {s for s in got["estimates"] if s > plant_now}
        # estimates the controller answered (nominal or safe mode, not the watchdog's stop), by its counters
        answering = ("steps_nominal", "steps_safe")
        answered = sum(run.counters_at("controller", now).get(k, 0) for k in answering) - sum(
            run.counters_at("controller", lo).get(k, 0) for k in answering
        )
        plant_before, plant_after = run.counters_at("plant", lo), run.counters_at("plant", now)
        dropped = {
            k: plant_after[k] - plant_before.get(k, 0)
            for k in plant_after
            if k.startswith("dropped_") and plant_after[k] > plant_before.get(k, 0)
        }
        plant = run.statuses("plant: simulation", since=lo)
        braking = any("braking to a stop on its own" in s.message for s in plant)
        controller = run.statuses("controller: tracking", since=start)
        ctl = status_values(controller[-1]) if controller else {}
        estimator = run.statuses("estimator: filter", since=start)
        est_drop = status_values(estimator[-1]).get("last_drop", "") if estimator else "no status"
        monitor = run.statuses("certificate_monitor: certificate", since=lo)
        seen = ("residual_steps", "estimator_resets", "gated_measurements")
        progress = sum(run.counters_at("certificate_monitor", now).get(k, 0) for k in seen) - sum(
            run.counters_at("certificate_monitor", lo).get(k, 0) for k in seen
        )
        last_true = run.true_states[-1][1] if run.true_states else None
        speed = f"{last_true.twist.twist.linear.x:.2f} m/s" if last_true is not None else "?"
        checks.clear()
        steps = len(got["true"])  # the plant's rate: 50 Hz on a quiet machine, 10 Hz on a loaded one
        checks["estimator"] = (
            len(recent) >= max(3, 0.2 * steps),
            f"{len(recent)} estimates of new plant steps in the last {RECOVERY_SPAN:g} s; last_drop: {_short(est_drop)}",
        )
        # it answers the fresh estimates (and refuses few of them as out of order), or, when none come,
        # stops; answering without fresh estimates is answering a stale one
        refused = run.counters_at("controller", now).get("dropped_out_of_order", 0) - run.counters_at(
            "controller", lo
        ).get("dropped_out_of_order", 0)
        fresh = len(recent) >= 3
        answers = answered >= 2 and refused <= max(5, 0.2 * len(recent))
        checks["controller"] = (
            (fresh and answers) or (not fresh and ctl.get("mode") == "stop"),
            f"{answered} estimates answered, {len(recent)} fresh ones came, {refused} refused as out of order, "
            f"{len(got['commands'])} commands; mode {ctl.get('mode')!r}; last_drop: {_short(ctl.get('last_drop', ''))}",
        )
        # the plant takes most of the controller's commands (a few right after the fuzz may be out of order
        # behind a fuzzed stamp), or brakes on its own when none come
        accepted = len(got["commands"]) - sum(dropped.values())
        taken = accepted >= 1 and accepted >= len(got["commands"]) / 2
        plant_ok = steps >= 5 and (taken or (braking and not got["commands"]))
        checks["plant"] = (
            plant_ok,
            f"{len(got['true'])} steps, {len(got['commands'])} commands from the controller, of which dropped "
            f"{dropped or 0}; braking on its own: {braking}; speed {speed}; "
            f"last_drop: {_short(status_values(plant[-1]).get('last_drop', '') if plant else '')}",
        )
        checks["certificate_monitor"] = (
            len(monitor) >= 2 and (progress > 0 or not checks["estimator"][0]),
            f"{len(monitor)} statuses, {progress} new residuals counted",
        )
        return all(ok for ok, _ in checks.values())

    # evaluate() scans everything recorded so far: four times a second, not after every message, or the
    # test process takes the CPU the recovering nodes need
    probe.spin_until(evaluate, timeout + RECOVERY_SPAN, period=0.25)
    run.recovery[phase] = dict(checks)
    run.wall[f"recovery_{phase}"] = time.monotonic() - start
    run.alive[phase] = {name: launch.nodes[name].alive() for name in NODES}
    run.callback_errors[phase] = run.errors()


def _publish(run: FuzzRun, probe: Probe, topic: str, msg: Any, kind: str) -> None:
    try:
        probe.publisher(topic).publish(msg)
    except Exception as exc:  # rclpy refuses some messages (e.g. a string it cannot encode)
        run.refused_by_probe[(topic, type(exc).__name__)] += 1
        return
    run.sent[topic] += 1
    run.kinds[(topic, kind.split("/")[0])] += 1


def _garbage(fz: Fuzzer, topic: str) -> bytes:
    """Bytes that do not decode as the topic's type: random, truncated, or a lying sequence length."""
    kind = fz.pick(("random", "header_only", "long_lengths"))
    if topic == topics.CLOCK:  # a bounded type: Fast DDS refuses a payload beyond its 12 bytes
        return b"\x00\x01\x00\x00" + fz.rng.bytes(int(fz.rng.integers(0, 8)))
    if kind == "header_only":
        return b"\x00\x01\x00\x00"
    if kind == "long_lengths":
        return b"\x00\x01\x00\x00" + b"\xff\xff\xff\x7f" * int(fz.rng.integers(1, 64))
    return b"\x00\x01\x00\x00" + fz.rng.bytes(int(fz.rng.integers(0, 400)))


# -- HEAVY: the fuzz loop ------------------------------------------------------------------------------
WEIGHTS = {  # random actions per loop turn
    "estimator_step": 4.0,
    "odom_measured": 1.5,
    "control_applied": 1.0,
    "extrinsic": 1.0,
    "estimate": 3.0,
    "residual": 2.0,
    "status": 0.7,
    "path": 0.4,
    "command": 2.0,
    "clock": 1.5,
    "garbage": 0.6,
}
ACTION_OF = {  # the action that publishes on a topic (for the top-up)
    topics.CLOCK: "clock",
    topics.ODOM_MEASURED: "odom_measured",
    topics.CONTROL_APPLIED: "control_applied",
    topics.EXTRINSIC: "extrinsic",
    topics.ESTIMATE: "estimate",
    topics.RESIDUAL: "residual",
    topics.REFERENCE_PATH: "path",
    topics.CERTIFICATE_STATUS: "status",
    topics.COMMAND: "command",
}
MIN_PER_TOPIC = 20
FORCED_KINDS = ("frame_wrong", "nonfinite_all")  # test_drops_are_reported_on_diagnostics asserts these
FORCED_PER_TOPIC = 5
BURST = 2000


def _act(run: FuzzRun, probe: Probe, fz: Fuzzer, action: str, log: Any) -> None:
    """One fuzz action: a message (or a complete input set) on its topic(s)."""
    if action == "estimator_step":  # a complete input set at one stamp, any part of it malformed
        stamp, kind = fz.stamp(topics.ODOM_MEASURED)
        msg, k1 = fz.odometry(topics.ODOM_MEASURED, stamp)
        _publish(run, probe, topics.ODOM_MEASURED, msg, k1)
        for topic in (topics.CONTROL_APPLIED, topics.EXTRINSIC):
            msg, k2 = fz.vector(topic, stamp)
            _publish(run, probe, topic, msg, k2)
        if fz.chance(0.5):  # and the controller's half of the step
            msg, k3 = fz.odometry(topics.ESTIMATE, stamp)
            _publish(run, probe, topics.ESTIMATE, msg, k3)
        log(f"step {kind} {k1}")
    elif action in ("odom_measured", "estimate"):
        topic = topics.ODOM_MEASURED if action == "odom_measured" else topics.ESTIMATE
        msg, kind = fz.odometry(topic)
        _publish(run, probe, topic, msg, kind)
        if action == "estimate" and fz.chance(0.7):
            msg, k2 = fz.vector(topics.EXTRINSIC, msg.header.stamp)
            _publish(run, probe, topics.EXTRINSIC, msg, k2)
        log(f"{topic} {kind}")
    elif action in ("control_applied", "extrinsic", "residual", "command"):
        topic = next(t for t, a in ACTION_OF.items() if a == action)
        msg, kind = fz.vector(topic)
        _publish(run, probe, topic, msg, kind)
        log(f"{topic} {kind}")
    elif action == "status":
        msg, kind = fz.status()
        _publish(run, probe, topics.CERTIFICATE_STATUS, msg, kind)
        log(f"{topics.CERTIFICATE_STATUS} {kind}")
    elif action == "path":
        msg, kind = fz.path()
        _publish(run, probe, topics.REFERENCE_PATH, msg, kind)
        log(f"{topics.REFERENCE_PATH} {kind}")
    elif action == "clock":
        msg, kind = fz.clock()
        _publish(run, probe, topics.CLOCK, msg, kind)
        log(f"{topics.CLOCK} {kind} {msg.clock.sec} {msg.clock.nanosec}")
    else:
        topic = INPUTS[fz.order["garbage"][fz.count["garbage"] % len(INPUTS)]]  # each topic in turn
        fz.count["garbage"] += 1
        _publish(run, probe, topic, _garbage(fz, topic), "garbage")
        log(f"{topic} garbage")


def _burst(run: FuzzRun, probe: Probe, fz: Fuzzer, log: Any) -> None:
    """BURST messages on one topic at once, stamps repeated and out of order (at most 3 steps ahead)."""
    topic = fz.pick(
        (topics.ESTIMATE, topics.ODOM_MEASURED, topics.RESIDUAL, topics.COMMAND, topics.EXTRINSIC)
    )
    base = fz.now
    order = fz.rng.permutation(BURST) if fz.chance(0.5) else np.arange(BURST)
    for i in order.tolist():
        stamp = _time(*_split(max(base + DT * (i % 700 - 697), 0)))
        if topic in (topics.ESTIMATE, topics.ODOM_MEASURED):
            msg, _ = fz.odometry(topic, stamp)
        else:
            msg, _ = fz.vector(topic, stamp)
        _publish(run, probe, topic, msg, "burst")
        if i % 200 == 0:
            _drain(probe)
    log(f"{topic} burst {BURST}")


def _fast(run: FuzzRun, probe: Probe, fz: Fuzzer, log: Any) -> None:
    """A well-formed estimate (and xi) where the vehicle is, a few steps ahead of the plant, at an absurd
    but finite speed: the newest estimate the controller has until a genuine one passes its stamp."""
    stamp_ns = fz.now + 3 * DT
    where = run.true_states[-1][1].pose.pose.position if run.true_states else None
    x, y = (where.x, where.y) if where is not None else (0.0, 0.0)
    speed = fz.pick((1e300, 1e20, 1e6))
    msg = odometry_from_state(np.array([x, y, 0.0, speed]), stamp_ns, "bicycle", child_frame_id=FUZZ_CHILD)
    _publish(run, probe, topics.ESTIMATE, msg, "speed_absurd")
    _publish(run, probe, topics.EXTRINSIC, vector_from_array([0.9, 0.0], stamp_ns, "extrinsic"), "valid")
    log(f"{topics.ESTIMATE} speed_absurd {speed:g} at {stamp_ns / NS:.3f} s")


def _huge(run: FuzzRun, probe: Probe, fz: Fuzzer, first: bool, log: Any) -> None:
    """10^5 poses: valid and long (50 km); then the same at 1e8 m, and with a NaN."""
    if first:
        _publish(run, probe, topics.REFERENCE_PATH, fz.huge, "huge_1e5_valid")
        log(f"{topics.REFERENCE_PATH} huge_1e5_valid")
        return
    fz.huge.poses[-1].pose.position.x = 1e8
    _publish(run, probe, topics.REFERENCE_PATH, fz.huge, "huge_1e5_at_1e8_m")
    fz.huge.poses[-1].pose.position.x = math.nan
    _publish(run, probe, topics.REFERENCE_PATH, fz.huge, "huge_1e5_nan")
    log(f"{topics.REFERENCE_PATH} huge_1e5_at_1e8_m, huge_1e5_nan")


def _fuzz(run: FuzzRun, probe: Probe, launch: Launch, fz: Fuzzer, seconds: float, actions: Any) -> None:
    """HEAVY: ``seconds`` of seeded fuzz traffic on every input topic (one action per loop turn), with
    bursts and huge paths at fixed points of the phase; then, however slow the loop was on a loaded
    machine, a top-up: the scheduled events not reached, every path kind, undecodable bytes on every
    topic and ``MIN_PER_TOPIC`` messages on each."""
    pids = {name: launch.nodes[name].process.pid for name in NODES}
    start = time.monotonic()
    end = start + seconds
    bursts = [start + f * seconds for f in ((0.3,) if fz.future else (0.1, 0.3, 0.5, 0.7))]
    huge_at = [] if fz.future else [start + 0.2 * seconds, start + 0.35 * seconds]
    fast_at = [] if fz.future else [start + f * seconds for f in (0.15, 0.45, 0.6, 0.75, 0.9)]
    names = list(WEIGHTS)
    p = np.array([WEIGHTS[n] for n in names])
    p /= p.sum()

    def log(text: str) -> None:
        actions.write(f"{time.monotonic() - start:.3f} {text}\n")

    turn = 0
    while time.monotonic() < end:
        turn += 1
        if run.true_states:
            fz.now = stamp_to_ns(run.true_states[-1][1].header.stamp)
        now = time.monotonic()
        fz.pd_allowed = now < start + 0.4 * seconds
        if not fz.future and not run.rss_mid and now > start + 0.5 * seconds:
            run.rss_mid = {name: _rss_mb(pid) for name, pid in pids.items()}
        if huge_at and now >= huge_at[0]:
            _huge(run, probe, fz, len(huge_at) == 2, log)
            huge_at.pop(0)
        elif bursts and now >= bursts[0]:
            bursts.pop(0)
            _burst(run, probe, fz, log)
        elif fast_at and now >= fast_at[0]:
            fast_at.pop(0)
            _fast(run, probe, fz, log)
        else:
            _act(run, probe, fz, names[int(fz.rng.choice(len(names), p=p))], log)
        if turn % 4 == 0:
            _drain(probe)
        if turn % 50 == 0:
            for name, pid in pids.items():
                run.rss_peak[name] = max(run.rss_peak.get(name, 0.0), _rss_mb(pid))
        time.sleep(0.0005)
    # the top-up
    fz.pd_allowed = False
    while huge_at:
        _huge(run, probe, fz, len(huge_at) == 2, log)
        huge_at.pop(0)
    for _ in bursts:
        _burst(run, probe, fz, log)
    for _ in fast_at:
        _fast(run, probe, fz, log)
    while fz.count["path"] < len(PATH_KINDS):
        _act(run, probe, fz, "path", log)
    while fz.count["garbage"] < len(INPUTS):
        _act(run, probe, fz, "garbage", log)
    for topic, action in ACTION_OF.items():
        while run.sent[topic] < MIN_PER_TOPIC:
            _act(run, probe, fz, action, log)
    # and the drop kinds every node must report, however few messages the seeded choice gave a topic
    for forced in FORCED_KINDS:
        fz.forced = forced
        for action in ("odom_measured", "estimate", "control_applied", "extrinsic", "command"):
            for _ in range(FORCED_PER_TOPIC):
                _act(run, probe, fz, action, log)
    fz.forced = None
    if not fz.future and not run.rss_mid:
        run.rss_mid = {name: _rss_mb(pid) for name, pid in pids.items()}
    run.wall[f"overtime_{'future' if fz.future else 'malformed'}"] = max(0.0, time.monotonic() - end)
    # the genuine reference again, so the recovery is about the nodes, not the last fuzzed path
    ref = double_lane_change(140.0)
    probe.publisher(topics.REFERENCE_PATH).publish(
        path_from_points(np.stack([ref.x, ref.y], -1), 0, "odom", headings=ref.heading)
    )


@pytest.fixture(scope="module", params=["pure_pursuit", pytest.param("mppi", marks=pytest.mark.slow)])
def fuzz(request, tmp_path_factory) -> Iterator[FuzzRun]:
    controller = request.param
    log_dir = tmp_path_factory.mktemp(f"fuzz_{controller}") / "logs"
    domain = _quiet_domain()
    seed = SEED + (0 if controller == "pure_pursuit" else 1)
    run = FuzzRun(controller, seed, log_dir)
    t0 = time.monotonic()
    with Launch(domain, log_dir) as launch, Probe(domain) as probe:
        for topic, box in (
            (topics.COMMAND, run.commands),  # the controller's and, marked, the fuzzer's own
            (topics.ESTIMATE, run.estimates),  # the estimator's and, marked, the fuzzer's own
            (topics.ODOM_TRUE, run.true_states),
            (topics.DIAGNOSTICS, run.diagnostics),
            (topics.CMD_VEL, run.cmd_vel),
        ):
            _collector(probe, topic, box)
        # the estimator rebuilds its filter from the message covariance in one run (the covariance fuzz
        # reaches the filter), and ignores it (the shipped configuration) in the other
        _start(launch, controller, cov=controller == "pure_pursuit")
        fz = Fuzzer(np.random.default_rng(seed))
        fz.huge = fz.huge_path()  # 10^5 poses, built while the nodes start (seconds on a loaded machine)
        for topic, count in SUBSCRIBERS.items():
            assert probe.wait_for_subscribers(topic, count, 60), f"{topic}: fewer than {count} subscribers"
        # the genuine loop is closed: estimates and commands flow
        flowing = lambda: all(len(_genuine(run, 0)[k]) >= 5 for k in ("estimates", "commands", "true"))  # noqa: E731
        assert probe.spin_until(flowing, 60, launch.check_alive), "the closed loop did not start"
        probe.spin(1.0)
        run.wall["startup"] = time.monotonic() - t0
        run.rss_start = {name: _rss_mb(launch.nodes[name].process.pid) for name in NODES}
        run.marks["start"] = time.monotonic()
        with open(log_dir / "fuzz_actions.txt", "w") as actions:
            actions.write(f"seed {seed} controller {controller}\n")
            t = time.monotonic()
            _fuzz(run, probe, launch, fz, FUZZ_SECONDS, actions)
            run.wall["malformed"] = time.monotonic() - t
            _recover(run, probe, launch, "malformed", timeout=20.0)
            actions.write("--- future\n")
            fz.future = True
            t = time.monotonic()
            _fuzz(run, probe, launch, fz, FUTURE_SECONDS, actions)
            run.wall["future"] = time.monotonic() - t
            _recover(run, probe, launch, "future", timeout=2.0)
        run.foreign_nodes = _others(probe)
        run.rss_end = {name: _rss_mb(launch.nodes[name].process.pid) for name in NODES}
        run.logs = {name: launch.nodes[name].log() for name in NODES}
        run.exit_codes = launch.stop_all()
    run.wall["total"] = time.monotonic() - t0
    summary = _summary(run)
    (log_dir / "summary.txt").write_text(summary, "utf8")
    _write_timeline(run, log_dir / "diagnostics.txt")
    print(summary)
    yield run
    # tens of thousands of recorded messages: dropped with the run, so that the later tests' probes (in
    # this process) do not pay for them in garbage-collection pauses
    for box in (run.commands, run.cmd_vel, run.estimates, run.true_states, run.diagnostics):
        box.clear()
    gc.collect()


def _write_timeline(run: FuzzRun, file: Path) -> None:
    """Every node status on /diagnostics, one line each (seconds from the fuzz start), for a post-mortem."""
    t0 = run.marks.get("start", 0.0)
    with open(file, "w", encoding="utf8") as out:
        for phase, t in run.marks.items():
            out.write(f"{t - t0:9.3f} --- {phase}\n")
        for t, array in run.diagnostics:
            for status in array.status:
                values = status_values(status)
                keep = {k: v[:80] for k, v in values.items() if k in ("mode", "time", "steps", "last_drop")}
                out.write(f"{t - t0:9.3f} {status.name} {status.message[:120]!r} {keep}\n")


def _summary(run: FuzzRun) -> str:
    lines = [
        f"fuzz {run.controller} seed {run.seed}: wall { ({k: round(v, 1) for k, v in run.wall.items()}) }"
    ]
    lines.append(f"  sent {dict(run.sent)} (total {sum(run.sent.values())})")
    if run.foreign_nodes:
        lines.append(f"  WARNING: other nodes on our domain (cross-talk): {run.foreign_nodes}")
    if run.refused_by_probe:
        lines.append(f"  refused by the probe's rclpy: {dict(run.refused_by_probe)}")
    for name in NODES:
        lines.append(
            f"  {name}: RSS {run.rss_start.get(name, 0):.0f} -> mid {run.rss_mid.get(name, 0):.0f} -> "
            f"peak {run.rss_peak.get(name, 0):.0f} -> end {run.rss_end.get(name, 0):.0f} MB; "
            f"drops { ({k: v for k, v in run.counters(name).items() if 'drop' in k}) }"
        )
    ctl = run.counters("controller")
    steps = {k: v for k, v in ctl.items() if k.startswith("steps_")}
    genuine = sum(1 for _, m in run.commands if m.vector.z != FUZZ_Z)
    lines.append(
        f"  controller decisions {steps}, skipped_steps {ctl.get('skipped_steps')}; commands seen {genuine}"
    )
    lines.append(f"  kinds {dict(sorted(Counter(k for _, k in run.kinds.elements()).items()))}")
    lines.append(f"  callback errors {run.callback_errors}")
    for phase, checks in run.recovery.items():
        for node, (ok, detail) in checks.items():
            lines.append(f"  recovery after {phase}: {node} {'ok' if ok else 'FAILED'}: {detail}")
    for name, log in run.logs.items():
        raised = Counter(re.findall(r"callback raised (.*?) \(\d+ so far\)", log))
        if raised:
            lines.append(f"  {name} log: {dict(raised)}")
    return "\n".join(lines)


# -- the acceptance checks ------------------------------------------------------------------------------
def test_the_fuzz_reached_every_input_topic(fuzz):
    for topic in INPUTS:
        assert fuzz.sent[topic] >= MIN_PER_TOPIC, (
            f"only {fuzz.sent[topic]} messages on {topic}: {dict(fuzz.sent)}"
        )
        assert fuzz.kinds[(topic, "garbage")] > 0, f"no undecodable bytes on {topic}"
    assert fuzz.kinds[(topics.ESTIMATE, "speed_absurd")] == 5
    for kind in (*PATH_KINDS, "huge_1e5_valid", "huge_1e5_at_1e8_m", "huge_1e5_nan"):
        assert fuzz.kinds[(topics.REFERENCE_PATH, kind)] > 0, f"no {kind} path: {dict(fuzz.kinds)}"
    assert sum(n for (_, kind), n in fuzz.kinds.items() if kind == "burst") == 5 * BURST


def test_every_node_survives_the_fuzz(fuzz):
    assert not fuzz.foreign_nodes, f"another session's nodes joined our domain: {fuzz.foreign_nodes}"
    for phase, alive in fuzz.alive.items():
        dead = [name for name, ok in alive.items() if not ok]
        assert not dead, f"dead after the {phase} phase: {dead} (seed {fuzz.seed}); logs in {fuzz.log_dir}"
    for name, log in fuzz.logs.items():
        assert "Traceback" not in log, f"{name} logged a traceback:\n{log[log.index('Traceback') :][:3000]}"
        assert "Segmentation fault" not in log and "terminate called" not in log, f"{name}: {log[-3000:]}"
    assert all(code == 0 for code in fuzz.exit_codes.values()), f"unclean shutdown: {fuzz.exit_codes}"


def test_no_non_finite_command_and_the_plant_state_stays_finite(fuzz):
    genuine = [m for _, m in fuzz.commands if m.vector.z != FUZZ_Z]
    assert len(genuine) >= 30, f"only {len(genuine)} controller commands seen"
    # the collector saw most commands the controller published (its decisions on /diagnostics): all of
    # them on a quiet machine; on a loaded one DDS drops some from the publisher's 200-sample history
    decisions = sum(v for k, v in fuzz.counters("controller").items() if k.startswith("steps_"))
    assert len(genuine) >= 0.5 * decisions, f"{len(genuine)} commands seen of {decisions} published"
    bad = [
        (stamp_to_ns(m.header.stamp), m.vector.x, m.vector.y)
        for m in genuine
        if not np.isfinite(_command_values(m)).all()
    ]
    assert not bad, f"{len(bad)} non-finite commands, first {bad[:5]} (seed {fuzz.seed})"
    states = [m for _, m in fuzz.true_states]
    non_finite = [
        stamp_to_ns(m.header.stamp)
        for m in states
        if not all(
            math.isfinite(v)
            for v in (
                m.pose.pose.position.x,
                m.pose.pose.position.y,
                m.pose.pose.orientation.z,
                m.twist.twist.linear.x,
            )
        )
    ]
    assert not non_finite, f"the plant's true state became non-finite at {non_finite[:5]}"
    estimates = [m for _, m in fuzz.estimates if m.child_frame_id != FUZZ_CHILD]
    assert estimates, "no estimate seen"
    bad_est = [
        stamp_to_ns(m.header.stamp)
        for m in estimates
        if not (
            np.isfinite(m.pose.covariance).all()
            and np.isfinite(m.twist.covariance).all()
            and math.isfinite(m.pose.pose.position.x + m.pose.pose.position.y + m.twist.twist.linear.x)
        )
    ]
    assert not bad_est, f"non-finite estimates at {bad_est[:5]}"


def test_cmd_vel_is_finite_and_physical(fuzz):
    """The controller's TwistStamped for Nav2-style bases: finite, and a speed a car can have (the bicycle's
    reference speed is at most 40 m/s; 100 m/s leaves room), whatever estimate it answered (the fuzzer
    sends five well-formed estimates at 1e6 to 1e300 m/s, besides the random ones)."""
    assert fuzz.cmd_vel, "no cmd_vel seen"
    bad = [
        (m.header.stamp.sec, m.header.stamp.nanosec, m.twist.linear.x, m.twist.angular.z)
        for _, m in fuzz.cmd_vel
        if not (math.isfinite(m.twist.linear.x) and math.isfinite(m.twist.angular.z))
        or not 0.0 <= m.twist.linear.x <= CMD_VEL_MAX_SPEED
    ]
    assert not bad, (
        f"{len(bad)} of {len(fuzz.cmd_vel)} cmd_vel out of bounds, first {bad[:3]} (seed {fuzz.seed})"
    )


def _command_values(msg: Any) -> np.ndarray:
    return np.array([msg.vector.x, msg.vector.y, msg.vector.z])


def test_rss_stays_bounded(fuzz):
    """Bound: the largest thing a node may legitimately keep is a reference path of at most 10^6 resampled
    points (5 float64 arrays, 40 MB), plus the transient Python objects of a 10^5-pose Path message
    (~100 MB, which the allocator may not return), the DDS queues (200 samples of small messages) and the
    counters' bounded histories: 300 MB leaves room for that and fails for memory that grows with the number
    (~10^4) or the magnitude of the fuzzed messages. Over the second half of the malformed phase, where no
    huge path is sent, a node must grow by less than 60 MB."""
    for name in NODES:
        grown = fuzz.rss_end[name] - fuzz.rss_start[name]
        peak = fuzz.rss_peak.get(name, 0.0) - fuzz.rss_start[name]
        assert grown < RSS_GROWTH_MB and peak < RSS_GROWTH_MB, (
            f"{name}: RSS {fuzz.rss_start[name]:.0f} -> {fuzz.rss_end[name]:.0f} MB (peak +{peak:.0f} MB)"
        )
        late = fuzz.rss_end[name] - fuzz.rss_mid[name]
        assert late < RSS_LATE_GROWTH_MB, f"{name}: RSS grew {late:.0f} MB after the middle of the fuzz"


def test_drops_are_reported_on_diagnostics(fuzz):
    for name in ("estimator", "controller", "plant"):
        drops = {k: v for k, v in fuzz.counters(name).items() if k.startswith("dropped_")}
        assert sum(drops.values()) > 0, f"{name} reported no dropped input: {fuzz.counters(name)}"
        for kind in ("dropped_non_finite", "dropped_frame_id"):
            assert drops.get(kind, 0) > 0, f"{name}: no {kind} in {drops}"
    for name in ("estimator", "controller"):
        assert fuzz.counters(name).get("dropped_out_of_order", 0) > 0, fuzz.counters(name)
    monitor = fuzz.counters("certificate_monitor")
    assert monitor.get("dropped_residuals", 0) > 0, monitor


# rclpy's own /clock subscription (use_sim_time) raises on a negative /clock before any node code runs;
# the runtime catches it (and the controller commands a stop). Reported, not asserted (docstring below).
RCLPY_NEGATIVE_CLOCK = "ValueError: Seconds value must not be negative at time.py:"


def _raised(log: str) -> Counter:
    return Counter(re.findall(r"callback raised (.*?) \(\d+ so far\)", log))


def test_malformed_inputs_raise_no_callback_error(fuzz):
    """The documented contract (docs/ros.md, Bad input): a malformed message is dropped and counted, not an
    exception in a callback (the runtime catches it, reports ERROR for 10 s, and the controller commands a
    stop). It holds for every fuzzed input except a /clock with a negative ``sec``: rclpy's TimeSource
    raises ``ValueError`` in its own subscription callback, in every use_sim_time node; those are counted
    and printed, and must come from the negative clocks alone."""
    raised = {name: _raised(log) for name, log in fuzz.logs.items()}
    other = {
        name: {e: n for e, n in r.items() if not e.startswith(RCLPY_NEGATIVE_CLOCK)}
        for name, r in raised.items()
    }
    other = {name: r for name, r in other.items() if r}
    assert not other, f"callback errors for malformed inputs (seed {fuzz.seed}): {other}"
    clock = {
        name: sum(n for e, n in r.items() if e.startswith(RCLPY_NEGATIVE_CLOCK)) for name, r in raised.items()
    }
    # a negative sec: the "negative" clocks, and undecodable bytes on /clock that decode after all
    negative = fuzz.kinds[(topics.CLOCK, "negative")] + fuzz.kinds[(topics.CLOCK, "garbage")]
    errors = fuzz.callback_errors["future"]
    for name in NODES:  # every callback error is one of those logged (the runtime logs each one)
        assert errors[name] == clock[name], (name, errors[name], raised[name])
        assert clock[name] <= negative, f"{name}: {clock[name]} clock errors for {negative} negative clocks"
    print(f"known: rclpy raised on {negative} negative /clock messages: {clock}")


def test_published_stamps_are_not_wrapped(fuzz):
    """An input stamp sec = 2**31 - 1 with nanosec >= 10^9 is, in nanoseconds, beyond the largest stamp a
    message can carry; an output stamped with it must not wrap around to a negative sec."""
    commands = [m for _, m in fuzz.commands if m.vector.z != FUZZ_Z]
    estimates = [m for _, m in fuzz.estimates if m.child_frame_id != FUZZ_CHILD]
    wrapped = [
        (name, m.header.stamp.sec, m.header.stamp.nanosec)
        for name, box in (("controller", commands), ("estimator", estimates))
        for m in box
        if m.header.stamp.sec < 0
    ]
    assert not wrapped, f"{len(wrapped)} outputs with a wrapped (negative) stamp, first {wrapped[:3]}"


def test_nodes_work_again_after_malformed_inputs(fuzz):
    failed = {node: detail for node, (ok, detail) in fuzz.recovery["malformed"].items() if not ok}
    assert not failed, f"after the malformed phase (seed {fuzz.seed}, logs {fuzz.log_dir}): {failed}"


def test_nodes_work_again_after_far_future_stamps(fuzz):
    failed = {node: detail for node, (ok, detail) in fuzz.recovery["future"].items() if not ok}
    assert not failed, f"after the far-future stamps (seed {fuzz.seed}, logs {fuzz.log_dir}): {failed}"
