"""Datasets from recorded bags: a vehicle's own odometry and commands, on the models' time grid.

``bag_dataset(bags, BagConversion(odom=..., cmd=...), out)`` reads rosbag2 MCAP recordings (this
project's or anyone's: messages are decoded with the bag's own schemas) and writes the dataset format of
:mod:`cert_mppi_ros.data.dataset` (shards + manifest), the manifest naming the source bags with their
sha256. No ROS is needed.

Alignment (all times are the messages' ``header.stamp``, integer nanoseconds):

* **States** (``nav_msgs/Odometry`` on ``odom``, layout of :mod:`cert_mppi_ros.core.messages`) are
  sorted by stamp (a repeated stamp keeps the first), the heading unwrapped, and interpolated linearly onto
  the grid ``t_k = t_0 + k dt`` of each segment (``dt`` = the models' 0.02 s). Exact where a sample lies on
  the grid (this project's lockstep bags reproduce their states bit for bit).
* **Commands** (``geometry_msgs/Vector3Stamped`` on ``cmd``: x = steering [rad], y = acceleration
  [m/s^2]) are held from their stamp to the next (zero-order hold, as a vehicle applies them) and clipped
  to the plant's (the vehicle's) limits: ``u_k`` is the newest command stamped at or before ``t_k -
  command_delay`` (default 0: at or before ``t_k``), applied over ``[t_k, t_k+1)``.
* **xi** (``extrinsic``, Vector3Stamped, optional) is held the same way; without a topic it is the
  constant ``extrinsic_default`` (default: the benchmark's nominal xi) and the manifest says so.

Segments are cut where the odometry has a gap longer than ``max_gap``, where a message is non-finite, and
where the held command (or xi) is older than ``command_timeout`` (or there is none yet); each segment is
split into consecutive windows of ``window`` seconds (``window / dt`` steps), and what is left over at its
end, or a segment shorter than one window, is dropped (counted in the manifest).
"""

from __future__ import annotations

import itertools
import math
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import ConfigError, DatasetError, NonFiniteError
from ..core.files import sha256_file
from ..core.messages import array_from_vector, stamp_to_ns, state_from_odometry
from ..plants import BENCHMARKS, NOMINAL_EXTRINSIC, get_benchmark, make_plant, plant_parameters
from ..plants.scenario import DT
from .bag import BagError, _mcap_file, bag_info, deserialize, read_bag
from .dataset import FORMAT, publish

ODOMETRY = "nav_msgs/msg/Odometry"
VECTOR = "geometry_msgs/msg/Vector3Stamped"
CONVERTER_VERSION = 1


