"""Resumable, parallel execution of episode sweeps.

An episode is a pure function of its :class:`EpisodeTask` (configuration + seed) returning a flat dict of
results, so a sweep runs unchanged on a local process pool (``backend="process"``, the default) or on a Ray
cluster (``backend="ray"``, the optional dependency ``ray``: a local cluster of ``workers`` CPUs, or the
one ``RAY_ADDRESS`` names). Both give the same rows for the same tasks. Results append to a CSV as they
finish; re-running a sweep skips the tasks whose key is already in the CSV.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..core.errors import ConfigError

BACKENDS = ("process", "ray")


@dataclass(frozen=True)
class EpisodeTask:
    """One unit of work: ``experiment`` and ``method`` names, a ``seed`` and free-form JSON ``params``."""

    experiment: str
    method: str
    seed: int
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return json.dumps([self.experiment, self.method, self.seed, self.params], sort_keys=True)


def _read_done(csv_file: Path) -> tuple[set[str], list[dict[str, str]]]:
    if not csv_file.is_file():
        return set(), []
    with open(csv_file, newline="") as handle:
        rows = [row for row in csv.DictReader(handle) if row.get("key")]
    return {row["key"] for row in rows}, rows


def run_sweep(
    tasks: Iterable[EpisodeTask],
    episode_fn: Callable[[EpisodeTask], dict[str, Any]],
    csv_file: str | Path,
    workers: int | None = None,
    desc: str = "episodes",
    backend: str = "process",
) -> list[dict[str, str]]:
    """Run every task not yet in ``csv_file`` with ``episode_fn`` (a picklable top-level function), in
    ``workers`` processes (default: the CPU count; 1 runs in-process) of ``backend`` (:data:`BACKENDS`),
    appending one CSV row per task as it finishes. Tasks are submitted in order of their seed (stable: the
    given order within a seed). Returns all rows of the CSV (earlier runs included)."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend={backend!r} is unknown; expected one of {BACKENDS}")
    csv_file = Path(csv_file)
    csv_file.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(csv_file):
        _run_pending(tasks, episode_fn, csv_file, workers, desc, backend)
    return _read_done(csv_file)[1]


@contextmanager
def _exclusive(csv_file: Path) -> Iterator[None]:
    """Hold ``.<csv name>.lock`` (our pid) while writing ``csv_file``: a second sweep into the same file
    would interleave rows and rewrites, so it is refused while the holder lives (a stale lock is taken)."""
    lock = csv_file.with_name(f".{csv_file.name}.lock")
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            holder = lock.read_text().strip()
            if holder.isdigit() and _alive(int(holder)):
                raise ConfigError(
                    f"{csv_file} is being written by process {holder}; wait for it or use another --out"
                ) from None
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as handle:
            handle.write(str(os.getpid()))
        break
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _run_pending(
    tasks: Iterable[EpisodeTask],
    episode_fn: Callable[[EpisodeTask], dict[str, Any]],
    csv_file: Path,
    workers: int | None,
    desc: str,
    backend: str = "process",
) -> None:
    done, _ = _read_done(csv_file)
    # seed-major order: an interrupted sweep leaves every method and setting with the same seeds done
    pending = sorted((t for t in tasks if t.key not in done), key=lambda t: t.seed)
    workers = workers or os.cpu_count() or 1
    bar = tqdm(total=len(pending), desc=desc, unit="ep")

    def write(task: EpisodeTask, result: dict[str, Any]) -> None:
        row = {"key": task.key, **{k: v for k, v in asdict(task).items() if k != "params"}}
        row |= {f"param_{k}": v for k, v in task.params.items()} | result
        _append_row(csv_file, row)
        bar.update()

    try:
        if backend == "ray" and pending:
            _run_on_ray(pending, episode_fn, workers, write)
        elif workers == 1 or len(pending) <= 1:
            for task in pending:
                write(task, episode_fn(task))
        else:
            with ProcessPoolExecutor(max_workers=workers, initializer=_limit_threads) as pool:
                futures = {pool.submit(episode_fn, task): task for task in pending}
                for future in as_completed(futures):
                    write(futures[future], future.result())
    finally:
        bar.close()


def _run_on_ray(
    pending: list[EpisodeTask],
    episode_fn: Callable[[EpisodeTask], dict[str, Any]],
    workers: int,
    write: Callable[[EpisodeTask, dict[str, Any]], None],
) -> None:
    """Run ``pending`` as Ray tasks of one CPU each and ``write`` each result as it finishes: on the cluster
    ``RAY_ADDRESS`` names, else on a local cluster of ``workers`` CPUs started (and stopped) here."""
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "backend='ray' needs the optional dependency ray (pip install 'ray[default]'); it is not installed"
        ) from None
    started = not ray.is_initialized()
    if started:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(_run_limited)
        refs = {remote.remote(episode_fn, task): task for task in pending}
        remaining = list(refs)
        while remaining:
            ready, remaining = ray.wait(remaining, num_returns=1)
            for ref in ready:
                write(refs[ref], ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def _run_limited(episode_fn: Callable[[EpisodeTask], dict[str, Any]], task: EpisodeTask) -> dict[str, Any]:
    """``episode_fn(task)`` with one BLAS/torch thread, as in a pool worker."""
    _limit_threads()
    return episode_fn(task)


def _limit_threads() -> None:
    """One BLAS/torch thread per worker process: the pool already uses every core."""
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def _append_row(csv_file: Path, row: dict[str, Any]) -> None:
    """Append ``row``; if it brings new columns, rewrite the file with the union of columns."""
    existing_fields: list[str] = []
    rows: list[dict[str, Any]] = []
    if csv_file.is_file():
        with open(csv_file, newline="") as handle:
            reader = csv.DictReader(handle)
            existing_fields = list(reader.fieldnames or [])
            if any(k not in existing_fields for k in row):
                rows = list(reader)
    fields = existing_fields + [k for k in row if k not in existing_fields]
    if rows or not existing_fields or fields != existing_fields:
        tmp = csv_file.with_suffix(".tmp")
        with open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
            writer.writerow(row)
        os.replace(tmp, csv_file)
        return
    with open(csv_file, "a", newline="") as handle:
        csv.DictWriter(handle, fieldnames=fields).writerow(row)
