"""Named rollout models for the command line: ``--model NAME [--model-file PATH]``.

=====================  ==========================================================================
``plant``              the true plant with the measured extrinsic input (an oracle, for reference)
``nominal``            the plant at the residual's nominal xi (dry road, calm; undisturbed Duffing),
                       blind to the measured xi: the baseline the residual improves on
``residual``           nominal plant + ICODE residual network (paper Section IV-A); ``--model-file``
                       or the shipped default of the benchmark
``untrained-residual`` the default residual architecture with seeded, untrained weights (timing only)
``file``               any neural artifact (NODE, CSODE, ICODE, residual) from ``--model-file``
=====================  ==========================================================================

More kinds (e.g. Koopman) register a loader in :data:`MODEL_LOADERS`: ``name -> "module:function"``
where ``function(benchmark: str, path: str | None)`` returns a Continuous- or DiscreteDynamics.
"""

from __future__ import annotations

import importlib
from typing import Any

from ..core.errors import ConfigError
from ..plants import make_plant
from .predictors import FixedExtrinsic

# name -> "module:function(benchmark, path)". Add a line here to add a rollout model.
MODEL_LOADERS: dict[str, str] = {
    "plant": "cert_mppi_ros.mppi.models:load_plant",
    "nominal": "cert_mppi_ros.mppi.models:load_nominal",
    "residual": "cert_mppi_ros.mppi.models:load_residual_model",
    "untrained-residual": "cert_mppi_ros.mppi.models:load_untrained_residual",
    "file": "cert_mppi_ros.mppi.models:load_file",
    "koopman": "cert_mppi_ros.mppi.models:load_koopman",
}


def load_plant(benchmark: str, path: str | None) -> Any:
    _no_file("plant", path)
    return make_plant(benchmark)


def load_nominal(benchmark: str, path: str | None) -> Any:
    from ..neural.residual import NOMINAL_EXTRINSIC

    _no_file("nominal", path)
    return FixedExtrinsic(make_plant(benchmark), NOMINAL_EXTRINSIC[benchmark])


def load_residual_model(benchmark: str, path: str | None) -> Any:
    from ..neural.residual import load_residual

    return load_residual(path, benchmark=benchmark)


def load_untrained_residual(benchmark: str, path: str | None) -> Any:
    from ..neural.residual import ResidualDynamics, ResidualNet

    _no_file("untrained-residual", path)
    return ResidualDynamics(make_plant(benchmark), ResidualNet(benchmark, seed=0))


def load_file(benchmark: str, path: str | None) -> Any:
    from ..neural.models import load_model

    if path is None:
        raise ConfigError("--model file needs --model-file PATH")
    model = load_model(path)
    if getattr(model, "benchmark", benchmark) != benchmark:
        raise ConfigError(f"{path} holds a {model.benchmark!r} model, expected {benchmark!r}")
    return model


def load_koopman(benchmark: str, path: str | None) -> Any:
    """A Koopman EDMD model (``--model-file`` or the shipped ``models/koopman_<benchmark>.npz``)."""
    from pathlib import Path

    from ..core.files import shipped_model
    from ..koopman.model import KoopmanModel

    file = Path(path) if path is not None else shipped_model(f"koopman_{benchmark}.npz")
    model = KoopmanModel.load(file)
    if getattr(model, "benchmark", benchmark) != benchmark:
        raise ConfigError(f"{file} holds a {model.benchmark!r} model, expected {benchmark!r}")
    return model


def _no_file(name: str, path: str | None) -> None:
    if path is not None:
        raise ConfigError(f"--model {name} takes no --model-file (got {path!r})")


def load_named_model(name: str, benchmark: str, path: str | None = None) -> Any:
    """The rollout model ``name`` of :data:`MODEL_LOADERS` for ``benchmark``."""
    if name not in MODEL_LOADERS:
        raise ConfigError(f"model={name!r} is unknown; expected one of {tuple(MODEL_LOADERS)}")
    module, function = MODEL_LOADERS[name].split(":")
    return getattr(importlib.import_module(module), function)(benchmark, path)
