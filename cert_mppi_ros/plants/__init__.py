"""The two benchmark plants, written once for numpy and torch (simulator, datasets, MPPI nominal model)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

from ..core.errors import ConfigError
from .benchmark import BENCHMARKS, REGISTRY, Benchmark, get_benchmark
from .bicycle import BicycleParams, KinematicBicycle
from .duffing import Duffing, DuffingParams

# the nominal extrinsic input xi of each benchmark (Benchmark.nominal_extrinsic): the residual models'
# nominal plant, and the nodes' xi when none is published
NOMINAL_EXTRINSIC: dict[str, tuple[float, ...]] = {name: b.nominal_extrinsic for name, b in REGISTRY.items()}

Plant = KinematicBicycle | Duffing
PARAMETER_TYPES: dict[str, type] = {name: b.parameter_type for name, b in REGISTRY.items()}


def make_plant(benchmark: str, parameters: Mapping[str, float] | None = None) -> Plant:
    """The plant of ``benchmark`` ('bicycle' or 'duffing') with its default parameters, or with
    ``parameters`` (field names of :class:`BicycleParams` / :class:`DuffingParams`; the fields not given
    keep their defaults): a vehicle's own wheelbase and limits are parameters, not code.

    Raises :class:`ConfigError` naming an unknown benchmark, an unknown field, or a bad value.
    """
    record = get_benchmark(benchmark)
    kind = record.parameter_type
    fields = [f.name for f in dataclasses.fields(kind)]
    values = dict(parameters or {})
    for name, value in values.items():
        if name not in fields:
            raise ConfigError(f"{benchmark} parameter {name!r} is unknown; expected one of {fields}")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{benchmark} parameter {name}={value!r} must be a finite number")
    params = kind(**{k: float(v) for k, v in values.items()})
    return record.plant_type(params)


def plant_parameters(plant: Plant) -> dict[str, float]:
    """All parameters of ``plant`` as ``{field: value}`` (what artifacts and manifests record)."""
    return {k: float(v) for k, v in dataclasses.asdict(plant.params).items()}


def parameter_mismatch(recorded: Mapping[str, float] | None, plant: Plant) -> dict[str, tuple[float, float]]:
    """``{field: (recorded, plant's)}`` for every parameter in which ``recorded`` (a model's record; None
    or missing fields: the defaults, which every model made before the record existed was trained with)
    differs from ``plant``'s by more than 1e-9 relative. Empty when they match."""
    expected = plant_parameters(make_plant(plant.name, recorded))
    own = plant_parameters(plant)
    return {
        name: (value, own[name])
        for name, value in expected.items()
        if abs(value - own[name]) > 1e-9 * max(1.0, abs(value), abs(own[name]))
    }


__all__ = [
    "BENCHMARKS",
    "NOMINAL_EXTRINSIC",
    "PARAMETER_TYPES",
    "REGISTRY",
    "Benchmark",
    "BicycleParams",
    "Duffing",
    "DuffingParams",
    "KinematicBicycle",
    "Plant",
    "get_benchmark",
    "make_plant",
    "parameter_mismatch",
    "plant_parameters",
]
