"""Model-free baseline controllers: pure pursuit for the bicycle, PD plus feed-forward for Duffing.

They drive ``cert-mppi simulate`` and serve as the documented safe fallback of the ROS controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..plants import Duffing, KinematicBicycle
from ..plants.scenario import TrackingScenario


@dataclass
class PurePursuit:
    """Pure pursuit on ``scenario.path`` with a proportional speed loop.

    Steering ``delta = atan(2 L sin(alpha) / l_d)`` towards the path point ``l_d = lookahead_time * v +
    min_lookahead`` metres ahead of the vehicle's projection; acceleration ``a = speed_gain (v_ref - v)``.
    """

    plant: KinematicBicycle
    scenario: TrackingScenario
    lookahead_time: float = 0.6
    min_lookahead: float = 3.0
    speed_gain: float = 1.0
    speed_scale: float = 1.0

    def reset(self) -> None:
        pass

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        del time, extrinsic
        path = self.scenario.path
        assert path is not None
        px, py, psi, v = state
        s, _ = path.project(state[None, :2])
        lookahead = self.min_lookahead + self.lookahead_time * max(v, 0.0)
        target = path.sample(s[0] + lookahead)
        alpha = np.arctan2(target[1] - py, target[0] - px) - psi
        delta = np.arctan2(2.0 * self.plant.params.wheelbase * np.sin(alpha), lookahead)
        accel = self.speed_gain * (self.speed_scale * self.scenario.speed - v)
        return self.plant.clip_control(np.array([delta, accel]))


@dataclass
class DuffingPD:
    """``u = q_ref'' + c q_ref' + q_ref^3 + kp (q_ref - q) + kd (q_ref' - q')`` (feed-forward + PD)."""

    plant: Duffing
    scenario: TrackingScenario
    kp: float = 4.0
    kd: float = 3.0

    def reset(self) -> None:
        pass

    def command(self, time: float, state: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
        del extrinsic
        sc = self.scenario
        q_ref, dq_ref = sc.reference(np.array([time]))[0]
        ddq_ref = -sc.ref_amplitude * sc.ref_omega**2 * np.sin(sc.ref_omega * time)
        u = ddq_ref + self.plant.params.damping * dq_ref + q_ref**3
        u += self.kp * (q_ref - state[0]) + self.kd * (dq_ref - state[1])
        return self.plant.clip_control(np.array([u]))


def baseline_controller(
    plant: KinematicBicycle | Duffing, scenario: TrackingScenario
) -> PurePursuit | DuffingPD:
    if isinstance(plant, KinematicBicycle):
        return PurePursuit(plant, scenario)
    return DuffingPD(plant, scenario)
