"""Build, save and load any of the four neural models by kind ('node', 'csode', 'icode', 'residual').

``load_model(path)`` returns a :class:`~cert_mppi_ros.neural.node.NeuralODE`,
:class:`~cert_mppi_ros.neural.csode.CSODE`, :class:`~cert_mppi_ros.neural.icode.ICODE` (torch modules, in
eval mode) or a :class:`~cert_mppi_ros.neural.residual.ResidualDynamics`, with its metadata in ``.metadata``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, overload

from ..core.errors import ArtifactError, ConfigError
from .csode import CSODE
from .icode import ICODE
from .io import MODEL_KINDS, default_model_path, load_state, read_artifact, read_metadata, write_artifact
from .node import NeuralODE
from .residual import NOMINAL_EXTRINSIC, ResidualDynamics, ResidualNet, load_residual, save_residual
from .training import TrainConfig

NeuralModel = NeuralODE | CSODE | ICODE | ResidualDynamics


# The constructor of each kind but the residual, and its keyword arguments: the TrainConfig fields a new
# model is built from (build_model) and the architecture record it is loaded from (load_model).
CONSTRUCTORS: dict[str, tuple[type, tuple[str, ...]]] = {
    "node": (NeuralODE, ("hidden", "seed")),
    "csode": (CSODE, ("latent_dim", "hidden", "lift_hidden", "kappa", "seed", "omega_margin")),
    "icode": (ICODE, ("latent_dim", "hidden", "lift_hidden", "seed", "contraction_target")),
}


def build_model(
    kind: str, benchmark: str, config: TrainConfig, plant_parameters: Mapping[str, float] | None = None
) -> NeuralModel:
    """A freshly (seeded) initialized model of ``kind`` for ``benchmark`` from ``config``'s model fields;
    ``plant_parameters`` (the vehicle's wheelbase and limits, e.g. from the dataset's manifest) set the
    residual's nominal plant (the other kinds have none)."""
    if kind in CONSTRUCTORS:
        cls, names = CONSTRUCTORS[kind]
        return cls(benchmark, **{name: getattr(config, name) for name in names})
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


# read_metadata refuses an artifact of another kind, so a given "csode" / "icode" loads that class
@overload
def load_model(path: str | os.PathLike[str], kind: Literal["csode"]) -> CSODE: ...
@overload
def load_model(path: str | os.PathLike[str], kind: Literal["icode"]) -> ICODE: ...
@overload
def load_model(path: str | os.PathLike[str], kind: str | None = None) -> NeuralModel: ...
def load_model(path: str | os.PathLike[str], kind: str | None = None) -> NeuralModel:
    """Load any neural model artifact, verifying the weight file's sha256 (ArtifactError otherwise)."""
    meta = read_metadata(path, kind)
    if meta["model"] == "residual":
        return load_residual(path)
    tensors, meta = read_artifact(path, kind=meta["model"])
    try:
        arch = meta["architecture"]
        if meta["model"] not in CONSTRUCTORS:
            raise ArtifactError(f"{path}: model kind {meta['model']!r} is unknown")
        cls, names = CONSTRUCTORS[meta["model"]]
        model = cls(meta["benchmark"], **{name: arch[name] for name in names})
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
