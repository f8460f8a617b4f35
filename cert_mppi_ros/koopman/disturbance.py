r"""Which signal is the disturbance ``w`` of the Koopman model ``z+ = A z + B u + E w`` (paper eq. 6).

``w`` is computed from the extrinsic input ``xi`` (and, for Duffing, the time) by a :class:`DisturbanceMap`:

* **bicycle** (``kind='affine'``): ``w = ((mu - 0.6) / 0.3, wind / 6)``, the friction coefficient's and the
  lateral wind's deviations from nominal (mu = 0.6, no wind), normalized so that the benchmark's ranges
  mu in [0.3, 0.9] and |wind| <= 6 m/s both map to [-1, 1]. ``w = 0`` is the nominal road.
* **duffing** (``kind='harmonic'``): ``w = a_w cos(omega t)`` with omega = 1.2 rad/s, the forcing of
  ``q'' + 0.3 q' + q^3 = u + w`` (m/s^2), sampled at the start of each 20 ms step; ``xi = [a_w]``.

The ISS gain gamma is then the l2 gain from this normalized ``w`` to the lifted state ``z``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.arrays import namespace
from ..core.dynamics import Array
from ..core.errors import ConfigError, ShapeError

KINDS = ("affine", "harmonic")


@dataclass(frozen=True)
class DisturbanceMap:
    """``extrinsic (B, k), time -> w (B, p)``.

    ``affine``: ``w = (xi - offset) / scale`` (p = k). ``harmonic``: ``w = xi[:, index] * cos(omega t)``
    (p = 1).
    """

    kind: str
    extrinsic_dim: int
    names: tuple[str, ...]
    offset: tuple[float, ...] = ()
    scale: tuple[float, ...] = ()
    omega: float = 0.0
    index: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        object.__setattr__(self, "offset", tuple(float(v) for v in self.offset))
        object.__setattr__(self, "scale", tuple(float(v) for v in self.scale))
        if self.kind not in KINDS:
            raise ConfigError(f"disturbance: kind={self.kind!r} is unknown; expected one of {KINDS}")
        if int(self.extrinsic_dim) < 1:
            raise ConfigError(f"disturbance: extrinsic_dim={self.extrinsic_dim!r} must be >= 1")
        if len(self.names) != self.dim:
            raise ConfigError(f"disturbance: {len(self.names)} names for a {self.dim}-dimensional w")
        if self.kind == "affine":
            if len(self.offset) != self.extrinsic_dim or len(self.scale) != self.extrinsic_dim:
                raise ConfigError(
                    f"disturbance: affine map needs offset and scale of length {self.extrinsic_dim}, "
                    f"got {len(self.offset)} and {len(self.scale)}"
                )
            if not all(np.isfinite(s) and s > 0 for s in self.scale):
                raise ConfigError(f"disturbance: scale={list(self.scale)} must be finite and > 0")
        else:
            if not (np.isfinite(self.omega) and self.omega > 0):
                raise ConfigError(f"disturbance: omega={self.omega!r} must be finite and > 0")
            if not 0 <= self.index < self.extrinsic_dim:
                raise ConfigError(f"disturbance: index={self.index} outside [0, {self.extrinsic_dim})")

    @property
    def dim(self) -> int:
        """p, the dimension of w."""
        return self.extrinsic_dim if self.kind == "affine" else 1

    def __call__(self, time: Array | float, extrinsic: Array) -> Array:
        """``w`` (B, p) for extrinsic (B, k) and time: a scalar or (B,) [s] (only 'harmonic' uses it)."""
        if getattr(extrinsic, "ndim", None) != 2 or extrinsic.shape[-1] != self.extrinsic_dim:
            raise ShapeError(
                f"disturbance: extrinsic expected shape (*, {self.extrinsic_dim}), "
                f"got {tuple(getattr(extrinsic, 'shape', ()))}"
            )
        xp = namespace(extrinsic)
        if self.kind == "affine":
            if xp is np:
                return (extrinsic - np.asarray(self.offset)) / np.asarray(self.scale)
            off = xp.as_tensor(self.offset, dtype=extrinsic.dtype, device=extrinsic.device)
            sc = xp.as_tensor(self.scale, dtype=extrinsic.dtype, device=extrinsic.device)
            return (extrinsic - off) / sc
        amp = extrinsic[:, self.index : self.index + 1]
        if hasattr(time, "shape") and getattr(time, "ndim", 0) > 0:
            return amp * xp.cos(self.omega * time).reshape(-1, 1)
        if xp is not np and isinstance(time, xp.Tensor):  # a 0-d tensor: stay in the graph (traceable)
            return amp * xp.cos(self.omega * time.to(amp.dtype))
        return amp * float(np.cos(self.omega * float(time)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "extrinsic_dim": self.extrinsic_dim,
            "names": list(self.names),
            "offset": list(self.offset),
            "scale": list(self.scale),
            "omega": self.omega,
            "index": self.index,
            "description": self.describe(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DisturbanceMap:
        try:
            return cls(
                kind=data["kind"],
                extrinsic_dim=int(data["extrinsic_dim"]),
                names=tuple(data["names"]),
                offset=tuple(data.get("offset", ())),
                scale=tuple(data.get("scale", ())),
                omega=float(data.get("omega", 0.0)),
                index=int(data.get("index", 0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"disturbance: malformed map ({type(exc).__name__}: {exc})") from None

    def describe(self) -> str:
        if self.kind == "affine":
            parts = [
                f"({n} - {o:g}) / {s:g}" for n, o, s in zip(self.names, self.offset, self.scale, strict=True)
            ]
            return "w = [" + ", ".join(parts) + "]"
        return f"w = xi[{self.index}] * cos({self.omega:g} t)"


def default_disturbance(benchmark: str) -> DisturbanceMap:
    """The documented w of each benchmark (see the module docstring)."""
    from ..plants import Duffing, make_plant
    from ..plants.bicycle import FRICTION_RANGE, WIND_LIMIT

    plant = make_plant(benchmark)
    if isinstance(plant, Duffing):
        return DisturbanceMap(
            kind="harmonic", extrinsic_dim=1, names=("a_w*cos(omega*t)",), omega=plant.params.omega, index=0
        )
    mid = 0.5 * (FRICTION_RANGE[0] + FRICTION_RANGE[1])
    half = 0.5 * (FRICTION_RANGE[1] - FRICTION_RANGE[0])
    return DisturbanceMap(
        kind="affine",
        extrinsic_dim=2,
        names=("mu", "wind"),
        offset=(mid, 0.0),
        scale=(half, WIND_LIMIT),
    )
