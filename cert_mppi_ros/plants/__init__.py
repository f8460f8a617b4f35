"""The two benchmark plants, written once for numpy and torch (simulator, datasets, MPPI nominal model)."""

from __future__ import annotations

from ..core.errors import ConfigError
from .bicycle import BicycleParams, KinematicBicycle
from .duffing import Duffing, DuffingParams

BENCHMARKS = ("bicycle", "duffing")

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
    "BicycleParams",
    "Duffing",
    "DuffingParams",
    "KinematicBicycle",
    "Plant",
    "make_plant",
]