@dataclass(frozen=True)
class BagConversion:
    """How to turn bags into a dataset (see the module docstring).

    odom, cmd : topic names (nav_msgs/Odometry, geometry_msgs/Vector3Stamped).
    extrinsic : xi topic (Vector3Stamped) or None for the constant ``extrinsic_default``.
    window : trajectory length in the dataset [s]; a whole number (>= 1) of ``dt``.
    max_gap : an odometry gap longer than this cuts the segment [s].
    command_timeout : a held command (or xi) older than this at a grid point cuts the segment [s].
    command_delay : the vehicle's actuation delay [s]: a command acts from ``stamp + command_delay`` on
        (``u_k`` = the newest command stamped at or before ``t_k - command_delay``), so that the model
        learns the dynamics of the input as it reaches the vehicle; deploy the model with the controller's
        ``actuation_delay`` set to the same value (it plans from the state its command meets).
    plant_parameters : the vehicle's own parameters (fields of :class:`~cert_mppi_ros.plants.BicycleParams`:
        wheelbase, steer_limit, accel_min, accel_max, ...; the others keep their defaults). Commands are
        clipped to these limits, and the manifest records all of them for the models trained on it.
    """

    odom: str
    cmd: str
    extrinsic: str | None = None
    benchmark: str = "bicycle"
    window: float = 2.0
    dt: float = DT
    max_gap: float = 0.1
    command_timeout: float = 0.5
    extrinsic_default: tuple[float, ...] | None = None
    shard_size: int = 250
    plant_parameters: dict[str, float] = field(default_factory=dict)
    command_delay: float = 0.0
    steps: int = field(init=False)

    def __post_init__(self) -> None:
        if self.benchmark not in BENCHMARKS:
            raise ConfigError(f"benchmark={self.benchmark!r} is unknown; expected one of {BENCHMARKS}")
        for name in ("odom", "cmd"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.startswith("/"):
                raise ConfigError(f"{name}={value!r} must be an absolute topic name such as /vehicle/{name}")
        if self.extrinsic is not None and not str(self.extrinsic).startswith("/"):
            raise ConfigError(f"extrinsic={self.extrinsic!r} must be an absolute topic name or None")
        for name in ("window", "dt", "max_gap", "command_timeout"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}={value!r} must be a finite number > 0 [s]")
        steps = round(self.window / self.dt)
        if steps < 1 or abs(steps * self.dt - self.window) > 1e-9:
            raise ConfigError(f"window={self.window!r} s must be a whole number (>= 1) of dt={self.dt!r} s")
        delay = self.command_delay
        if not (
            isinstance(delay, int | float) and math.isfinite(delay) and 0.0 <= delay < self.command_timeout
        ):
            raise ConfigError(
                f"command_delay={delay!r} must be a finite number in [0, command_timeout="
                f"{self.command_timeout!r}) [s]"
            )
        if self.max_gap < self.dt:
            raise ConfigError(f"max_gap={self.max_gap!r} s must be at least one step dt={self.dt!r} s")
        if isinstance(self.shard_size, bool) or not isinstance(self.shard_size, int) or self.shard_size < 1:
            raise ConfigError(f"shard_size={self.shard_size!r} must be an integer >= 1")
        plant = make_plant(self.benchmark, self.plant_parameters)  # raises naming a bad field
        object.__setattr__(self, "plant_parameters", plant_parameters(plant))
        default = (
            NOMINAL_EXTRINSIC[self.benchmark] if self.extrinsic_default is None else self.extrinsic_default
        )
        xi = np.asarray(default, dtype=float).reshape(-1)
        if xi.shape != (plant.extrinsic_dim,) or not np.isfinite(xi).all():
            raise ConfigError(
                f"extrinsic_default={list(default)} must be {plant.extrinsic_dim} finite numbers "
                f"({', '.join(plant.extrinsic_names)})"
            )
        object.__setattr__(self, "extrinsic_default", tuple(float(v) for v in xi))
        object.__setattr__(self, "steps", int(steps))


@dataclass
class _Series:
    """Stamped samples of one topic: times (N,) int64 ns sorted, values (N, d), and bad stamps."""

    times: np.ndarray
    values: np.ndarray
    bad: np.ndarray  # stamps of non-finite messages (they cut segments)


def _series(bag: Path, topic: str, kind: str, dim: int, benchmark: str) -> _Series:
    times, values, bad = [], [], []
    layout = get_benchmark(benchmark).odometry
    for message in read_bag(bag, [topic]):
        msg = deserialize(message.data, message.msgtype)
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            value = state_from_odometry(msg, layout) if kind == "odom" else array_from_vector(msg, dim)
        except NonFiniteError:
            bad.append(stamp)
            continue
        times.append(stamp)
        values.append(value)
    order = np.argsort(np.asarray(times, dtype=np.int64), kind="stable")
    t = np.asarray(times, dtype=np.int64)[order]
    v = np.asarray(values, dtype=float).reshape(len(times), dim)[order]
    keep = np.ones(len(t), bool)
    keep[1:] = t[1:] != t[:-1]  # a repeated stamp keeps the first
    return _Series(t[keep], v[keep], np.asarray(sorted(bad), dtype=np.int64))


def _check_topics(bag: Path, config: BagConversion) -> None:
    info = bag_info(bag)
    types = {t.name: t.msgtype for t in info.topics}
    wanted = {config.odom: ODOMETRY, config.cmd: VECTOR}
    if config.extrinsic is not None:
        wanted[config.extrinsic] = VECTOR
    for topic, msgtype in wanted.items():
        if topic not in types:
            raise DatasetError(f"{bag}: no topic {topic} (the bag has {', '.join(sorted(types)) or 'none'})")
        if types[topic].replace("/msg/", "/") != msgtype.replace("/msg/", "/"):
            raise DatasetError(f"{bag}: topic {topic} is {types[topic]}, expected {msgtype}")


def _held(series: _Series, grid: np.ndarray, timeout_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold of ``series`` at ``grid`` (K,): values (K, d) and a mask of grid points whose
    newest sample is at most ``timeout_ns`` old (and not preceded by a newer non-finite message)."""
    index = np.searchsorted(series.times, grid, side="right") - 1
    ok = index >= 0
    safe = np.clip(index, 0, None)
    held_at = series.times[safe] if len(series.times) else np.zeros_like(grid)
    ok &= (grid - held_at) <= timeout_ns
    if len(series.bad):
        newest_bad = np.searchsorted(series.bad, grid, side="right") - 1
        bad_at = np.where(newest_bad >= 0, series.bad[np.clip(newest_bad, 0, None)], np.iinfo(np.int64).min)
        ok &= bad_at < held_at  # a non-finite message since the held one: no valid command
    values = series.values[safe] if len(series.values) else np.zeros((len(grid), series.values.shape[1]))
    return values, ok


def convert_bag(bag: str | Path, config: BagConversion) -> tuple[dict[str, np.ndarray], dict]:
    """One bag's windows: ``{"states": (S, H+1, n), "controls": (S, H, m), "extrinsic": (S, H, k)}``
    (float64) and a summary (seconds of odometry, seconds used, segments, windows, dropped seconds, and
    ``window_start_ns``: the stamp each window starts at)."""
    bag = Path(bag)
    _check_topics(bag, config)
    plant = make_plant(config.benchmark, config.plant_parameters)
    odom = _series(bag, config.odom, "odom", plant.state_dim, config.benchmark)
    cmd = _series(bag, config.cmd, "vector", plant.control_dim, config.benchmark)
    delay_ns = round(config.command_delay * 1e9)  # a command acts from stamp + command_delay on
    cmd = _Series(cmd.times + delay_ns, cmd.values, cmd.bad + delay_ns)
    xi = (
        _series(bag, config.extrinsic, "vector", plant.extrinsic_dim, config.benchmark)
        if config.extrinsic is not None
        else None
    )
    if len(odom.times) < 2:
        raise DatasetError(f"{bag}: {len(odom.times)} finite message(s) on {config.odom}; need a trajectory")
    for angle in get_benchmark(config.benchmark).angle_states:  # the heading, continuous
        odom.values[:, angle] = np.unwrap(odom.values[:, angle])
    dt_ns = round(config.dt * 1e9)
    gap_ns = round(config.max_gap * 1e9)
    timeout_ns = round(config.command_timeout * 1e9)
    # segments of the odometry: no gap above max_gap, no non-finite message inside
    cuts = np.flatnonzero(np.diff(odom.times) > gap_ns) + 1
    if len(odom.bad):
        inside = np.searchsorted(odom.times, odom.bad)
        cuts = np.union1d(cuts, inside[(inside > 0) & (inside < len(odom.times))])
    parts: dict[str, list[np.ndarray]] = {"states": [], "controls": [], "extrinsic": []}
    window_starts: list[int] = []
    used_s, segments = 0.0, 0
    bounds = [0, *cuts.tolist(), len(odom.times)]
    for a, b in itertools.pairwise(bounds):
        t0, t1 = int(odom.times[a]), int(odom.times[b - 1])
        count = (t1 - t0) // dt_ns + 1
        if count < config.steps + 1:
            continue
        segments += 1
        grid = t0 + dt_ns * np.arange(count, dtype=np.int64)
        rel_t = (odom.times[a:b] - t0).astype(float)
        rel_g = (grid - t0).astype(float)
        states = np.stack([np.interp(rel_g, rel_t, odom.values[a:b, i]) for i in range(plant.state_dim)], -1)
        controls, ok = _held(cmd, grid, timeout_ns)
        controls = plant.clip_control(controls)
        if xi is not None:
            extrinsic, ok_xi = _held(xi, grid, timeout_ns)
            ok &= ok_xi
        else:
            extrinsic = np.broadcast_to(np.asarray(config.extrinsic_default), (count, plant.extrinsic_dim))
        starts = _window_starts(ok, config.steps)
        for start in starts:
            end = start + config.steps
            parts["states"].append(states[start : end + 1])
            parts["controls"].append(controls[start:end])
            parts["extrinsic"].append(np.asarray(extrinsic[start:end]))
            window_starts.append(int(grid[start]))
        used_s += len(starts) * config.window
    odom_s = (int(odom.times[-1]) - int(odom.times[0])) * 1e-9
    summary = {
        "bag": str(bag),
        "odometry_s": odom_s,
        "used_s": used_s,
        "dropped_s": max(0.0, odom_s - used_s),
        "segments": segments,
        "windows": len(parts["states"]),
        "non_finite_messages": int(len(odom.bad) + len(cmd.bad) + (len(xi.bad) if xi is not None else 0)),
        "window_start_ns": window_starts,  # the stamp each trajectory starts at, in dataset order
    }
    arrays = {key: np.stack(value) if value else np.zeros((0, 0, 0)) for key, value in parts.items()}
    return arrays, summary


def _window_starts(control_ok: np.ndarray, steps: int) -> list[int]:
    """Starts of back-to-back windows ``[s, s + steps]`` of a segment's grid whose first ``steps`` points
    have a valid held command (the last state needs only the odometry, which every point has)."""
    n, k, starts = len(control_ok), 0, []
    while k + steps < n:
        if control_ok[k : k + steps].all():
            starts.append(k)
            k += steps
        else:
            k += int(np.argmin(control_ok[k : k + steps])) + 1  # past the first invalid point
    return starts


def bag_dataset(
    bags: list[str | Path], config: BagConversion, out_dir: str | Path, overwrite: bool = False
) -> Path:
    """Convert ``bags`` with ``config`` into the dataset directory ``out_dir`` (shards + manifest, written
    to a sibling ``.partial`` directory and renamed into place). Raises :class:`DatasetError` naming the
    bag for a missing topic, a wrong type, or bags with less than one window of usable data."""
    out_dir = Path(out_dir)
    if not bags:
        raise DatasetError("no bags given")
    if out_dir.exists() and not overwrite:
        raise DatasetError(
            f"out_dir {str(out_dir)!r} already exists (pass overwrite=True / --force to replace it)"
        )
    plant = make_plant(config.benchmark, config.plant_parameters)
    arrays: dict[str, list[np.ndarray]] = {"states": [], "controls": [], "extrinsic": []}
    sources = []
    for bag in bags:
        try:
            converted, summary = convert_bag(bag, config)
        except BagError as exc:
            raise DatasetError(f"{bag}: {exc}") from None
        if summary["windows"]:
            for key in arrays:
                arrays[key].append(converted[key])
        sources.append({**summary, "sha256": sha256_file(_mcap_file(bag))})
    total = sum(s["windows"] for s in sources)
    if total == 0:
        seconds = sum(s["odometry_s"] for s in sources)
        raise DatasetError(
            f"{', '.join(str(b) for b in bags)}: no usable window of {config.window:g} s in {seconds:.1f} s of "
            f"{config.odom} (segments cut at gaps > {config.max_gap:g} s and commands older than "
            f"{config.command_timeout:g} s)"
        )
    states = np.concatenate(arrays["states"]).astype(np.float32)
    controls = np.concatenate(arrays["controls"]).astype(np.float32)
    extrinsic = np.concatenate(arrays["extrinsic"]).astype(np.float32)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    partial = out_dir.parent / f".{out_dir.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    try:
        shards = []
        for index, start in enumerate(range(0, total, config.shard_size)):
            stop = min(total, start + config.shard_size)
            file = partial / f"shard_{index:05d}.npz"
            np.savez(
                file,
                states=states[start:stop],
                controls=controls[start:stop],
                extrinsic=extrinsic[start:stop],
            )
            shards.append({"file": file.name, "trajectories": stop - start, "sha256": sha256_file(file)})
        spec = {
            "source": "bags",
            "benchmark": config.benchmark,
            "trajectories": total,
            "duration": config.window,
            "dt": config.dt,
            "shard_size": config.shard_size,
            "conversion": {k: v for k, v in asdict(config).items() if k != "steps"},
        }
        manifest = {
            "format": FORMAT,
            "generator_version": f"from_bag/{CONVERTER_VERSION}",
            "spec": spec,
            "benchmark": config.benchmark,
            "trajectories": total,
            "steps": config.steps,
            "dt": config.dt,
            "seed": None,
            "state_names": list(plant.state_names),
            "control_names": list(plant.control_names),
            "extrinsic_names": list(plant.extrinsic_names),
            "plant_parameters": plant_parameters(plant),  # the vehicle the data came from
            "extrinsic": config.extrinsic or f"constant {list(config.extrinsic_default or ())} (no topic)",
            "source_bags": sources,
            "shapes": {
                "states": list(states.shape),
                "controls": list(controls.shape),
                "extrinsic": list(extrinsic.shape),
            },
        }
        publish(partial, out_dir, manifest, shards)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return out_dir
