"""A vehicle this project did not build: a dynamic bicycle with tyre slip and a rate-limited steering servo.

Our models (the kinematic bicycle, its Koopman and neural fits) were never trained on it. It runs as an
rclpy node the way a foreign simulator would: stepped by a wall-clock timer at 50 Hz with its own jitter,
odometry stamped with the wall clock and published best-effort (sensor-data QoS), the command taken from
``cmd`` (geometry_msgs/Vector3Stamped, steering angle and acceleration) as the newest one arrives, no
extrinsic topic, a volatile path republished every second until it drives.

Dynamics (SI units), state ``[x, y, psi, vx, vy, r, delta, a]``::

    alpha_f = delta - atan((vy + l_f r) / vx),  alpha_r = -atan((vy - l_r r) / vx)
    F_f = D_f tanh(C_f alpha_f / D_f),  F_r = D_r tanh(C_r alpha_r / D_r)   (D = mu m g * axle share)
    m (vy' + vx r) = F_f cos(delta) + F_r,   I_z r' = l_f F_f cos(delta) - l_r F_r
    vx' = a + vy r - c_d vx,   a' = (a_cmd - a) / tau_a
    delta' = clip((delta_cmd - delta) / tau_s, -rate_max, rate_max)   (the servo)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SlipBicycle:
    """The foreign plant's equations (no rclpy); ``step(command, dt)`` integrates with 2 ms substeps."""

    mass: float = 1500.0
    yaw_inertia: float = 2250.0
    l_front: float = 1.2
    l_rear: float = 1.3
    stiffness_front: float = 80_000.0
    stiffness_rear: float = 90_000.0
    mu: float = 0.9
    drag: float = 0.02
    accel_lag: float = 0.15
    servo_lag: float = 0.08
    servo_rate: float = 0.8  # rad/s
    steer_limit: float = 0.5
    state: np.ndarray = field(default_factory=lambda: np.zeros(8))

    def derivative(self, s: Sequence[float], delta_cmd: float, a_cmd: float) -> list[float]:
        """ds/dt at state ``s`` for the (already clipped) commands; plain floats, no numpy: it runs 40 times
        per 20 ms tick, and numpy's scalar overhead made the simulator miss its own rate on a slow machine."""
        _, _, psi, vx, vy, r, delta, a = s
        vx_safe = max(vx, 0.5)
        alpha_f = delta - math.atan((vy + self.l_front * r) / vx_safe)
        alpha_r = -math.atan((vy - self.l_rear * r) / vx_safe)
        length = self.l_front + self.l_rear
        load_f = self.mu * self.mass * 9.81 * self.l_rear / length
        load_r = self.mu * self.mass * 9.81 * self.l_front / length
        force_f = load_f * math.tanh(self.stiffness_front * alpha_f / load_f)
        force_r = load_r * math.tanh(self.stiffness_rear * alpha_r / load_r)
        lateral = 1.0 if vx > 0.5 else vx / 0.5  # tyre forces fade out at stand-still
        dvy = (force_f * math.cos(delta) + force_r) / self.mass * lateral - vx * r
        dr = (self.l_front * force_f * math.cos(delta) - self.l_rear * force_r) / self.yaw_inertia * lateral
        ddelta = min(max((delta_cmd - delta) / self.servo_lag, -self.servo_rate), self.servo_rate)
        return [
            vx * math.cos(psi) - vy * math.sin(psi),
            vx * math.sin(psi) + vy * math.cos(psi),
            r,
            a + vy * r - self.drag * vx,
            dvy,
            dr,
            ddelta,
            (a_cmd - a) / self.accel_lag,
        ]

    def step(self, command: np.ndarray, dt: float) -> None:
        """Hold ``command`` = [steering angle rad, acceleration m/s^2] for ``dt`` s (RK4, <= 2 ms substeps)."""
        delta_cmd = min(max(float(command[0]), -self.steer_limit), self.steer_limit)
        a_cmd = min(max(float(command[1]), -4.0), 3.0)
        substeps = max(1, math.ceil(dt / 0.002))
        h = dt / substeps
        s = [float(v) for v in self.state]

        def shifted(k: list[float], scale: float) -> list[float]:
            return [v + scale * kv for v, kv in zip(s, k, strict=True)]

        for _ in range(substeps):
            k1 = self.derivative(s, delta_cmd, a_cmd)
            k2 = self.derivative(shifted(k1, 0.5 * h), delta_cmd, a_cmd)
            k3 = self.derivative(shifted(k2, 0.5 * h), delta_cmd, a_cmd)
            k4 = self.derivative(shifted(k3, h), delta_cmd, a_cmd)
            slope = [p + 2 * q + 2 * w + z for p, q, w, z in zip(k1, k2, k3, k4, strict=True)]
            s = shifted(slope, h / 6.0)
        self.state = np.array(s)


