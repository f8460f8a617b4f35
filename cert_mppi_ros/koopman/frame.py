r"""The coordinate frame a Koopman model is lifted in: the world, or the pose of the rollout's start.

A vehicle's dynamics do not depend on where the world origin is or which way its axes point. A model lifted
in world coordinates does (its observables hold absolute positions), so it predicts differently after the
world is shifted, and ISS can only be bought by shrinking those positions. A model in the **pose frame**
is lifted in the frame of a pose ``(p_x, p_y, psi)`` of the vehicle, the *anchor*:

    X   =  cos(psi_a) (p_x - p_x,a) + sin(psi_a) (p_y - p_y,a)    [m]   (ahead of the anchor)
    Y   = -sin(psi_a) (p_x - p_x,a) + cos(psi_a) (p_y - p_y,a)    [m]   (to its left)
    Phi = wrap(psi - psi_a)                                        [rad] (in (-pi, pi])

and every other state (the speed) is kept. A prediction starts from its own initial state as the anchor
(``X = Y = Phi = 0``) and is composed back onto that pose, so it shifts and rotates with the world exactly
(to rounding): see :meth:`PoseFrame.to_relative` / :meth:`PoseFrame.to_world`.

Serialized as JSON, ``{"kind": "world"}`` or ``{"kind": "pose", "x": 0, "y": 1, "heading": 2}`` (the state
indices of the pose).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.arrays import namespace
from ..core.dynamics import Array
from ..core.errors import ConfigError

KINDS = ("world", "pose")


@dataclass(frozen=True)
class PoseFrame:
    """Which frame a model is lifted in; ``kind='world'`` is the identity (see the module docstring).

    Attributes
    ----------
    kind : 'world' or 'pose'.
    x, y, heading : state indices of the planar position [m] and the heading [rad] (kind 'pose' only).
    """

    kind: str = "world"
    x: int = 0
    y: int = 1
    heading: int = 2

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"frame: kind={self.kind!r} is unknown; expected one of {KINDS}")
        indices = (self.x, self.y, self.heading)
        if any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in indices):
            raise ConfigError(f"frame: x, y, heading = {list(indices)} must be state indices >= 0")
        if len(set(indices)) != 3:
            raise ConfigError(f"frame: x, y, heading = {list(indices)} must be distinct")

    @property
    def is_pose(self) -> bool:
        return self.kind == "pose"

    def check_state_dim(self, state_dim: int) -> None:
        if self.is_pose and max(self.x, self.y, self.heading) >= state_dim:
            raise ConfigError(
                f"frame: pose indices {[self.x, self.y, self.heading]} do not fit a {state_dim}-dim state"
            )

    def to_relative(self, state: Array, anchor: Array) -> Array:
        """``state`` (..., n) in the frame of ``anchor`` (..., n) (broadcast); identity for 'world'."""
        if not self.is_pose:
            return state
        xp = namespace(state)
        c, s = xp.cos(anchor[..., self.heading]), xp.sin(anchor[..., self.heading])
        dx = state[..., self.x] - anchor[..., self.x]
        dy = state[..., self.y] - anchor[..., self.y]
        dpsi = state[..., self.heading] - anchor[..., self.heading]
        dpsi = xp.remainder(dpsi + math.pi, 2.0 * math.pi) - math.pi
        return _replace(state, {self.x: c * dx + s * dy, self.y: c * dy - s * dx, self.heading: dpsi})

    def to_world(self, relative: Array, anchor: Array) -> Array:
        """Inverse of :meth:`to_relative`: a state in the anchor's frame back in world coordinates."""
        if not self.is_pose:
            return relative
        xp = namespace(relative)
        c, s = xp.cos(anchor[..., self.heading]), xp.sin(anchor[..., self.heading])
        ex, ey = relative[..., self.x], relative[..., self.y]
        return _replace(
            relative,
            {
                self.x: anchor[..., self.x] + c * ex - s * ey,
                self.y: anchor[..., self.y] + s * ex + c * ey,
                self.heading: anchor[..., self.heading] + relative[..., self.heading],
            },
        )

    def origin(self, state: Array) -> Array:
        """``state`` in its own frame: the pose zeroed, the other states kept."""
        if not self.is_pose:
            return state
        zero = state[..., self.x] * 0
        return _replace(state, {self.x: zero, self.y: zero, self.heading: zero})

    def to_dict(self) -> dict[str, Any]:
        if not self.is_pose:
            return {"kind": "world"}
        return {"kind": "pose", "x": self.x, "y": self.y, "heading": self.heading}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PoseFrame:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"frame: not JSON ({exc})") from None
        if not isinstance(data, dict) or set(data) - {"kind", "x", "y", "heading"}:
            raise ConfigError(f"frame: expected an object with kind, x, y, heading; got {text!r}")
        return cls(**data)

    def describe(self) -> str:
        if not self.is_pose:
            return "world coordinates"
        return (
            f"the pose frame (states {self.x}, {self.y}, {self.heading} relative to the pose the prediction "
            "starts from)"
        )


WORLD = PoseFrame()


def pose_frame(benchmark: str) -> PoseFrame:
    """The pose frame of a benchmark whose record has a planar position and a heading (bicycle
    ``[p_x, p_y, psi, v]``: states 0, 1, 2); one without (Duffing) has no pose (ConfigError)."""
    from ..plants.benchmark import get_benchmark

    record = get_benchmark(benchmark)
    if len(record.position_states) != 2 or record.heading_state is None:
        raise ConfigError(f"frame 'pose': benchmark {benchmark!r} has no planar pose (position and heading)")
    x, y = record.position_states
    return PoseFrame("pose", x, y, record.heading_state)


def _replace(state: Array, columns: dict[int, Array]) -> Array:
    xp = namespace(state)
    parts = [columns.get(i, state[..., i]) for i in range(state.shape[-1])]
    return np.stack(parts, -1) if xp is np else xp.stack(parts, -1)
