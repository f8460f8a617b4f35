"""The one registry of rollout models: the controller node's ``model``, the CLI's ``--model`` and the
experiments' methods all name a model here and load it with :func:`load_rollout_model`.

======================  ==================================================================================
``plant``               the plant equations with the measured extrinsic input xi (no learned part; an oracle
                        in simulation, the vehicle's own parameters on a node)
``nominal``             the plant at the residual's nominal xi (dry road, calm; undisturbed Duffing), blind to
                        the measured xi: the baseline the residual improves on
``residual``            nominal plant + ICODE residual network (paper Section IV-A, ICODE-MPPI)
``koopman``             a Koopman EDMD model (discrete steps at the step it was identified at)
``node``, ``csode``,    the neural ODE models of :mod:`cert_mppi_ros.neural`
``icode``
``file``                any neural artifact (NODE, CSODE, ICODE, residual) from the given path
``untrained-residual``  the default residual architecture with seeded, untrained weights (timing only)
======================  ==================================================================================

A name with a shipped default (:func:`shipped_model_path`) loads it when no path is given; ``plant``,
``nominal`` and ``untrained-residual`` take no file. A missing or corrupt file raises
:class:`~cert_mppi_ros.core.errors.ArtifactError`, an unknown name or a misplaced path
:class:`~cert_mppi_ros.core.errors.ConfigError`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.errors import ArtifactError, ConfigError
from ..core.files import SHIPPED_MODELS_DIR, sha256_file


@dataclass(frozen=True)
class RolloutModel:
    """A loaded rollout model. ``integrator`` is ``"euler"`` for a continuous-time model (it has
    ``derivative``) and ``"discrete"`` for one that steps itself; ``sha256`` the artifact's digest ('' for
    the plant equations); ``source`` the file it came from, or the name for a built-in model."""

    name: str
    model: Any
    integrator: str
    sha256: str
    source: str


@dataclass(frozen=True)
class ModelKind:
    """An entry of :data:`ROLLOUT_MODELS`: ``load(benchmark, path, plant)`` builds the model (``path``: the
    file, or None for a model that takes none); ``shipped`` names the default file of a benchmark (None: no
    default); ``takes_file`` whether a file may be given at all."""

    summary: str
    load: Callable[[str, Path | None, Any], Any]
    shipped: Callable[[str], str] | None = None
    takes_file: bool = True


def _plant(benchmark: str, path: Path | None, plant: Any) -> Any:
    return plant


def _nominal(benchmark: str, path: Path | None, plant: Any) -> Any:
    from ..neural.residual import NOMINAL_EXTRINSIC
    from .predictors import FixedExtrinsic

    return FixedExtrinsic(plant, NOMINAL_EXTRINSIC[benchmark])


def _residual(benchmark: str, path: Path | None, plant: Any) -> Any:
    from ..neural.residual import load_residual

    return load_residual(path, benchmark=benchmark)


def _untrained_residual(benchmark: str, path: Path | None, plant: Any) -> Any:
    from ..neural.residual import ResidualDynamics, ResidualNet

    return ResidualDynamics(plant, ResidualNet(benchmark, seed=0))


def _koopman(benchmark: str, path: Path | None, plant: Any) -> Any:
    from ..koopman.model import KoopmanModel

    assert path is not None  # takes_file: load_rollout_model always passes a file
    return KoopmanModel.load(path)


def _neural(kind: str | None) -> Callable[[str, Path | None, Any], Any]:
    def load(benchmark: str, path: Path | None, plant: Any) -> Any:
        from ..neural.models import load_model

        assert path is not None  # takes_file: load_rollout_model always passes a file
        return load_model(path, kind)

    return load


# name -> kind. Add an entry here to add a rollout model to the node, the CLI and the experiments.
ROLLOUT_MODELS: dict[str, ModelKind] = {
    "plant": ModelKind("the plant equations at the measured xi", _plant, takes_file=False),
    "nominal": ModelKind("the plant at the nominal xi (blind to xi)", _nominal, takes_file=False),
    "residual": ModelKind(
        "nominal plant + ICODE residual network", _residual, shipped=lambda b: f"residual_{b}.json"
    ),
    "koopman": ModelKind("Koopman EDMD (discrete steps)", _koopman, shipped=lambda b: f"koopman_{b}.npz"),
    "node": ModelKind("vanilla neural ODE", _neural("node"), shipped=lambda b: f"node_{b}.json"),
    "csode": ModelKind("ControlSynth neural ODE", _neural("csode"), shipped=lambda b: f"csode_{b}.json"),
    "icode": ModelKind("ICODE latent model", _neural("icode"), shipped=lambda b: f"icode_{b}.json"),
    "file": ModelKind("any neural artifact from its file", _neural(None)),
    "untrained-residual": ModelKind(
        "untrained residual (timing only)", _untrained_residual, takes_file=False
    ),
}
MODEL_NAMES = tuple(ROLLOUT_MODELS)


def shipped_model_path(name: str, benchmark: str) -> Path | None:
    """The shipped artifact of rollout model ``name`` for ``benchmark`` (None: the model has no default)."""
    shipped = _kind(name).shipped
    return None if shipped is None else SHIPPED_MODELS_DIR / shipped(benchmark)


def load_rollout_model(
    name: str, benchmark: str, path: str | Path | None = None, plant: Any = None
) -> RolloutModel:
    """Load rollout model ``name`` of :data:`ROLLOUT_MODELS` for ``benchmark``.

    Parameters
    ----------
    path : the model file (a stem, ``.json``, ``.safetensors`` or ``.npz``); None or '': the shipped default.
    plant : the vehicle the model will drive (None: the benchmark's default plant). ``plant`` and
        ``nominal`` are this plant; a learned model recorded for other vehicle parameters is refused
        (:func:`check_vehicle`) when ``plant`` is given.
    """
    from ..plants import make_plant

    kind = _kind(name)
    file = Path(path) if path else None
    if file is not None and not kind.takes_file:
        raise ConfigError(f"model {name!r} takes no model file (got {str(path)!r})")
    if file is None and kind.takes_file:
        file = shipped_model_path(name, benchmark)
        if file is None:
            raise ConfigError(f"model {name!r} needs a model file (--model-file / model_path)")
        if not file.is_file():
            raise ArtifactError(
                f"no shipped default {name!r} model for {benchmark!r}: expected {file} (train one, "
                f"docs/training.md)"
            )
    vehicle = plant if plant is not None else make_plant(benchmark)
    model = kind.load(benchmark, file, vehicle)
    recorded_benchmark = getattr(model, "benchmark", benchmark)
    if recorded_benchmark != benchmark:
        raise ConfigError(f"{file} holds a {recorded_benchmark!r} model, expected benchmark {benchmark!r}")
    if plant is not None and file is not None:
        check_vehicle(_recorded_vehicle(model), plant, str(file))
    integrator = "euler" if callable(getattr(model, "derivative", None)) else "discrete"
    return RolloutModel(name, model, integrator, _digest(model, file), str(file) if file else name)


def check_vehicle(recorded: dict | None, plant: Any, source: str) -> None:
    """Raise :class:`ConfigError` when the vehicle parameters a model records (``plant_parameters``; None:
    the benchmark's defaults) differ from ``plant``'s, naming each field with both values."""
    from ..plants import parameter_mismatch

    mismatch = parameter_mismatch(recorded, plant)
    if mismatch:
        fields = ", ".join(f"{k}={a:g} (this node: {b:g})" for k, (a, b) in mismatch.items())
        raise ConfigError(
            f"model {source} was trained for a vehicle with {fields}: set the node's parameters to the "
            f"vehicle's, or train a model on this vehicle's data (docs/your_vehicle.md)"
        )


def _recorded_vehicle(model: Any) -> dict | None:
    """The vehicle parameters a learned model was trained for (None: the benchmark's defaults)."""
    from ..neural.residual import ResidualDynamics
    from ..plants import plant_parameters

    if isinstance(model, ResidualDynamics):  # its nominal plant carries the recorded parameters
        return plant_parameters(model.plant)
    return (getattr(model, "metadata", None) or {}).get("plant_parameters")


def _digest(model: Any, file: Path | None) -> str:
    """The sha256 of the model's weights (neural artifacts verify and record it) or of its file."""
    weights = ((getattr(model, "metadata", None) or {}).get("weights") or {}).get("sha256")
    if weights:
        return str(weights)
    return sha256_file(file) if file is not None and file.is_file() else ""


def _kind(name: str) -> ModelKind:
    if name not in ROLLOUT_MODELS:
        raise ConfigError(f"model={name!r} is unknown; expected one of {MODEL_NAMES}")
    return ROLLOUT_MODELS[name]
