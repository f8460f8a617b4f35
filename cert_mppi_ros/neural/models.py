"""Build, save and load any of the four neural models by kind ('node', 'csode', 'icode', 'residual').

``load_model(path)`` returns a :class:`~cert_mppi_ros.neural.node.NeuralODE`,
:class:`~cert_mppi_ros.neural.csode.CSODE`, :class:`~cert_mppi_ros.neural.icode.ICODE` (torch modules, in
eval mode) or a :class:`~cert_mppi_ros.neural.residual.ResidualDynamics`, with its metadata in ``.metadata``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..core.errors import ArtifactError, ConfigError
from .csode import CSODE
from .icode import ICODE
from .io import MODEL_KINDS, default_model_path, load_state, read_artifact, read_metadata, write_artifact
from .node import NeuralODE
from .residual import NOMINAL_EXTRINSIC, ResidualDynamics, ResidualNet, load_residual, save_residual
from .training import TrainConfig

NeuralModel = NeuralODE | CSODE | ICODE | ResidualDynamics


def build_model(
    kind: str, benchmark: str, config: TrainConfig, plant_parameters: Mapping[str, float] | None = None
) -> NeuralModel:
    """A freshly (seeded) initialized model of ``kind`` for ``benchmark`` from ``config``'s model fields;
    ``plant_parameters`` (the vehicle's wheelbase and limits, e.g. from the dataset's manifest) set the
    residual's nominal plant (the other kinds have none)."""

    if kind == "node":
        return NeuralODE(benchmark, hidden=config.hidden, seed=config.seed)
    if kind == "csode":
        return CSODE(
            benchmark,
            latent_dim=config.latent_dim,
            hidden=config.hidden,
            lift_hidden=config.lift_hidden,
            kappa=config.kappa,
            seed=config.seed,
            omega_margin=config.omega_margin,
        )
    if kind == "icode":
        return ICODE(
            benchmark,
            latent_dim=config.latent_dim,
            hidden=config.hidden,
            lift_hidden=config.lift_hidden,
            seed=config.seed,
            contraction_target=config.contraction_target,
        )
    if kind == "residual":
        net = ResidualNet(
            benchmark,
            hidden=config.hidden,
            seed=config.seed,
            init_scale=config.init_scale,
            plant_parameters=plant_parameters,
        )
        return ResidualDynamics(net.plant, net, NOMINAL_EXTRINSIC[benchmark])
    raise ConfigError(f"kind={kind!r} is unknown; expected one of {MODEL_KINDS}")


def save_model(path: str | os.PathLike[str], model: NeuralModel, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` as safetensors + JSON (``extra``: training record, metrics, certificate)."""
    if isinstance(model, ResidualDynamics):
        return save_residual(path, model, extra)
    meta: dict[str, Any] = {
        "model": model.kind,
        "benchmark": model.benchmark,
        "architecture": model.architecture(),
    }
    for key, value in (extra or {}).items():
        if key in meta:
            raise ConfigError(f"extra metadata key {key!r} would overwrite the architecture record")
        meta[key] = value
    return write_artifact(path, model.state_dict(), meta)


def load_model(path: str | os.PathLike[str], kind: str | None = None) -> NeuralModel:
    """Load any neural model artifact, verifying the weight file's sha256 (ArtifactError otherwise)."""
    meta = read_metadata(path, kind)
    if meta["model"] == "residual":
        return load_residual(path)
    tensors, meta = read_artifact(path, kind=meta["model"])
    try:
        arch = meta["architecture"]
        if meta["model"] == "node":
            model = NeuralODE(meta["benchmark"], hidden=arch["hidden"], seed=arch["seed"])
        elif meta["model"] == "csode":
            model = CSODE(
                meta["benchmark"],
                latent_dim=arch["latent_dim"],
                hidden=arch["hidden"],
                lift_hidden=arch["lift_hidden"],
                kappa=arch["kappa"],
                seed=arch["seed"],
                omega_margin=arch["omega_margin"],
            )
        elif meta["model"] == "icode":
            model = ICODE(
                meta["benchmark"],
                latent_dim=arch["latent_dim"],
                hidden=arch["hidden"],
                lift_hidden=arch["lift_hidden"],
                seed=arch["seed"],
                contraction_target=arch["contraction_target"],
            )
        else:
            raise ArtifactError(f"{path}: model kind {meta['model']!r} is unknown")
    except (KeyError, TypeError, ConfigError) as exc:
        raise ArtifactError(
            f"{path}: the {meta.get('model')!r} metadata is incomplete or invalid ({exc})"
        ) from None
    load_state(model, tensors, str(path))
    model.eval()
    model.metadata = meta
    return model


def load_default(kind: str, benchmark: str) -> NeuralModel:
    """The shipped default model ``{kind}_{benchmark}`` of the installed package."""
    return load_model(default_model_path(kind, benchmark), kind)
