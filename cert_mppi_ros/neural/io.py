"""Safe weight I/O for the neural models: safetensors weights plus a JSON metadata file.

An artifact is a pair of files sharing a stem::

    residual_bicycle.json           metadata: format, model kind, architecture, training record,
                                    certificate fields, and the sha256 of the weight file
    residual_bicycle.safetensors    the tensors (no pickle, no code)

:func:`read_artifact` refuses a weight file whose sha256 differs from the one recorded in the metadata
(truncated, tampered with, or swapped for another model's), and a tensor set whose names or shapes differ
from what the metadata promises, with :class:`~cert_mppi_ros.core.errors.ArtifactError`. Loading never
executes code from the files.

The shipped defaults live in ``cert_mppi_ros/models/`` and are found with :func:`default_model_path`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from ..core.errors import ArtifactError, ConfigError
from ..core.files import SHIPPED_MODELS_DIR, sha256_file

FORMAT = "cert_mppi_ros.neural"
FORMAT_VERSION = 1
MODEL_KINDS = ("node", "csode", "icode", "residual")
_FILE_MODE = 0o644


def artifact_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Return ``(json_path, safetensors_path)`` for a stem, a ``.json`` or a ``.safetensors`` path."""
    path = Path(path)
    if path.suffix in (".json", ".safetensors"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".json"), path.with_name(path.name + ".safetensors")


def default_model_path(kind: str, benchmark: str) -> Path:
    """Metadata path of the shipped default ``{kind}_{benchmark}`` model inside the installed package.

    Raises
    ------
    ConfigError
        if ``kind`` or ``benchmark`` is unknown.
    ArtifactError
        if the package holds no such model (e.g. a source tree where it was never trained).
    """
    from ..plants import BENCHMARKS

    if kind not in MODEL_KINDS:
        raise ConfigError(f"kind={kind!r} is unknown; expected one of {MODEL_KINDS}")
    if benchmark not in BENCHMARKS:
        raise ConfigError(f"benchmark={benchmark!r} is unknown; expected one of {BENCHMARKS}")
    meta, weights = artifact_paths(SHIPPED_MODELS_DIR / f"{kind}_{benchmark}")
    if not (meta.is_file() and weights.is_file()):
        raise ArtifactError(
            f"no shipped default {kind!r} model for {benchmark!r}: expected {meta} and {weights.name} "
            f"(train one with `cert-mppi train {kind} --benchmark {benchmark} ...`)"
        )
    return meta


def write_artifact(
    path: str | os.PathLike[str], tensors: dict[str, torch.Tensor], metadata: dict[str, Any]
) -> Path:
    """Write ``tensors`` (safetensors) and ``metadata`` (JSON, plus shapes and sha256) next to each other.

    ``metadata`` must be JSON-serializable and hold a ``"model"`` kind from :data:`MODEL_KINDS`.
    The weight file is written first and the JSON last (each via a temporary file renamed into place),
    so a metadata file only ever describes a complete weight file. Returns the metadata path.
    """
    from safetensors.torch import save_file

    kind = metadata.get("model")
    if kind not in MODEL_KINDS:
        raise ConfigError(f"metadata['model']={kind!r} must be one of {MODEL_KINDS}")
    meta_path, weight_path = artifact_paths(path)
    meta_path.parent.mkdir(parents=True, exist_ok=True)
    flat = {name: t.detach().to("cpu").contiguous() for name, t in tensors.items()}
    tmp = weight_path.with_name(f".{weight_path.name}.tmp")
    # one header key: safetensors writes a multi-key header in hash order, which would make the bytes
    # (and the recorded sha256) differ between identical trainings
    save_file(flat, str(tmp), metadata={"format": f"{FORMAT}/{kind}"})
    os.chmod(tmp, _FILE_MODE)  # safetensors writes 0600; an installed model must be readable by its users
    os.replace(tmp, weight_path)
    record = dict(metadata)
    record["format"] = FORMAT
    record["format_version"] = FORMAT_VERSION
    record["weights"] = {
        "file": weight_path.name,
        "sha256": sha256_file(weight_path),
        "tensors": {name: {"shape": list(t.shape), "dtype": str(t.dtype)} for name, t in flat.items()},
    }
    tmp = meta_path.with_name(f".{meta_path.name}.tmp")
    tmp.write_text(json.dumps(record, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, meta_path)
    return meta_path


def read_metadata(path: str | os.PathLike[str], kind: str | None = None) -> dict[str, Any]:
    """Read and check an artifact's JSON metadata (format, version, and ``kind`` when given)."""
    meta_path, _ = artifact_paths(path)
    if not meta_path.is_file():
        raise ArtifactError(f"{str(meta_path)!r}: model metadata file is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{meta_path}: invalid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ArtifactError(f"{meta_path}: format={got!r}, expected {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(
            f"{meta_path}: format_version={meta.get('format_version')!r}, expected {FORMAT_VERSION}"
        )
    if kind is not None and meta.get("model") != kind:
        raise ArtifactError(f"{meta_path}: holds a {meta.get('model')!r} model, expected {kind!r}")
    if not isinstance(meta.get("weights"), dict) or "sha256" not in meta["weights"]:
        raise ArtifactError(f"{meta_path}: no 'weights' record with a sha256")
    return meta


def read_artifact(
    path: str | os.PathLike[str], kind: str | None = None
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Return ``(tensors, metadata)`` of an artifact after verifying the weight file's sha256 and shapes.

    Raises
    ------
    ArtifactError
        if either file is missing, the JSON is malformed or of another format/kind, the weight file's
        sha256 differs from the recorded one (truncated or tampered with), or the tensors differ in
        names or shapes from the record.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    meta = read_metadata(path, kind)
    meta_path, _ = artifact_paths(path)
    weight_path = meta_path.with_name(meta["weights"].get("file", ""))
    if not weight_path.is_file():
        raise ArtifactError(f"{meta_path}: weight file {str(weight_path)!r} is missing")
    actual = sha256_file(weight_path)
    if actual != meta["weights"]["sha256"]:
        raise ArtifactError(
            f"{weight_path}: sha256 {actual[:16]}... does not match {meta['weights']['sha256'][:16]}... "
            f"recorded in {meta_path.name} (the weight file is truncated, corrupt or was modified)"
        )
    try:
        tensors = load_file(str(weight_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ArtifactError(f"{weight_path}: not a readable safetensors file ({exc})") from None
    expected = meta["weights"].get("tensors", {})
    if set(expected) != set(tensors):
        raise ArtifactError(
            f"{weight_path}: tensor names {sorted(tensors)} differ from the record {sorted(expected)}"
        )
    for name, spec in expected.items():
        if list(tensors[name].shape) != list(spec["shape"]):
            raise ArtifactError(
                f"{weight_path}: tensor {name!r} has shape {list(tensors[name].shape)}, "
                f"record says {spec['shape']}"
            )
    return tensors, meta


def load_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], source: str) -> None:
    """Load ``tensors`` into ``module`` exactly (every name and shape must match), else ArtifactError."""
    own = module.state_dict()
    if set(own) != set(tensors):
        missing, extra = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
        raise ArtifactError(
            f"{source}: tensors do not fit the architecture (missing {missing}, extra {extra})"
        )
    for name, tensor in tensors.items():
        if tuple(own[name].shape) != tuple(tensor.shape):
            raise ArtifactError(
                f"{source}: tensor {name!r} has shape {tuple(tensor.shape)}, the architecture needs "
                f"{tuple(own[name].shape)}"
            )
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in tensors.items()}, strict=True)
