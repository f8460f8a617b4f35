"""Small helpers that let one piece of maths run on numpy arrays and on torch tensors.

The plants are written once against the handful of functions in :func:`namespace`, so the simulator,
the dataset generator (numpy) and the MPPI rollouts (torch) evaluate the very same equations.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from .errors import ConfigError, NonFiniteError, ShapeError


def namespace(x: Any) -> ModuleType:
    """Return ``torch`` for a torch tensor and ``numpy`` for anything else.

    Only functions whose spelling and positional signature agree between the two are used by
    callers: ``sin cos tan tanh sqrt clip stack abs where``.
    """
    module = type(x).__module__
    if module.startswith("torch"):
        import torch

        return torch
    return np


def check_shape(name: str, array: np.ndarray, expected: tuple[int | None, ...]) -> np.ndarray:
    """Check ``array.shape`` against ``expected`` (``None`` matches any size) and return the array.

    Raises
    ------
    ShapeError
        naming ``name``, the expected and the actual shape.
    """
    shape = tuple(array.shape)
    if len(shape) != len(expected) or any(
        e is not None and e != s for e, s in zip(expected, shape, strict=False)
    ):
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {shape}")
    return array


def check_finite(name: str, array: Any) -> Any:
    """Raise :class:`NonFiniteError` naming ``name`` and the first bad index if ``array`` is not finite."""
    xp = namespace(array)
    finite = xp.isfinite(array)
    if not bool(finite.all()):
        bad = np.argwhere(~np.asarray(finite.cpu() if hasattr(finite, "cpu") else finite))[0]
        value = array[tuple(bad)]
        raise NonFiniteError(
            f"{name}: non-finite value {float(value)!r} at index {tuple(int(i) for i in bad)}"
        )
    return array


def check_range(name: str, value: float, low: float, high: float) -> float:
    """Raise :class:`ConfigError` unless ``low <= value <= high`` (and finite)."""
    if not np.isfinite(value) or not (low <= value <= high):
        raise ConfigError(f"{name}={value!r} is outside [{low}, {high}]")
    return float(value)


def check_positive(name: str, value: float) -> float:
    """Raise :class:`ConfigError` unless ``value`` is finite and > 0."""
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{name}={value!r} must be a finite number > 0")
    return float(value)
