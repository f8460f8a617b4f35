"""Resumable, parallel execution of episode sweeps.

An episode is a pure function of its :class:`EpisodeTask` (configuration + seed) returning a flat dict of
results, so a sweep can run on a local process pool (the default) or be shipped to a distributed engine
such as Ray (``ray.remote(run_task)``) unchanged. Results append to a CSV as they finish; re-running a sweep
skips the tasks whose key is already in the CSV.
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
) -> list[dict[str, str]]:
    """Run every task not yet in ``csv_file`` with ``episode_fn`` (a picklable top-level function), in
    ``workers`` processes (default: the CPU count; 1 runs in-process), appending one CSV row per task
    as it finishes. Tasks run in order of their seed (stable: the given order within a seed). Returns all rows of the CSV (earlier runs included)."""
    csv_file = Path(csv_file)
    csv_file.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(csv_file):
        _run_pending(tasks, episode_fn, csv_file, workers, desc)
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
        if workers == 1 or len(pending) <= 1:
            for task in pending:
                write(task, episode_fn(task))
        else:
            with ProcessPoolExecutor(max_workers=workers, initializer=_limit_threads) as pool:
                futures = {pool.submit(episode_fn, task): task for task in pending}
                for future in as_completed(futures):
                    write(futures[future], future.result())
    finally:
        bar.close()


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
