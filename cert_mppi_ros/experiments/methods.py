"""The compared methods: which rollout model each one gives MPPI, and which certificate it carries.

Every method runs the same MPPI (same M, T, cost, noise, seed); only the rollout model differs:

=====================  ====================================================================================
``vanilla_node``       unconstrained neural ODE (``models/node_<benchmark>``)
``koopman``            EDMD, degree-3 polynomial dictionary, no ISS check (``models/koopman_<benchmark>.npz``)
``koopman_iss``        EDMD re-identified until the ISS LMI is feasible (bicycle: ``koopman_bicycle_iss.npz``
                       at lambda = 1e-3; Duffing: the plain fit is already feasible, so it is the same model
                       as ``koopman``)
``koopman_pose``       bicycle only: the pose-frame bilinear EDMD model the estimator filters with
                       (``koopman_bicycle_pose.npz``, docs/koopman.md), exactly invariant to moving the world,
                       friction and wind in its prediction; its speed block certified ISS over the input box
``csode_icode_mppi``   the full pipeline: nominal plant + the ICODE residual (``models/residual_<benchmark>``)
=====================  ====================================================================================

Ablation variants (bicycle, :data:`ABLATIONS`): ``full`` is ``csode_icode_mppi``; ``no_icode`` rolls out
the nominal plant without the residual (no extrinsic-input compensation); ``no_iss`` is ``koopman`` (run
beside ``koopman_iss`` for Proposition 2's cost-variance ratio). The bundle loss belongs to the latent
ICODE model (eq. 5 with the encoder/decoder lifting), not to the residual, so the bundle ablation compares
that model with (``icode_latent``) and without (``no_bundle``) the bundle loss as MPPI's rollout model.
A variant whose artifact is not shipped is reported as unavailable, never faked.

Artifacts are looked up in a models directory with this layout: the package's shipped models by default,
or the directory ``cert-mppi paper`` trains at paper scale (``experiment --models DIR``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.errors import ArtifactError, ConfigError
from ..core.files import SHIPPED_MODELS_DIR


@dataclass(frozen=True)
class Method:
    """A rollout model for MPPI: ``model`` is a name of :data:`cert_mppi_ros.mppi.models.ROLLOUT_MODELS`,
    ``file`` an artifact path relative to the models directory (or None for a model that takes no file),
    ``certificate`` the Koopman ISS certificate JSON of that model (or None for no certificate)."""

    name: str
    label: str
    model: str
    file: str | None
    certificate: str | None


# the Koopman model re-identified until its ISS LMI is feasible, where the plain fit is not (Duffing's is)
ISS_MODELS = {"bicycle": "koopman_bicycle_iss.npz"}


def _methods(benchmark: str) -> dict[str, Method]:
    from ..plants.benchmark import get_benchmark

    iss = ISS_MODELS.get(benchmark, f"koopman_{benchmark}.npz")
    pose = {  # a pose frame needs a planar pose (a heading): the bicycle's
        "koopman_pose": Method(
            "koopman_pose",
            "Koopman EDMD, pose frame, bilinear (speed block ISS)",
            "koopman",
            f"koopman_{benchmark}_pose.npz",
            f"koopman_{benchmark}_pose.invariant-block.cert.json",
        )
    }
    return {
        "vanilla_node": Method(
            "vanilla_node", "Vanilla NODE (unconstrained)", "node", f"node_{benchmark}.json", None
        ),
        "koopman": Method(
            "koopman", "Koopman EDMD, world frame (uncertified)", "koopman", f"koopman_{benchmark}.npz", None
        ),
        "koopman_iss": Method(
            "koopman_iss",
            "Koopman EDMD + ISS (ridge until feasible)",
            "koopman",
            iss,
            iss.replace(".npz", ".model.cert.json"),
        ),
        **(pose if get_benchmark(benchmark).heading_state is not None else {}),
        # the rollout model (nominal plant + residual) carries the rollout-model certificate (Lipschitz
        # bounds and the prediction tube, certify/rollout_model.py) where one exists (bicycle), no LMI
        "csode_icode_mppi": Method(
            "csode_icode_mppi",
            f"Nominal {benchmark} + ICODE residual (paper: CSODE-ICODE-MPPI)",
            "residual",
            f"residual_{benchmark}.json",
            f"residual_{benchmark}.rollout.cert.json",
        ),
    }


ABLATIONS: dict[str, Method] = {
    "full": Method("full", "Full pipeline", "residual", "residual_bicycle.json", None),
    "icode_latent": Method("icode_latent", "ICODE latent (bundle)", "icode", "icode_bicycle.json", None),
    "no_bundle": Method("no_bundle", "w/o Bundle", "icode", "ablation/icode_bicycle.json", None),
    "no_icode": Method("no_icode", "w/o ICODE", "nominal", None, None),
    "no_iss": Method("no_iss", "w/o ISS", "koopman", "koopman_bicycle.npz", None),
}

METHOD_ORDER = ("vanilla_node", "koopman", "koopman_iss", "koopman_pose", "csode_icode_mppi")


def methods_of(benchmark: str) -> tuple[str, ...]:
    """The names of :data:`METHOD_ORDER` defined for ``benchmark`` (``koopman_pose`` is the bicycle's only)."""
    defined = _methods(benchmark)
    return tuple(name for name in METHOD_ORDER if name in defined)


def get_method(benchmark: str, name: str) -> Method:
    table = ABLATIONS if name in ABLATIONS and name not in _methods(benchmark) else _methods(benchmark)
    if name not in table:
        if name in METHOD_ORDER:
            raise ConfigError(
                f"method={name!r} is not defined for benchmark={benchmark!r}; it has {methods_of(benchmark)}"
            )
        raise ConfigError(f"method={name!r} is unknown; expected one of {(*METHOD_ORDER, *ABLATIONS)}")
    return table[name]


def models_dir_of(params: dict[str, Any]) -> Path:
    """The models directory named by a task's (or run's) ``params["models"]``; the shipped one if unset."""
    return Path(params["models"]) if params.get("models") else SHIPPED_MODELS_DIR


def is_available(method: Method, models_dir: Path = SHIPPED_MODELS_DIR) -> bool:
    """Whether ``models_dir`` has the method's artifact (methods without a file always are)."""
    return method.file is None or (Path(models_dir) / method.file).is_file()


def method_file(method: Method, models_dir: Path = SHIPPED_MODELS_DIR) -> Path | None:
    """Path of the method's artifact in ``models_dir`` (ArtifactError if it is not there)."""
    if method.file is None:
        return None
    path = Path(models_dir) / method.file
    if not path.is_file():
        raise ArtifactError(f"method {method.name!r}: artifact {path} does not exist")
    return path


def load_method_model(benchmark: str, method: Method, models_dir: Path = SHIPPED_MODELS_DIR) -> Any:
    """The rollout model (Continuous- or DiscreteDynamics) of ``method``, from ``models_dir``."""
    from ..mppi.models import load_rollout_model

    if method.file is None:
        return load_rollout_model(method.model, benchmark).model
    return load_rollout_model(method.model, benchmark, method_file(method, models_dir)).model


_CHECKS: dict[tuple[str, int, int], list[Any]] = {}  # this process's loaded checks, by model file


def certificate_status(
    benchmark: str, method: Method, models_dir: Path = SHIPPED_MODELS_DIR
) -> dict[str, Any]:
    """LMI status of the method's model, re-verified now: ``{"lmi": "feasible"|"infeasible"|"none", ...}``.

    The Koopman+ISS method carries an ISS certificate (``"kind": "ISS LMI"``, gamma the L2 gain), the
    pose-frame model the ISS certificate of its speed block (``"kind": "ISS speed block"``, gamma its max-norm
    ISS gain ``gain_inf``, :mod:`~..certify.invariant_block`), the full
    pipeline the rollout-model certificate of its residual where one is shipped (``"kind": "rollout"``,
    gamma = L_total [1/s], a Lipschitz bound and the prediction tube it implies, no LMI). Each is
    re-verified at every episode by the certificate monitor's own check (:func:`~..certify.checks.load_checks`,
    numpy against the loaded model), so Table I and the monitor cannot disagree about it.
    """
    if method.certificate is None or not (Path(models_dir) / method.certificate).is_file():
        return {"lmi": "none"}
    from ..certify.checks import load_checks

    model_path = method_file(method, models_dir)
    assert model_path is not None  # every method with a certificate has a file (_methods)
    key = (str(model_path), model_path.stat().st_mtime_ns, model_path.stat().st_size)
    if key not in _CHECKS:  # loaded once per process (the rollout check re-derives its bounds at load, ~3 s)
        _CHECKS[key] = load_checks(model_path)
    for check in _CHECKS[key]:
        label = _table_kind(check, method, model_path)
        if label is not None:
            result = check.verify()
            gamma = float(check.gamma) if result.ok and check.gamma is not None else float("nan")
            return {"lmi": "feasible" if result.ok else "infeasible", "kind": label, "gamma": gamma}
    raise ArtifactError(f"method {method.name!r}: no check of {method.certificate} beside {model_path}")


def _table_kind(check: Any, method: Method, model_path: Path) -> str | None:
    """Table I's name of the certificate ``check`` verifies when it is ``method``'s certificate, else None."""
    from ..certify.certificate import certificate_path

    kind = getattr(check, "kind", "")
    if kind == "rollout-model":
        return "rollout"
    if kind == "koopman-invariant-block" and str(method.certificate).endswith(".invariant-block.cert.json"):
        return "ISS speed block"
    subject = getattr(check, "subject", None)
    if subject is not None and certificate_path(model_path, subject).name == method.certificate:
        return "ISS LMI"
    return None