class ForeignVehicleNode:
    """The slip bicycle as a ROS node on a Probe's rclpy node (spun by the test): wall-clock timer at
    ``rate`` Hz with up to ``jitter`` s of random delay per tick, best-effort ``odom_topic``, ``cmd_topic``
    in, the path on ``path_topic`` (volatile, every second). Records (wall time, state, command).

    ``friction(t)`` sets the road's friction coefficient ``mu`` at ``t`` seconds of driving (default: the
    plant's constant 0.9); with ``extrinsic_topic`` the vehicle publishes ``[mu, 0]`` there each tick (a
    road-condition estimate, geometry_msgs/Vector3Stamped; this vehicle has no wind), else nothing."""

    def __init__(
        self,
        node,
        path_points: np.ndarray,
        speed: float = 10.0,
        rate: float = 50.0,
        jitter: float = 0.004,
        seed: int = 0,
        odom_topic: str = "/vehicle/odom",
        cmd_topic: str = "/vehicle/cmd",
        path_topic: str = "/vehicle/plan",
        noise: tuple[float, float, float, float] = (0.02, 0.02, 0.005, 0.02),
        friction: Callable[[float], float] | None = None,
        extrinsic_topic: str | None = None,
    ) -> None:
        from geometry_msgs.msg import Vector3Stamped
        from nav_msgs.msg import Odometry
        from nav_msgs.msg import Path as PathMsg
        from rclpy.qos import qos_profile_sensor_data

        from cert_mppi_ros.ros import qos

        self.node = node
        self.plant = SlipBicycle()
        heading = math.atan2(path_points[1, 1] - path_points[0, 1], path_points[1, 0] - path_points[0, 0])
        self.plant.state[:4] = [path_points[0, 0], path_points[0, 1], heading, speed]
        self.points = path_points
        self.rng = np.random.default_rng(seed)
        self.jitter = float(jitter)
        self.noise = np.asarray(noise)
        self.command = np.zeros(2)
        self.command_stamps: list[int] = []
        self.log: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.last_wall: float | None = None
        self.running = False
        self.path_msg = None
        self.friction = friction
        self.driving_since: float | None = None
        self.pub_xi = (
            node.create_publisher(Vector3Stamped, extrinsic_topic, qos.STREAM) if extrinsic_topic else None
        )
        self.pub_odom = node.create_publisher(Odometry, odom_topic, qos_profile_sensor_data)
        self.pub_path = node.create_publisher(PathMsg, path_topic, qos.VISUAL)  # volatile
        node.create_subscription(Vector3Stamped, cmd_topic, self.on_cmd, qos.STREAM)
        self.timer = node.create_timer(1.0 / rate, self.tick)
        node.create_timer(1.0, self.publish_path)

    def on_cmd(self, msg) -> None:
        values = np.array([msg.vector.x, msg.vector.y])
        if np.isfinite(values).all():
            self.command = values
            self.command_stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def publish_path(self) -> None:
        from cert_mppi_ros.ros.conversions import ns_to_stamp, path_from_points

        if self.running and self.path_msg is not None:
            return  # driving: the path was delivered; publishing a long one (seconds) would stall the sim
        if self.path_msg is None:  # built once: a long path takes a while, and would stall the vehicle
            self.path_msg = path_from_points(self.points, time.time_ns(), "odom")
        self.path_msg.header.stamp = ns_to_stamp(time.time_ns())
        self.pub_path.publish(self.path_msg)

    def tick(self) -> None:
        from cert_mppi_ros.ros.conversions import odometry_from_state

        time.sleep(self.rng.uniform(0.0, self.jitter))  # the simulator's own jitter
        now = time.monotonic()
        if self.running and self.driving_since is None:
            self.driving_since = now
        if self.friction is not None:
            self.plant.mu = float(
                self.friction(0.0 if self.driving_since is None else now - self.driving_since)
            )
        if self.running and self.last_wall is not None:
            self.plant.step(self.command, now - self.last_wall)
        self.last_wall = now
        s = self.plant.state
        measured = np.array([s[0], s[1], s[2], s[3]]) + self.noise * self.rng.standard_normal(4)
        msg = odometry_from_state(  # with the covariance of its noise, as a vehicle's odometry carries
            measured, time.time_ns(), "bicycle", "odom", "base_link", covariance=np.diag(self.noise**2)
        )
        msg.twist.twist.linear.y = float(s[4])
        msg.twist.twist.angular.z = float(s[5])
        self.pub_odom.publish(msg)
        if self.pub_xi is not None:
            from cert_mppi_ros.ros.conversions import vector_from_array

            self.pub_xi.publish(vector_from_array([self.plant.mu, 0.0], time.time_ns(), "base_link"))
        if self.running:
            self.log.append((now, s.copy(), self.command.copy()))


