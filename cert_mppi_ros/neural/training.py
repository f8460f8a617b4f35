"""The one training loop of the neural models, and its configuration.

Every model exposes ``forward_train(windows, dt) -> (prediction (B, H+1, n), extras)``: the open-loop RK4
rollout over a window and its unweighted extra losses (reconstruction, bundle, sector, omega, contraction).
The loss is

    L = mean_{k, i} ((x_hat_k,i - x_k,i) / sigma_i)^2 + sum_name w_name * extras[name]

with ``sigma_i`` the standard deviation of the state change over a window in the training data (so each
state counts in its own units). Adam with a cosine learning-rate decay, gradient clipping, early stopping on
the validation rollout loss (the weights of the best epoch are restored), a tqdm bar, and seeded shuffling.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..core.errors import ConfigError
from .rollout import Windows

EXTRA_WEIGHTS = ("reconstruction", "bundle", "sector", "omega", "contraction")


@dataclass(frozen=True)
class TrainConfig:
    """Training configuration (one flat record; each model reads the fields it uses).

    Loop: ``seed``, ``epochs``, ``batch_size``, ``learning_rate`` (Adam, cosine decay to
    ``learning_rate * lr_final_fraction``), ``grad_clip`` (global norm), ``horizon`` / ``stride`` (window
    length and spacing, in samples), ``val_fraction`` (trajectories held out), ``patience`` (epochs without
    a relative improvement of ``min_delta`` before stopping), ``max_trajectories`` (cap on the data read),
    ``eval_horizon`` (samples of the long-horizon metric), ``threads`` (torch CPU threads), ``compile``
    (compile the model's RK4 training step: residual and NODE; about 45 s per batch shape, 2.35x faster),
    ``steps_per_epoch`` (None: an epoch is one pass over the shuffled windows; N: an epoch is N optimizer
    steps on full batches drawn uniformly with replacement, so ``epochs * steps_per_epoch`` is the step
    budget whatever the data size), ``val_max_windows`` (None: validate on every held-out window; N: on a
    fixed seeded subset of N of them).
    Models: ``hidden``, ``latent_dim``, ``lift_hidden``, ``kappa`` (sector bound), ``init_scale``
    (residual), ``omega_margin``, ``contraction_target``. Loss weights: ``*_weight``.
    """

    seed: int = 0
    epochs: int = 40
    batch_size: int = 256
    learning_rate: float = 3e-3
    lr_final_fraction: float = 0.1
    grad_clip: float = 1.0
    horizon: int = 10
    stride: int = 5
    val_fraction: float = 0.2
    patience: int = 6
    min_delta: float = 1e-3
    max_trajectories: int | None = None
    eval_horizon: int = 50
    threads: int = 1
    compile: bool = False
    steps_per_epoch: int | None = None
    val_max_windows: int | None = None
    hidden: tuple[int, ...] = (32, 32)
    latent_dim: int = 8
    lift_hidden: tuple[int, ...] = (32,)
    kappa: float = 1.0
    init_scale: float = 0.01
    omega_margin: float = 0.05
    contraction_target: float = 0.1
    reconstruction_weight: float = 1.0
    bundle_weight: float = 1.0
    sector_weight: float = 1.0
    omega_weight: float = 0.0
    contraction_weight: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "epochs",
            "batch_size",
            "horizon",
            "stride",
            "patience",
            "eval_horizon",
            "threads",
            "latent_dim",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"TrainConfig.{name}={value!r} must be an integer >= 1")
        for name in ("steps_per_epoch", "val_max_windows"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConfigError(f"TrainConfig.{name}={value!r} must be null or an integer >= 1")
        if not isinstance(self.compile, bool):
            raise ConfigError(f"TrainConfig.compile={self.compile!r} must be true or false")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"TrainConfig.seed={self.seed!r} must be an integer >= 0")
        for name in ("learning_rate", "grad_clip", "kappa"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ConfigError(f"TrainConfig.{name}={value!r} must be a finite number > 0")
        for name in (
            "lr_final_fraction",
            "min_delta",
            "init_scale",
            "omega_margin",
            "contraction_target",
        ) + tuple(f"{w}_weight" for w in EXTRA_WEIGHTS):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"TrainConfig.{name}={value!r} must be a finite number >= 0")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"TrainConfig.val_fraction={self.val_fraction!r} must be in (0, 1)")
        if self.max_trajectories is not None and (
            not isinstance(self.max_trajectories, int) or self.max_trajectories < 2
        ):
            raise ConfigError(f"TrainConfig.max_trajectories={self.max_trajectories!r} must be None or >= 2")
        for name in ("hidden", "lift_hidden"):
            value = getattr(self, name)
            if not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in value):
                raise ConfigError(f"TrainConfig.{name}={value!r} must be a list of integers >= 1")

    def weights(self) -> dict[str, float]:
        return {name: float(getattr(self, f"{name}_weight")) for name in EXTRA_WEIGHTS}

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["hidden"], out["lift_hidden"] = list(self.hidden), list(self.lift_hidden)
        return out


def config_from_mapping(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """Build a :class:`TrainConfig` from a mapping, naming ``source`` and the key on an unknown field."""
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown training option(s) {unknown}; known: {sorted(known)}")
    values = dict(values)
    for name in ("hidden", "lift_hidden"):
        if name in values:
            raw = values[name]
            if not isinstance(raw, list | tuple):
                raise ConfigError(f"{source}: {name}={raw!r} must be a list of integers")
            values[name] = tuple(raw)
    for name in ("learning_rate", "lr_final_fraction", "grad_clip", "kappa", "min_delta", "init_scale"):
        if isinstance(values.get(name), int) and not isinstance(values.get(name), bool):
            values[name] = float(values[name])
    return TrainConfig(**values)


_NULLABLE = frozenset(f.name for f in fields(TrainConfig) if f.default is None)


def load_config(path: str | Path | None, model: str, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read a YAML training configuration for ``model``: its ``common`` section updated by its ``model``
    section, then by ``overrides``. ``path=None`` gives the :class:`TrainConfig` defaults plus overrides. An
    override of None is "not given", except for the settings whose default is None (``max_trajectories``,
    ``steps_per_epoch``, ``val_max_windows``), where it is the value: ``--set steps_per_epoch=null`` unsets
    a configured step budget."""
    values: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        import yaml

        source = str(path)
        try:
            raw = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{source}: cannot read the training configuration ({exc})") from None
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: expected a mapping with 'common' and per-model sections")
        for section in ("common", model):
            part = raw.get(section) or {}
            if not isinstance(part, dict):
                raise ConfigError(
                    f"{source}: section {section!r} must be a mapping, got {type(part).__name__}"
                )
            values.update(part)
    values.update({k: v for k, v in (overrides or {}).items() if v is not None or k in _NULLABLE})
    return config_from_mapping(values, source)


def _fingerprint_text(fingerprint: dict[str, Any] | None) -> str:
    import json

    return json.dumps(fingerprint or {}, sort_keys=True)


def _save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    from ..core.files import atomic_write

    atomic_write(path, lambda handle: torch.save(state, handle), binary=True)


def _load_checkpoint(path: str | Path, fingerprint: dict[str, Any] | None) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (None if there is none); ArtifactError if it is unreadable or was written
    for another configuration or dataset."""
    from ..core.errors import ArtifactError

    path = Path(path)
    if not path.is_file():
        return None
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # a truncated or foreign file: refuse it, never train from garbage
        raise ArtifactError(f"checkpoint {path}: unreadable ({exc}); remove it to start over") from None
    if not isinstance(state, dict) or state.get("fingerprint") != _fingerprint_text(fingerprint):
        raise ArtifactError(
            f"checkpoint {path} was written for another configuration or dataset; remove it to start over"
        )
    return state


PHASES = ("batching", "forward", "backward", "optimizer", "validation", "checkpoint")
"""Where :func:`fit` spends an epoch: ``batching`` (gathering a batch of windows), ``forward`` (the
model's rollout over the windows and the loss), ``backward``, ``optimizer`` (zero_grad, gradient clipping,
Adam's step), ``validation`` (the loss on every validation window) and ``checkpoint`` (writing it)."""


class PhaseClock:
    """Wall seconds per phase of :data:`PHASES`: ``with clock("forward"): ...`` adds the block's time.
    torch runs synchronously on the CPU, so a block's wall time is its compute."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PHASES, 0.0)
        self._phase: str | None = None
        self._start = 0.0

    def __call__(self, phase: str) -> PhaseClock:
        if phase not in self.seconds:
            raise ConfigError(f"phase={phase!r} is not one of {PHASES}")
        self._phase = phase
        return self

    def __enter__(self) -> PhaseClock:
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._phase is not None  # entered through __call__
        self.seconds[self._phase] += time.perf_counter() - self._start


@dataclass
class FitResult:
    """What :func:`fit` did: validation losses, the history per epoch, timing (``phase_seconds``: wall
    seconds per phase of :data:`PHASES` over the epochs this process ran; ``batches_per_epoch``)."""

    initial_val_loss: float
    best_val_loss: float
    best_epoch: int
    epochs_run: int
    stopped_early: bool
    seconds: float
    state_scale: list[float]
    history: list[dict[str, float]]
    phase_seconds: dict[str, float] | None = None
    batches_per_epoch: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def state_scale(windows: Windows) -> torch.Tensor:
    """Per-state std (n,) of ``x_k - x_0`` over the windows' steps (floor 1e-3): the loss normalization."""
    delta = windows.states[:, 1:] - windows.states[:, :1]
    return delta.reshape(-1, delta.shape[-1]).std(0).clamp_min(1e-3)


def _losses(
    model: Any, batch: Windows, dt: float, scale: torch.Tensor, weights: dict[str, float]
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    prediction, extras = model.forward_train(batch, dt)
    rollout = ((prediction[:, 1:] - batch.states[:, 1:]) / scale).square().mean()
    total = rollout
    for name, value in extras.items():
        if name not in weights:
            raise ConfigError(
                f"model returned an extra loss {name!r} with no weight; known: {sorted(weights)}"
            )
        if weights[name] > 0:
            total = total + weights[name] * value
    return total, rollout, extras


def evaluate_loss(
    model: Any, windows: Windows, dt: float, scale: torch.Tensor, batch_size: int = 2048
) -> dict[str, float]:
    """Mean rollout loss and extras over ``windows`` without gradients."""
    sums: dict[str, float] = {}
    with torch.no_grad():
        for start in range(0, len(windows), batch_size):
            index = torch.arange(start, min(start + batch_size, len(windows)))
            batch = windows.select(index)
            prediction, extras = model.forward_train(batch, dt)
            values = {"rollout": ((prediction[:, 1:] - batch.states[:, 1:]) / scale).square().mean()}
            values.update(extras)
            for name, value in values.items():
                sums[name] = sums.get(name, 0.0) + float(value) * len(index)
    return {name: value / len(windows) for name, value in sums.items()}


def validation_subset(val: Windows, config: TrainConfig) -> Windows:
    """The held-out windows :func:`fit` validates on: all of them, or a fixed subset of
    ``config.val_max_windows`` drawn with its own generator (seed ``config.seed``), in their order."""
    if config.val_max_windows is None or len(val) <= config.val_max_windows:
        return val
    generator = torch.Generator().manual_seed(config.seed)
    chosen = torch.randperm(len(val), generator=generator)[: config.val_max_windows]
    return val.select(chosen.sort().values)


def epoch_batches(count: int, config: TrainConfig, generator: torch.Generator) -> list[torch.Tensor]:
    """The window indices of each optimizer step of one epoch over ``count`` training windows: a seeded
    permutation cut into batches (the last may be short), or, with ``config.steps_per_epoch``, that many
    full batches drawn uniformly with replacement."""
    if config.steps_per_epoch is None:
        order = torch.randperm(count, generator=generator)
        return list(order.split(config.batch_size))
    draws = torch.randint(count, (config.steps_per_epoch, config.batch_size), generator=generator)
    return list(draws)


def fit(
    model: Any,
    train: Windows,
    val: Windows,
    config: TrainConfig,
    dt: float,
    module: torch.nn.Module | None = None,
    progress: bool = True,
    description: str = "train",
    checkpoint: str | Path | None = None,
    fingerprint: dict[str, Any] | None = None,
) -> FitResult:
    """Train ``model`` in place on ``train`` windows with early stopping on ``val``; see the module doc.

    ``module`` holds the parameters (defaults to ``model`` itself, which must then be a ``torch.nn.Module``).
    The best epoch's weights are restored before returning.

    ``checkpoint``: a file written (atomically) after every epoch with everything the loop carries (weights,
    Adam and schedule state, best weights, history, early-stopping counters, random generators); if it
    exists, training resumes after its epoch and ends exactly as an uninterrupted run would. ``fingerprint``
    (JSON values: configuration, data hash) is stored with it; a checkpoint with another fingerprint is
    refused (ArtifactError). The caller removes the file once the artifact is written.
    """
    module = module if module is not None else model
    if not isinstance(module, torch.nn.Module):
        raise ConfigError(f"fit: {type(module).__name__} holds no parameters; pass module=the torch module")
    if len(train) == 0 or len(val) == 0:
        raise ConfigError(f"fit: need training and validation windows, got {len(train)} and {len(val)}")
    if config.compile:
        compile_step = getattr(model, "compile_training_step", None)
        if compile_step is None:
            raise ConfigError(
                f"TrainConfig.compile=true: {type(model).__name__} has no compiled training step (the "
                "residual and the NODE have)"
            )
        compile_step(dt)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    val = validation_subset(val, config)
    weights = config.weights()
    scale = state_scale(train)
    optimizer = torch.optim.Adam(module.parameters(), lr=config.learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=config.epochs, eta_min=config.learning_rate * config.lr_final_fraction
    )
    start = time.perf_counter()
    model_generator = getattr(model, "generator", None)
    generators = {"shuffle": generator}
    if isinstance(model_generator, torch.Generator):
        generators["model"] = model_generator
    stale, stopped_early, epoch, first_epoch, elapsed_before = 0, False, 0, 1, 0.0
    resumed = _load_checkpoint(checkpoint, fingerprint) if checkpoint is not None else None
    if resumed is None:
        module.eval()
        initial = evaluate_loss(model, val, dt, scale)
        best_val, best_epoch, best_state = initial["rollout"], 0, copy.deepcopy(module.state_dict())
        history: list[dict[str, float]] = []
    else:
        module.load_state_dict(resumed["module"])
        optimizer.load_state_dict(resumed["optimizer"])
        schedule.load_state_dict(resumed["schedule"])
        for name, state in resumed["generators"].items():
            generators[name].set_state(state)
        torch.set_rng_state(resumed["torch_rng"])
        initial = {"rollout": resumed["initial_val"]}
        best_val, best_epoch, best_state = resumed["best_val"], resumed["best_epoch"], resumed["best_state"]
        history, stale = resumed["history"], resumed["stale"]
        epoch = resumed["epoch"]
        first_epoch, elapsed_before = epoch + 1, resumed["seconds"]
        stopped_early = stale >= config.patience  # the checkpointed epoch ended the run
    last_epoch = epoch if stopped_early else config.epochs
    bar = tqdm(
        range(first_epoch, last_epoch + 1),
        desc=description,
        unit="epoch",
        disable=not progress,
        initial=first_epoch - 1,
        total=config.epochs,
    )
    clock = PhaseClock()
    batches = 0
    for epoch in bar:
        module.train()
        running, batches = 0.0, 0
        for indices in epoch_batches(len(train), config, generator):
            with clock("batching"):
                batch = train.select(indices)
            with clock("forward"):
                total, rollout, _ = _losses(model, batch, dt, scale, weights)
            if not torch.isfinite(total):
                raise ConfigError(
                    f"{description}: the loss became non-finite at epoch {epoch} (lower learning_rate="
                    f"{config.learning_rate} or the horizon)"
                )
            with clock("optimizer"):
                optimizer.zero_grad(set_to_none=True)
            with clock("backward"):
                total.backward()
            with clock("optimizer"):
                torch.nn.utils.clip_grad_norm_(module.parameters(), config.grad_clip)
                optimizer.step()
            running += float(rollout.detach())
            batches += 1
        schedule.step()
        module.eval()
        with clock("validation"):
            val_losses = evaluate_loss(model, val, dt, scale)
        record = {"epoch": epoch, "train_rollout": running / max(batches, 1)}
        record.update({f"val_{k}": v for k, v in val_losses.items()})
        history.append(record)
        bar.set_postfix(train=f"{record['train_rollout']:.3g}", val=f"{val_losses['rollout']:.3g}")
        if val_losses["rollout"] < best_val * (1.0 - config.min_delta):
            best_val, best_epoch, stale = val_losses["rollout"], epoch, 0
            best_state = copy.deepcopy(module.state_dict())
        else:
            stale += 1
            if stale >= config.patience:
                stopped_early = True
        if checkpoint is not None:
            with clock("checkpoint"):
                _save_checkpoint(
                    checkpoint,
                    {
                        "fingerprint": _fingerprint_text(fingerprint),
                        "epoch": epoch,
                        "module": module.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "schedule": schedule.state_dict(),
                        "generators": {name: g.get_state() for name, g in generators.items()},
                        "torch_rng": torch.get_rng_state(),
                        "initial_val": float(initial["rollout"]),
                        "best_val": float(best_val),
                        "best_epoch": best_epoch,
                        "best_state": best_state,
                        "history": history,
                        "stale": stale,
                        "seconds": elapsed_before + time.perf_counter() - start,
                    },
                )
        if stopped_early:
            break
    bar.close()
    module.load_state_dict(best_state)
    module.eval()
    return FitResult(
        initial_val_loss=float(initial["rollout"]),
        best_val_loss=float(best_val),
        best_epoch=best_epoch,
        epochs_run=epoch,
        stopped_early=stopped_early,
        seconds=elapsed_before + time.perf_counter() - start,
        state_scale=scale.tolist(),
        history=history,
        phase_seconds={k: round(v, 3) for k, v in clock.seconds.items()},
        batches_per_epoch=batches,
    )
