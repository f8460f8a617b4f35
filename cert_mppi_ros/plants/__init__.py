"""The two benchmark plants, written once for numpy and torch (simulator, datasets, MPPI nominal model)."""

from __future__ import annotations

from ..core.errors import ConfigError
from .bicycle import BicycleParams, KinematicBicycle
from .duffing import Duffing, DuffingParams

BENCHMARKS = ("bicycle", "duffing")

# the nominal extrinsic input xi of each benchmark: bicycle a dry, calm road (mu, wind [m/s]); Duffing no
# forcing (a_w). The residual models' nominal plant, and the nodes' xi when none is published.
NOMINAL_EXTRINSIC: dict[str, tuple[float, ...]] = {"bicycle": (0.9, 0.0), "duffing": (0.0,)}

Plant = KinematicBicycle | Duffing


def make_plant(benchmark: str) -> Plant:
    """Return the default plant of ``benchmark`` ('bicycle' or 'duffing')."""
    if benchmark == "bicycle":
        return KinematicBicycle()
    if benchmark == "duffing":
        return Duffing()
    raise ConfigError(f"benchmark={benchmark!r} is unknown; expected one of {BENCHMARKS}")


__all__ = [
    "BENCHMARKS",
    "NOMINAL_EXTRINSIC",
    "BicycleParams",
    "Duffing",
    "DuffingParams",
    "KinematicBicycle",
    "Plant",
    "make_plant",
]