SPEED = 10.0  # the double lane change's speed [m/s]
# The estimator on a vehicle its model was not identified on: R from the odometry's covariance (the
# vehicle says how noisy it is) and Q = 3 x the model's (the pose-frame model's calibrated Q): of 1, 3, 10,
# 30 the scale whose median NIS (offline, 3 seeds of this manoeuvre on SlipBicycle) came closest to
# chi-square's 3.36 for n = 4 (3.7-3.9, 3.4-3.5, 3.1-3.2, 2.7-2.8). The world-frame lifted filter needed
# x 10 here (10.9, 6.0, 3.7, 2.4); with Q x 1 it lagged the heading by up to 0.08 rad in the lane changes
# and MPPI oscillated. docs/ros.md, "A foreign vehicle".
FOREIGN_FILTER = {"use_message_covariance": True, "process_noise_scale": 3.0}
# MPPI plans from the state its command meets: actuation_delay = the servo's time constant (the vehicle's
# spec, SlipBicycle.servo_lag), so the rollouts' instant steering does not chase a lagging yaw response.
# Pure pursuit runs without it (it has its own look-ahead; with it, it tracks worse: 0.09 vs 0.065 m offline).
FOREIGN_MPPI = {"compile": True, "actuation_delay": 0.08}
REMAPS = {"odom": "/vehicle/odom", "plan": "/vehicle/plan", "cmd": "/vehicle/cmd"}


def drive(
    tmp_path,
    domain: int,
    algorithm: str,
    seconds: float,
    params: dict | None = None,
    estimator: dict | None = None,
    seed: int = 3,
    friction: Callable[[float], float] | None = None,
) -> dict:
    """Drive the double lane change on the foreign vehicle (a ROS node in this process) with the
    ``controller`` executable (``algorithm``, ``params``) on ROS domain ``domain``; return rate, ages,
    modes and tracking. With ``estimator`` (its parameters) the controller follows the estimator's
    filtered odometry (inputs: held) instead of the raw one. With ``friction(t)`` the road's friction
    changes over the drive and the vehicle publishes it on ``/vehicle/extrinsic``, which the controller
    (and estimator) take as xi. ``seed``: the vehicle's noise and jitter."""
    from cert_mppi_ros.core.paths import ReferencePath, double_lane_change
    from cert_mppi_ros.ros import topics
    from cert_mppi_ros.ros.conversions import status_values
    from cert_mppi_ros.ros.diagnostics import is_node_status
    from cert_mppi_ros.rostools.launch import Launch
    from cert_mppi_ros.rostools.probe import Probe

    path = double_lane_change(SPEED * max(seconds, 12.0) + 40.0)
    points = np.stack([path.x, path.y], -1)
    extrinsic = "/vehicle/extrinsic" if friction is not None else None
    with Launch(domain, tmp_path / f"logs_{algorithm}") as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        vehicle = ForeignVehicleNode(
            probe.node, points, speed=SPEED, seed=seed, friction=friction, extrinsic_topic=extrinsic
        )
        remaps = dict(REMAPS)
        if extrinsic is not None:
            remaps["extrinsic"] = extrinsic
        if estimator is not None:
            launch.start(
                "estimator",
                {"inputs": "held", **estimator},
                wiring=False,
                remaps={
                    "odom": "/vehicle/odom",
                    "cmd": "/vehicle/cmd",
                    "odometry/filtered": "/vehicle/filtered",
                    **({"extrinsic": extrinsic} if extrinsic else {}),
                },
            )
            remaps.update(odom="/vehicle/filtered", vehicle_odom="/vehicle/odom")
        launch.start(
            "controller",
            {"algorithm": algorithm, "reference_speed": SPEED, "startup_grace": 600.0, **(params or {})},
            wiring=False,
            remaps=remaps,
        )

        def status(node: str = "controller"):
            found = [s for _, a in diags for s in a.status if is_node_status(s.name, node)]
            return found[-1] if found else None

        ready = lambda: status() is not None and status_values(status()).get("reference") == "True"  # noqa: E731
        assert probe.spin_until(ready, 240, launch.check_alive), "the controller never got the volatile path"
        assert probe.spin_until(lambda: len(vehicle.command_stamps) > 5, 30, launch.check_alive)
        vehicle.running = True
        start = time.time_ns()
        probe.spin_until(lambda: False, seconds, launch.check_alive)
        end = time.time_ns()
        probe.spin(1.2)  # the last commands and the next periodic status
        # the controller's rate, by the stamps it put on its commands (not by when the test process,
        # busy simulating the vehicle, got round to them)
        stamps = [s for s in vehicle.command_stamps if start <= s < end]
        commands, elapsed = len(stamps) - 1, (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 1.0
        stops = [
            s.message
            for _, a in diags
            for s in a.status
            if is_node_status(s.name, "controller") and status_values(s).get("mode") == "stop"
        ]
        values = status_values(status())
        filtered = status_values(status("estimator")) if estimator is not None else {}
        assert launch.nodes["controller"].alive()
    states = np.array([s for _, s, _ in vehicle.log])
    _, lateral = ReferencePath.from_waypoints(points).project(states[:, :2])
    return {
        "rate_hz": commands / elapsed,
        "age_ms_median": float(values.get("command_age_ms_median", "nan")),
        "steps_stop": int(values.get("steps_stop", 0)),
        "steps_safe": int(values.get("steps_safe", 0)),
        "lateral_rmse_m": float(np.sqrt(np.mean(lateral**2))),
        "lateral_max_m": float(np.abs(lateral).max()),
        "compute_ms_median": float(values.get("compute_ms_median", "nan")),
        "message": status().message,
        "estimator_nis_median": float(filtered.get("nis_median", "nan")),
        "stop_reasons": sorted(set(stops))[:3],
    }
