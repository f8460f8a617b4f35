"""File helpers shared by every artifact writer: content hashes and atomic replacement."""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

SHIPPED_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


def shipped_model(filename: str) -> Path:
    """The path of a model file shipped with the package (``cert_mppi_ros/models/<filename>``)."""
    return SHIPPED_MODELS_DIR / filename


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[IO[Any]], object], binary: bool = False
) -> Path:
    """Write ``path`` through ``write(handle)`` into a temporary sibling, then rename it into place.

    Readers see either the old file or the complete new one, never a partial write; the temporary file is
    removed if ``write`` raises. The new file gets the usual ``0o666 & ~umask`` permissions.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as handle:
            write(handle)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def config_dirs() -> list[Path]:
    """Where the package's YAML files are looked for, in order: ``./config``, the source tree's
    ``config/``, and (after ``colcon build``) the installed ``share/cert_mppi_ros/config``."""
    candidates = [Path("config"), Path(__file__).resolve().parents[2] / "config"]
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("cert_mppi_ros")) / "config")
    except Exception:  # not installed with colcon: no share directory
        pass
    return candidates
