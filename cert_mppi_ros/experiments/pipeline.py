"""The paper-scale pipeline as a list of resumable stages: datasets -> model fits -> the experiments.

Every stage is one ``cert-mppi`` command with the artifact it writes; a stage whose artifact already
exists is skipped, so an interrupted run resumes where it stopped (the experiment stage resumes by itself
from ``episodes.csv``). The models land in ``OUT/models`` with the layout of the shipped models, so
``cert-mppi experiment --models OUT/models`` runs the paper's methods on them unchanged.

=============  =====================================================================================
phase          stages
=============  =====================================================================================
``data``       bicycle and Duffing training (seed 0) and test (seed 1) sets
``fit``        Koopman (uncertified: certified once, no re-identification; Koopman+ISS: bicycle with
               re-identification on the predictor, Duffing's plain fit, re-identified only if infeasible);
               NODE and ICODE residual for both benchmarks; the bicycle latent ICODE with and without
               the bundle loss (the ablation)
``certify``    the rollout-model certificate of the bicycle residual (``residual_bicycle.rollout.cert.json``,
               the full pipeline's row of Table I; without it that row would read "none")
``experiment`` ``cert-mppi experiment all`` on ``OUT/models``
=============  =====================================================================================
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..core.errors import CertMppiError, ConfigError
from ..core.files import atomic_write, config_dirs
from ..plants.benchmark import BENCHMARKS

PHASES = ("data", "fit", "certify", "experiment")


@dataclass(frozen=True)
class Stage:
    """One command of the pipeline: ``argv`` after ``cert-mppi``; ``artifact`` the file whose existence
    marks it done (None: always run, the command resumes by itself); ``ok_codes`` the exit statuses that
    count as success (the uncertified Koopman fit exits 1 when its single certificate is infeasible)."""

    name: str
    phase: str
    argv: tuple[str, ...]
    artifact: Path | None
    ok_codes: tuple[int, ...] = (0,)


@dataclass(frozen=True)
class PaperScale:
    """The sizes of a run (defaults: the paper's). ``epochs`` overrides the training configuration's, as do
    ``train_overrides`` (``KEY=VALUE`` items, passed to every training stage as ``--set``)."""

    trajectories: int = 8000
    test_trajectories: int = 500
    duration: float = 30.0
    episodes: int = 500
    epochs: int | None = None
    train_overrides: tuple[str, ...] = ()
    experiment_args: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        for name in ("trajectories", "test_trajectories", "episodes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)!r} must be >= 1")
        if not self.duration > 0:
            raise ConfigError(f"duration={self.duration!r} must be > 0 seconds")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"epochs={self.epochs!r} must be >= 1")


def build_stages(out: Path, scale: PaperScale, train_config: Path) -> list[Stage]:
    """The stages of a run into ``out`` (in dependency order: every stage of a phase needs only the
    artifacts of the phases before it)."""
    data, models = out / "data", out / "models"
    stages: list[Stage] = []
    for benchmark in BENCHMARKS:
        for split, count, seed in (("train", scale.trajectories, 0), ("test", scale.test_trajectories, 1)):
            target = data / f"{benchmark}_{split}"
            argv: tuple[str, ...] = ("dataset", "--benchmark", benchmark, "--trajectories", str(count))
            argv += (
                "--duration",
                f"{scale.duration:g}",
                "--seed",
                str(seed),
                "--out",
                str(target),
                "--quiet",
            )
            stages.append(Stage(f"dataset {benchmark} {split}", "data", argv, target / "manifest.json"))

    def koopman(name: str, benchmark: str, *flags: str, ok_codes: tuple[int, ...] = (0,)) -> Stage:
        target = models / f"{name}.npz"
        argv: tuple[str, ...] = ("train", "koopman", "--data", str(data / f"{benchmark}_train"))
        argv += ("--test", str(data / f"{benchmark}_test"), "--out", str(target), *flags, "--quiet")
        return Stage(f"koopman {name}", "fit", argv, target, ok_codes)

    stages += [
        koopman("koopman_bicycle", "bicycle", "--no-reidentify", ok_codes=(0, 1)),
        koopman("koopman_bicycle_iss", "bicycle", "--subject", "model"),
        koopman("koopman_bicycle_pose", "bicycle", "--frame", "pose", "--bilinear"),
        koopman("koopman_duffing", "duffing"),
    ]

    def neural(kind: str, benchmark: str, directory: Path = models, *flags: str, label: str = "") -> Stage:
        argv: tuple[str, ...] = (
            "train",
            kind,
            "--benchmark",
            benchmark,
            "--data",
            str(data / f"{benchmark}_train"),
        )
        argv += ("--test-data", str(data / f"{benchmark}_test"), "--out", str(directory))
        argv += ("--config", str(train_config), *flags, "--quiet")
        if scale.epochs is not None:
            argv += ("--epochs", str(scale.epochs))
        for item in scale.train_overrides:
            argv += ("--set", item)
        name = label or f"{kind} {benchmark}"
        return Stage(name, "fit", argv, directory / f"{kind}_{benchmark}.json")

    for benchmark in BENCHMARKS:
        stages += [neural("residual", benchmark), neural("node", benchmark)]
    stages += [
        neural("icode", "bicycle"),
        neural(
            "icode",
            "bicycle",
            models / "ablation",
            "--set",
            "bundle_weight=0",
            label="icode bicycle no bundle",
        ),
    ]
    residual = models / "residual_bicycle.json"
    stages.append(
        Stage(
            "certify residual bicycle",
            "certify",
            ("certify", str(residual), "--write"),
            models / "residual_bicycle.rollout.cert.json",
        )
    )
    argv = ("experiment", "all", "--episodes", str(scale.episodes), "--models", str(models))
    argv += ("--out", str(out / "experiments"), *scale.experiment_args)
    stages.append(Stage("experiment all", "experiment", argv, None))
    return stages


def find_train_config(given: str | Path | None) -> Path:
    """``given``, else ``config/train_paper.yaml`` of the working directory, the source tree or the
    installed share directory (ConfigError naming the places looked at)."""
    if given is not None:
        path = Path(given)
        if not path.is_file():
            raise ConfigError(f"train-config={str(given)!r} is not a file")
        return path.resolve()
    candidates = config_dirs()
    for directory in candidates:
        if (directory / "train_paper.yaml").is_file():
            return (directory / "train_paper.yaml").resolve()
    raise ConfigError(f"no train_paper.yaml in {[str(c) for c in candidates]}; pass --train-config")


class StageError(CertMppiError):
    """A stage's command failed (its log names the cause)."""


def run_stages(
    stages: Sequence[Stage],
    out: Path,
    jobs: int = 1,
    phases: Sequence[str] = PHASES,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run the ``stages`` of ``phases`` in phase order, up to ``jobs`` commands of a phase at once, each
    appending its output to ``out/logs/<stage>.log`` (follow one with ``tail -f``); skip those whose artifact exists. Appends every outcome to
    ``out/pipeline.json`` (command, status, seconds) and returns this call's records. Raises
    :class:`StageError` after the phase in which a stage failed (its finished siblings are kept)."""
    from tqdm import tqdm

    if jobs < 1:
        raise ConfigError(f"jobs={jobs!r} must be >= 1")
    unknown = [p for p in phases if p not in PHASES]
    if unknown:
        raise ConfigError(f"phases {unknown} are unknown; expected some of {PHASES}")
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    selected = [s for s in stages if s.phase in phases]
    _check_plan(out / "stages.json", stages)
    records: list[dict[str, Any]] = []
    bar = tqdm(total=len(selected), desc="paper pipeline", unit="stage", disable=not progress)

    def execute(stage: Stage) -> dict[str, Any]:
        record: dict[str, Any] = {"stage": stage.name, "command": ["cert-mppi", *stage.argv]}
        if stage.artifact is not None and stage.artifact.exists():
            return record | {"status": "skipped", "seconds": 0.0}
        log = logs / (stage.name.replace(" ", "_") + ".log")
        start = time.perf_counter()
        with open(log, "a") as handle:  # a resumed stage adds to the log of its earlier attempts
            handle.write(
                f"== {datetime.now(UTC).isoformat(timespec='seconds')} cert-mppi {' '.join(stage.argv)}\n"
            )
            handle.flush()
            code = subprocess.call(
                [sys.executable, "-m", "cert_mppi_ros.cli.main", *stage.argv], stdout=handle, stderr=handle
            )
        seconds = time.perf_counter() - start
        status = "done" if code in stage.ok_codes else "failed"
        return record | {"status": status, "exit_code": code, "seconds": seconds, "log": str(log)}

    try:
        for phase in PHASES:
            batch = [s for s in selected if s.phase == phase]
            if not batch:
                continue
            with ThreadPoolExecutor(max_workers=jobs) as pool:
                for record in pool.map(execute, batch):
                    record["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
                    records.append(record)
                    _append_log(out / "pipeline.json", record)
                    bar.update()
                    bar.write(f"{record['stage']}: {record['status']} ({record['seconds']:.0f} s)")
            failed = [r for r in records if r["status"] == "failed"]
            if failed:
                names = ", ".join(f"{r['stage']} (exit {r['exit_code']}, log {r['log']})" for r in failed)
                raise StageError(f"stage(s) failed: {names}")
    finally:
        bar.close()
    return records


def _check_plan(file: Path, stages: Sequence[Stage]) -> None:
    """Refuse to resume into a directory made with other commands (other sizes, seeds or paths): an
    existing artifact is only reused by the command that wrote it (the experiment stage, which has no
    artifact, resumes per episode by itself). Records the plan in ``file``."""
    plan = {stage.name: ["cert-mppi", *stage.argv] for stage in stages}
    previous = json.loads(file.read_text()) if file.is_file() else {}
    for stage in stages:
        old = previous.get(stage.name)
        reused = stage.artifact is not None and stage.artifact.exists()
        if reused and old is not None and old != plan[stage.name]:
            raise ConfigError(
                f"stage {stage.name!r}: {file.parent} was made with {' '.join(old)!r}, this run asks for "
                f"{' '.join(plan[stage.name])!r}; use another --out (or remove that stage's artifact)"
            )
    atomic_write(file, lambda handle: handle.write(json.dumps(previous | plan, indent=1) + "\n"))


def _append_log(file: Path, record: dict[str, Any]) -> None:
    """Add ``record`` to the JSON list in ``file`` (rewritten atomically: never left half-written)."""
    history = json.loads(file.read_text()) if file.is_file() else []
    history.append(record)
    atomic_write(file, lambda handle: handle.write(json.dumps(history, indent=1) + "\n"))
