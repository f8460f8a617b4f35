"""Training one neural model from a dataset into an artifact, no CLI: split, windows, build, fit, evaluate,
provenance, save (the neural counterpart of :class:`~cert_mppi_ros.koopman.training.KoopmanFitter`).

:func:`train_neural` is what ``cert-mppi train {node,csode,icode,residual}`` runs; the artifact
``OUT/{name}.safetensors`` + ``.json`` records the command, the configuration, the data's hashes and the
``cert-mppi dataset`` command that regenerates it (:func:`~cert_mppi_ros.data.dataset.dataset_command`), the
fit history, the held-out metrics and the certificate fields.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.errors import ArtifactError
from .training import FitResult, TrainConfig


@dataclass(frozen=True)
class TrainedArtifact:
    """What :func:`train_neural` wrote: the artifact's metadata ``path``, the fit, the held-out ``metrics``
    and the evaluation horizon [steps] they were measured over."""

    path: Path
    fit: FitResult
    metrics: dict[str, Any]
    eval_horizon: int
    seconds: float


def checkpoint_path(out: str | Path, name: str) -> Path:
    """The per-epoch checkpoint of artifact ``name`` in ``out`` (it lets an interrupted run resume)."""
    return Path(out) / f".{name}.checkpoint.pt"


def _data_source(dataset: Any, path: str | Path) -> dict[str, Any]:
    from ..data.dataset import dataset_command

    return {
        "path": str(path),
        "manifest_hash": dataset.manifest_hash,
        "content_hash": dataset.content_hash,
        "spec": dataset.manifest["spec"],
        "command": dataset_command(dataset.manifest, str(path)),
    }


def train_neural(
    kind: str,
    benchmark: str,
    data: str | Path,
    out: str | Path,
    config: TrainConfig,
    *,
    name: str | None = None,
    test_data: str | Path | None = None,
    checkpoint: bool = True,
    force: bool = False,
    command: list[str] | None = None,
    progress: bool = True,
    on_resume: Any = None,
) -> TrainedArtifact:
    """Train a ``kind`` model ('node', 'csode', 'icode', 'residual') of ``benchmark`` on the dataset in
    ``data`` and write it to ``out/{name}`` (default ``{kind}_{benchmark}``).

    ``config`` is the training configuration (:func:`~.training.load_config`); ``test_data`` a held-out
    dataset for the metrics (default: the validation trajectories of ``data``); ``checkpoint`` writes
    ``out/.{name}.checkpoint.pt`` after every epoch and resumes from it; ``force`` replaces an existing
    artifact (else ArtifactError); ``command`` the argv recorded as the training command; ``on_resume``
    is called with the checkpoint path when the run resumes from one."""
    import torch

    from ..data.dataset import Dataset
    from ..plants import make_plant
    from .evaluation import evaluate_model
    from .io import artifact_paths
    from .models import build_model, save_model
    from .rollout import cut_windows, load_shard, split_trajectories
    from .training import fit

    make_plant(benchmark)  # validates the name
    stem = name or f"{kind}_{benchmark}"
    meta_path, _ = artifact_paths(Path(out) / stem)
    if meta_path.exists() and not force:
        raise ArtifactError(f"{meta_path} already exists (pass --force to replace it)")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    started = time.perf_counter()
    dataset = Dataset(data)
    shard = load_shard(dataset, benchmark, config.max_trajectories)
    train_shard, val_shard = split_trajectories(shard, config.val_fraction, config.seed)
    dt = dataset.dt
    train = cut_windows(train_shard, config.horizon, config.stride, dt)
    val = cut_windows(val_shard, config.horizon, config.stride, dt)
    prepare_seconds = time.perf_counter() - started  # reading the data and cutting its windows
    # the vehicle the data came from (a bag dataset's manifest; None: the benchmark's default plant)
    model = build_model(kind, benchmark, config, dataset.plant_parameters)
    module = model.net if kind == "residual" else model
    saved = checkpoint_path(out, stem) if checkpoint else None
    resumed = saved is not None and saved.is_file()
    if resumed and on_resume is not None:
        on_resume(saved)
    elif saved is not None:
        saved.parent.mkdir(parents=True, exist_ok=True)
    result = fit(
        model,
        train,
        val,
        config,
        dt,
        module=module,
        progress=progress,
        description=f"{kind} {benchmark}",
        checkpoint=saved,
        fingerprint={
            "model": kind,
            "benchmark": benchmark,
            "config": config.to_dict(),
            "data": dataset.content_hash,
        },
    )
    if test_data is not None:
        test_set = Dataset(test_data)
        eval_shard, eval_source = load_shard(test_set, benchmark), _data_source(test_set, test_data)
    else:
        eval_shard, eval_source = val_shard, {"split": "validation trajectories of --data"}
    eval_horizon = min(config.eval_horizon, eval_shard.controls.shape[1])
    eval_windows = cut_windows(eval_shard, eval_horizon, max(1, eval_horizon // 2), dt)
    metrics = evaluate_model(model, benchmark, eval_windows, dt, seed=config.seed)
    metrics["source"] = eval_source
    seconds = time.perf_counter() - started
    extra = {
        "config": config.to_dict(),
        "training": {
            "command": list(command or []),
            "seed": config.seed,
            "data": _data_source(dataset, data)
            | {
                "train_trajectories": int(train_shard.states.shape[0]),
                "val_trajectories": int(val_shard.states.shape[0]),
                "train_windows": len(train),
                "val_windows": len(val),
            },
            "fit": result.to_dict(),
            "prepare_seconds": round(prepare_seconds, 3),
            "total_seconds": seconds,
            "resumed_from_checkpoint": resumed,
            "threads": config.threads,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "validation": {"initial_loss": result.initial_val_loss, "best_loss": result.best_val_loss},
        "metrics": metrics,
    }
    path = save_model(Path(out) / stem, model, extra)
    if saved is not None:
        saved.unlink(missing_ok=True)
    return TrainedArtifact(path, result, metrics, eval_horizon, seconds)


def evaluate_artifact(
    path: str | Path, data: str | Path, horizon: int, stride: int | None = None, seed: int = 0
) -> dict[str, Any]:
    """The held-out metrics of the neural artifact ``path`` on the dataset in ``data``: open-loop windows
    of ``horizon`` steps every ``stride`` steps (default ``horizon // 2``, as :func:`train_neural` cuts
    them), the record of :func:`~.evaluation.evaluate_model` plus the artifact and the data it names.

    It puts models trained on different data or configurations (e.g. the quick and the paper-scale ones) on
    the same footing: the same trajectories, horizon and windows."""
    import torch

    from ..data.dataset import Dataset
    from .evaluation import evaluate_model
    from .models import load_model
    from .rollout import cut_windows, load_shard

    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ArtifactError(f"evaluate: horizon={horizon!r} must be an integer >= 1 [steps]")
    model = load_model(path)
    benchmark = model.metadata["benchmark"]
    dataset = Dataset(data)
    shard = load_shard(dataset, benchmark)
    steps = shard.controls.shape[1]
    if horizon > steps:
        raise ArtifactError(
            f"evaluate: horizon={horizon} steps is longer than the trajectories of {data} ({steps})"
        )
    windows = cut_windows(shard, horizon, stride or max(1, horizon // 2), dataset.dt)
    with torch.no_grad():
        metrics = evaluate_model(model, benchmark, windows, dataset.dt, seed=seed)
    metrics["source"] = _data_source(dataset, data)
    metrics["artifact"] = {"path": str(path), "model": model.metadata["model"], "benchmark": benchmark}
    return metrics
