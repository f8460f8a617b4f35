"""Trajectory datasets on disk: seeded generation in shards, a manifest with content hashes, and a
streaming reader.

Layout of a dataset directory::

    manifest.json          written last; its presence marks the dataset complete
    shard_00000.npz        states (S, T+1, n), controls (S, T, m), extrinsic (S, T, k), float32
    shard_00001.npz        ...

Generation happens in a sibling ``.<name>.partial`` directory that is renamed into place only after every
shard and the manifest are written, so an interrupted run never leaves a dataset that looks complete.
Shard ``i`` draws from ``numpy.random.default_rng([seed, i])``: the same seed gives bit-identical shards.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from ..core.arrays import check_positive
from ..core.errors import ConfigError, DatasetError
from ..core.files import sha256_file
from ..plants import BENCHMARKS, Plant, get_benchmark, make_plant, plant_parameters
from ..plants.bicycle import FRICTION_RANGE, WIND_LIMIT
from ..plants.duffing import AMPLITUDE_RANGE
from ..plants.excitation import piecewise_constant
from ..plants.scenario import DT

FORMAT = "cert_mppi_ros.dataset"
GENERATOR_VERSION = 1
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class DatasetSpec:
    """What to generate. Ranges bound the randomized extrinsic schedules (checked against the plant's).

    ``mu_range`` and ``wind_max`` apply to the bicycle, ``amplitude_range`` (a_w) to Duffing;
    ``switch_interval`` is the mean time between steps of those piecewise-constant schedules [s].
    """

    benchmark: str
    trajectories: int
    duration: float
    seed: int = 0
    dt: float = DT
    shard_size: int = 250
    mu_range: tuple[float, float] = FRICTION_RANGE
    wind_max: float = WIND_LIMIT
    amplitude_range: tuple[float, float] = AMPLITUDE_RANGE
    switch_interval: float = 8.0

    def __post_init__(self) -> None:
        if self.benchmark not in BENCHMARKS:
            raise ConfigError(f"benchmark={self.benchmark!r} is unknown; expected one of {BENCHMARKS}")
        for name in ("trajectories", "shard_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
                raise ConfigError(f"{name}={value!r} must be an integer > 0")
        check_positive("duration", self.duration)
        check_positive("dt", self.dt)
        check_positive("switch_interval", self.switch_interval)
        if round(self.duration / self.dt) < 1:
            raise ConfigError(f"duration={self.duration!r} is shorter than one step dt={self.dt!r}")
        lo, hi = (float(v) for v in self.mu_range)
        if not (FRICTION_RANGE[0] <= lo <= hi <= FRICTION_RANGE[1]):
            raise ConfigError(f"mu_range=({lo}, {hi}) must lie inside the friction range {FRICTION_RANGE}")
        if not (0.0 <= self.wind_max <= WIND_LIMIT):
            raise ConfigError(f"wind_max={self.wind_max!r} must be in [0, {WIND_LIMIT}] m/s")
        lo, hi = (float(v) for v in self.amplitude_range)
        if not (AMPLITUDE_RANGE[0] <= lo <= hi <= AMPLITUDE_RANGE[1]):
            raise ConfigError(f"amplitude_range=({lo}, {hi}) must lie inside {AMPLITUDE_RANGE}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ConfigError(f"seed={self.seed!r} must be an integer >= 0")

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))


class Shard(NamedTuple):
    """One shard: states (S, T+1, n), controls (S, T, m), extrinsic (S, T, k)."""

    states: np.ndarray
    controls: np.ndarray
    extrinsic: np.ndarray


def _extrinsic_schedules(spec: DatasetSpec, rng: np.random.Generator, batch: int) -> np.ndarray:
    hold = spec.switch_interval / spec.dt
    low, high = get_benchmark(spec.benchmark).extrinsic_box(asdict(spec))
    return piecewise_constant(rng, batch, spec.steps, hold, low, high)


def _generate_shard(spec: DatasetSpec, plant: Plant, index: int, size: int) -> Shard:
    """Simulate ``size`` trajectories of shard ``index`` with exciting inputs (vectorized over the shard)."""
    rng = np.random.default_rng([spec.seed, index])
    dt = spec.dt
    extrinsic = _extrinsic_schedules(spec, rng, size)
    excite = get_benchmark(spec.benchmark).require("excitation")
    states, controls = excite(plant, rng, extrinsic, dt)
    if not np.isfinite(states).all():
        raise DatasetError(f"shard {index}: simulation produced non-finite states (seed {spec.seed})")
    return Shard(states.astype(np.float32), controls.astype(np.float32), extrinsic.astype(np.float32))


def _shard_sizes(spec: DatasetSpec) -> list[int]:
    return [
        min(spec.shard_size, spec.trajectories - start)
        for start in range(0, spec.trajectories, spec.shard_size)
    ]


def simulate_trajectories(spec: DatasetSpec) -> Shard:
    """All of ``spec``'s trajectories in memory: the same numbers ``generate_dataset(spec, ...)`` writes
    (shard by shard, each from its own seeded generator), concatenated. For held-out sets small enough to
    keep in memory (500 x 15 s of Duffing is 6 MB)."""
    plant = make_plant(spec.benchmark)
    shards = [_generate_shard(spec, plant, index, size) for index, size in enumerate(_shard_sizes(spec))]
    return Shard(*(np.concatenate(parts) for parts in zip(*shards, strict=True)))


def generate_dataset(
    spec: DatasetSpec, out_dir: str | Path, overwrite: bool = False, progress: bool = True
) -> Path:
    """Generate the dataset described by ``spec`` into ``out_dir`` shard by shard (bounded memory).

    Returns the dataset directory. Raises :class:`DatasetError` if ``out_dir`` exists and ``overwrite`` is
    false; nothing is left at ``out_dir`` if generation fails.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise DatasetError(
            f"out_dir {str(out_dir)!r} already exists (pass overwrite=True / --force to replace it)"
        )
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    partial = out_dir.parent / f".{out_dir.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    plant = make_plant(spec.benchmark)
    sizes = _shard_sizes(spec)
    shards = []
    try:
        for index, size in enumerate(
            tqdm(sizes, desc=f"dataset {spec.benchmark}", unit="shard", disable=not progress)
        ):
            shard = _generate_shard(spec, plant, index, size)
            file = partial / f"shard_{index:05d}.npz"
            np.savez(file, **shard._asdict())
            shards.append({"file": file.name, "trajectories": size, "sha256": sha256_file(file)})
        manifest = {
            "format": FORMAT,
            "generator_version": GENERATOR_VERSION,
            "spec": asdict(spec),
            "benchmark": spec.benchmark,
            "trajectories": spec.trajectories,
            "steps": spec.steps,
            "dt": spec.dt,
            "seed": spec.seed,
            "state_names": list(plant.state_names),
            "control_names": list(plant.control_names),
            "extrinsic_names": list(plant.extrinsic_names),
            "shapes": {
                "states": [spec.trajectories, spec.steps + 1, plant.state_dim],
                "controls": [spec.trajectories, spec.steps, plant.control_dim],
                "extrinsic": [spec.trajectories, spec.steps, plant.extrinsic_dim],
            },
        }
        publish(partial, out_dir, manifest, shards)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return out_dir


def publish(partial: Path, out_dir: Path, manifest: dict, shards: list[dict]) -> None:
    """Finish a dataset written into ``partial``: add its shards and content hash to ``manifest``, write
    it last (its presence marks the dataset complete) and rename ``partial`` into place at ``out_dir``."""
    manifest = {
        **manifest,
        "dtype": "float32",
        "shards": shards,
        "content_hash": hashlib.sha256("".join(s["sha256"] for s in shards).encode()).hexdigest(),
    }
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(partial, out_dir)


class Dataset:
    """Read-only view of a dataset directory; shards are loaded one at a time.

    ``Dataset(path)`` validates the manifest; :meth:`shards` verifies each shard's sha256 as it loads it.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        manifest_file = self.path / MANIFEST
        if not manifest_file.is_file():
            raise DatasetError(f"{str(self.path)!r} is not a complete dataset: {MANIFEST} is missing")
        raw = manifest_file.read_bytes()
        try:
            manifest = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{manifest_file}: invalid JSON ({exc})") from None
        if manifest.get("format") != FORMAT:
            raise DatasetError(f"{manifest_file}: format={manifest.get('format')!r}, expected {FORMAT!r}")
        self.manifest: dict = manifest
        self.manifest_hash = hashlib.sha256(raw).hexdigest()
        self.benchmark: str = manifest["benchmark"]
        self.dt: float = float(manifest["dt"])
        self.steps: int = int(manifest["steps"])
        self.trajectories: int = int(manifest["trajectories"])

    @property
    def content_hash(self) -> str:
        return self.manifest["content_hash"]

    @property
    def plant_parameters(self) -> dict[str, float] | None:
        """The parameters of the plant the data came from (a bag dataset: the vehicle's, as given at the
        conversion); None for a simulated dataset (the benchmark's default plant)."""
        return self.manifest.get("plant_parameters")

    def shards(self, verify: bool = True) -> Iterator[Shard]:
        """Yield each :class:`Shard` in order (float32 arrays), checking its hash and shapes."""
        for entry in self.manifest["shards"]:
            file = self.path / entry["file"]
            if not file.is_file():
                raise DatasetError(f"{self.path}: shard {entry['file']} is missing")
            if verify and sha256_file(file) != entry["sha256"]:
                raise DatasetError(f"{file}: sha256 does not match the manifest (corrupt or modified)")
            with np.load(file, allow_pickle=False) as data:
                shard = Shard(data["states"], data["controls"], data["extrinsic"])
            n = entry["trajectories"]
            expected = (n, self.steps + 1, self.manifest["shapes"]["states"][2])
            if shard.states.shape != expected:
                raise DatasetError(f"{file}: states shape {shard.states.shape}, manifest says {expected}")
            yield shard

    def load(self, max_trajectories: int | None = None) -> Shard:
        """Concatenate shards into memory (for small sets), optionally only the first ``max_trajectories``."""
        parts: list[Shard] = []
        count = 0
        for shard in self.shards():
            parts.append(shard)
            count += len(shard.states)
            if max_trajectories is not None and count >= max_trajectories:
                break
        out = Shard(*(np.concatenate(arrays) for arrays in zip(*parts, strict=True)))
        if max_trajectories is not None:
            out = Shard(*(a[:max_trajectories] for a in out))
        return out

    def times(self) -> np.ndarray:
        """Sample times (T+1,) [s]; every trajectory starts at t = 0."""
        return np.arange(self.steps + 1) * self.dt


def dataset_command(manifest: dict, out: str) -> list[str]:
    """The ``cert-mppi dataset`` command (argv) that regenerates a dataset bit for bit from its ``manifest``
    into ``out``: every option of its spec (ranges included), or, for one converted from bags, the
    ``--from-bag`` conversion of the bags it names. The one provenance function of every artifact (neural
    and Koopman models record it)."""
    spec = manifest["spec"]
    if spec.get("source") == "bags":
        conversion = spec["conversion"]
        argv = ["cert-mppi", "dataset", "--from-bag", *(s["bag"] for s in manifest["source_bags"])]
        argv += ["--odom", conversion["odom"], "--cmd", conversion["cmd"]]
        if conversion.get("extrinsic"):
            argv += ["--extrinsic", conversion["extrinsic"]]
        argv += ["--benchmark", spec["benchmark"], "--window", f"{conversion['window']:g}"]
        argv += [
            "--max-gap",
            f"{conversion['max_gap']:g}",
            "--command-timeout",
            f"{conversion['command_timeout']:g}",
        ]
        if conversion.get("command_delay"):
            argv += ["--command-delay", f"{conversion['command_delay']:g}"]
        defaults = plant_parameters(make_plant(spec["benchmark"]))
        for name, value in (manifest.get("plant_parameters") or {}).items():
            if defaults.get(name) != value:
                argv += ["--vehicle", f"{name}={value:g}"]
        return [*argv, "--out", out]
    argv = [
        "cert-mppi",
        "dataset",
        "--benchmark",
        spec["benchmark"],
        "--trajectories",
        str(spec["trajectories"]),
    ]
    argv += [
        "--duration",
        f"{spec['duration']:g}",
        "--seed",
        str(spec["seed"]),
        "--shard-size",
        str(spec["shard_size"]),
    ]
    for entry in get_benchmark(spec["benchmark"]).dataset_ranges:
        value = spec[entry.name]
        argv += [entry.option, *(f"{v:g}" for v in ([value] if entry.symmetric else value))]
    return [*argv, "--out", out]
