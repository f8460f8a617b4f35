r"""The Koopman model artifact: ``z+ = A z + B u + E w``, ``z = g(x)``, ``x = C z`` (paper eq. 6).

:class:`KoopmanModel` implements :class:`~cert_mppi_ros.core.dynamics.DiscreteDynamics`: ``step`` lifts the
state, applies one linear step and maps back, on numpy arrays or torch tensors (the torch copies of the
matrices are made once per dtype/device, and only the n rows of ``C [A B E]`` that the map back needs are
used, so a (1500, n) batch costs one (1500, N) lift and one small matmul).

``extrinsic -> w``: see :mod:`cert_mppi_ros.koopman.disturbance` (bicycle: normalized friction and wind
deviations; Duffing: ``a_w cos(1.2 t)``, which is why ``step`` takes the time). Controls are clipped to the
plant's limits before use, as the plant itself does.

File format (``.npz``, readable with ``numpy.load(path)`` and ``json.loads``; no pickle):

========================  ==============================================================================
``A`` (N, N), ``B`` (N, m), ``E`` (N, p)   the model, in the dictionary's scaled coordinates
``C`` (n, N)              map back to the state, ``x = C z`` (``C = [diag(scale), 0]``)
``Q`` (N, N)              covariance of the one-step lifted residual on the training data (process noise)
``R`` (n, n)              default measurement-noise covariance of the state measurement [state units^2]
``control_low/high`` (m,) control limits applied before the linear step
``dictionary``            JSON of :class:`~cert_mppi_ros.koopman.dictionary.DictionarySpec`
``disturbance``           JSON of :class:`~cert_mppi_ros.koopman.disturbance.DisturbanceMap`
``metadata``              JSON: benchmark, dt, names, training data hashes, regularization, RMSEs, command
``format``, ``digest``    format tag, and sha256 of all the above (detects a modified file)
========================  ==============================================================================
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..core.arrays import check_finite, check_shape
from ..core.dynamics import Array
from ..core.errors import ArtifactError, ConfigError, ShapeError
from ..core.files import atomic_write
from .dictionary import DictionarySpec
from .disturbance import DisturbanceMap

FORMAT = "cert_mppi_ros.koopman_model/1"
_ARRAYS = ("A", "B", "E", "C", "Q", "R", "control_low", "control_high")
_TEXTS = ("dictionary", "disturbance", "metadata", "format")


def _digest(arrays: dict[str, np.ndarray], texts: dict[str, str]) -> str:
    h = hashlib.sha256()
    for name in _ARRAYS:
        a = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(f"{name}|{a.shape}|".encode())
        h.update(a.tobytes())
    for name in _TEXTS:
        h.update(f"{name}|".encode())
        h.update(texts[name].encode())
    return h.hexdigest()


class KoopmanModel:
    """A lifted linear model; see the module docstring.

    Parameters
    ----------
    A, B, E : (N, N), (N, m), (N, p) float arrays.
    dictionary : the lifting ``g`` (its size must be N).
    disturbance : the map ``(time, extrinsic) -> w`` (its dim must be p).
    dt : sample period [s].
    process_cov : (N, N) residual covariance ``Q`` (default: zeros).
    measurement_cov : (n, n) measurement covariance ``R`` [state units^2] (default: identity * 1e-4).
    control_low, control_high : (m,) limits (default: unbounded).
    metadata : JSON-serializable dict (benchmark, names, data hashes, metrics, ...).
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        E: np.ndarray,
        dictionary: DictionarySpec,
        disturbance: DisturbanceMap,
        dt: float,
        process_cov: np.ndarray | None = None,
        measurement_cov: np.ndarray | None = None,
        control_low: np.ndarray | None = None,
        control_high: np.ndarray | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        A, B, E = (np.array(a, dtype=np.float64) for a in (A, B, E))
        n_lift = dictionary.size
        check_shape("KoopmanModel A", A, (n_lift, n_lift))
        m = B.shape[1] if B.ndim == 2 else -1
        check_shape("KoopmanModel B", B, (n_lift, m))
        check_shape("KoopmanModel E", E, (n_lift, disturbance.dim))
        for name, a in (("A", A), ("B", B), ("E", E)):
            check_finite(f"KoopmanModel {name}", a)
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"KoopmanModel: dt={dt!r} must be a finite number > 0")
        n = dictionary.state_dim
        self.A, self.B, self.E = A, B, E
        self.dictionary = dictionary
        self.disturbance_map = disturbance
        self.dt = float(dt)
        self.C = dictionary.map_back()
        self.Q = (
            np.zeros((n_lift, n_lift)) if process_cov is None else np.array(process_cov, dtype=np.float64)
        )
        self.R = 1e-4 * np.eye(n) if measurement_cov is None else np.array(measurement_cov, dtype=np.float64)
        check_shape("KoopmanModel process_cov", self.Q, (n_lift, n_lift))
        check_shape("KoopmanModel measurement_cov", self.R, (n, n))
        check_finite("KoopmanModel process_cov", self.Q)
        check_finite("KoopmanModel measurement_cov", self.R)
        low = np.full(m, -np.inf) if control_low is None else np.array(control_low, dtype=np.float64)
        high = np.full(m, np.inf) if control_high is None else np.array(control_high, dtype=np.float64)
        check_shape("KoopmanModel control_low", low, (m,))
        check_shape("KoopmanModel control_high", high, (m,))
        if np.any(low > high):
            raise ConfigError(
                f"KoopmanModel: control_low {low.tolist()} exceeds control_high {high.tolist()}"
            )
        self.control_low, self.control_high = low, high
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.state_dim = n
        self.control_dim = m
        self.extrinsic_dim = disturbance.extrinsic_dim
        self.disturbance_dim = disturbance.dim
        self.lifted_dim = n_lift
        # rows of the map back: x+ = (C A) z + (C B) u + (C E) w
        self._out = np.concatenate([self.C @ A, self.C @ B, self.C @ E], 1)
        self._torch: dict[tuple[str, str], tuple[Any, ...]] = {}

    # ---------------------------------------------------------------------------------------- properties
    @property
    def benchmark(self) -> str | None:
        return self.metadata.get("benchmark")

    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    # ---------------------------------------------------------------------------------------- evaluation
    def lift(self, state: Array) -> Array:
        """``z = g(x)``: (B, N) for (B, n)."""
        return self.dictionary.lift(state)

    def project(self, lifted: Array) -> Array:
        """``x = C z``: (B, n) for (B, N) (only the first n lifted coordinates are read)."""
        n = self.state_dim
        scale = self.C[np.arange(n), np.arange(n)]
        if isinstance(lifted, np.ndarray):
            return lifted[:, :n] * scale
        return lifted[:, :n] * self._tensors(lifted)[4]

    def disturbance(self, time: Array | float, extrinsic: Array) -> Array:
        """``w`` (B, p) from extrinsic (B, k) at ``time`` [s]."""
        return self.disturbance_map(time, extrinsic)

    def clip_control(self, control: Array) -> Array:
        if isinstance(control, np.ndarray):
            return np.clip(control, self.control_low, self.control_high)
        t = self._tensors(control)
        return control.clamp(t[2], t[3])

    def predict_lifted(self, lifted: Array, control: Array, disturbance: Array) -> Array:
        """One linear step ``A z + B u + E w`` (B, N) in lifted coordinates (controls are clipped)."""
        control = self.clip_control(control)
        if isinstance(lifted, np.ndarray):
            return lifted @ self.A.T + control @ self.B.T + disturbance @ self.E.T
        t = self._tensors(lifted)
        return lifted @ t[5] + control @ t[6] + disturbance @ t[7]

    def step(self, time: Array | float, state: Array, control: Array, extrinsic: Array, dt: float) -> Array:
        """``x+ = C (A g(x) + B clip(u) + E w(time, xi))``: (B, n) for state (B, n), control (B, m),
        extrinsic (B, k); numpy or torch. ``dt`` must equal the model's sample period."""
        if abs(float(dt) - self.dt) > 1e-9 * self.dt:
            raise ConfigError(
                f"KoopmanModel.step: dt={dt!r} s, but the model was identified at dt={self.dt} s"
            )
        if getattr(control, "ndim", None) != 2 or control.shape[-1] != self.control_dim:
            raise ShapeError(
                f"KoopmanModel.step: control expected shape (*, {self.control_dim}), "
                f"got {tuple(getattr(control, 'shape', ()))}"
            )
        z = self.dictionary.lift(state)
        w = self.disturbance_map(time, extrinsic)
        control = self.clip_control(control)
        if isinstance(z, np.ndarray):
            out = self._out
            n, m = self.lifted_dim, self.control_dim
            return z @ out[:, :n].T + control @ out[:, n : n + m].T + w @ out[:, n + m :].T
        t = self._tensors(z)
        return z @ t[0] + control @ t[1] + w @ t[8]

    def _tensors(self, like: Any) -> tuple[Any, ...]:
        key = (str(like.dtype), str(like.device))
        cached = self._torch.get(key)
        if cached is None:
            import torch

            def tt(a: np.ndarray) -> Any:
                return torch.as_tensor(np.ascontiguousarray(a), dtype=like.dtype, device=like.device)

            n, m = self.lifted_dim, self.control_dim
            out = self._out
            scale = self.C[np.arange(self.state_dim), np.arange(self.state_dim)]
            cached = (
                tt(out[:, :n].T),  # 0: (N, n)
                tt(out[:, n : n + m].T),  # 1: (m, n)
                tt(self.control_low),  # 2
                tt(self.control_high),  # 3
                tt(scale),  # 4
                tt(self.A.T),  # 5
                tt(self.B.T),  # 6
                tt(self.E.T),  # 7
                tt(out[:, n + m :].T),  # 8: (p, n)
            )
            self._torch[key] = cached
        return cached

    # ---------------------------------------------------------------------------------------- I/O
    def _payload(self) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        arrays = {
            "A": self.A,
            "B": self.B,
            "E": self.E,
            "C": self.C,
            "Q": self.Q,
            "R": self.R,
            "control_low": self.control_low,
            "control_high": self.control_high,
        }
        meta = dict(self.metadata)
        meta.setdefault("dt", self.dt)
        meta["dt"] = self.dt
        texts = {
            "dictionary": self.dictionary.to_json(),
            "disturbance": json.dumps(self.disturbance_map.to_dict(), sort_keys=True),
            "metadata": json.dumps(meta, sort_keys=True, default=_json_default),
            "format": FORMAT,
        }
        return arrays, texts

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` atomically (temporary file, then rename). Returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ConfigError(f"KoopmanModel.save: {str(path)!r} must end in .npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays, texts = self._payload()
        payload: dict[str, np.ndarray] = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
        payload.update({k: np.array(v) for k, v in texts.items()})
        payload["digest"] = np.array(_digest(arrays, texts))
        return atomic_write(path, lambda handle: np.savez(handle, **payload), binary=True)

    @classmethod
    def load(cls, path: str | Path) -> KoopmanModel:
        """Read a model written by :meth:`save`.

        Raises
        ------
        ArtifactError
            if the file is missing, not an npz, lacks a field, has a wrong format tag, fails its digest
            (modified), or holds inconsistent shapes / non-finite values.
        """
        path = Path(path)
        if not path.is_file():
            raise ArtifactError(f"Koopman model {str(path)!r} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in (*_ARRAYS, *_TEXTS, "digest") if k not in data.files]
                if missing:
                    raise ArtifactError(f"{path}: not a Koopman model, missing fields {missing}")
                arrays = {k: np.array(data[k], dtype=np.float64) for k in _ARRAYS}
                texts = {k: str(data[k][()]) for k in _TEXTS}
                digest = str(data["digest"][()])
        except ArtifactError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise ArtifactError(f"{path}: unreadable Koopman model ({type(exc).__name__}: {exc})") from None
        if texts["format"] != FORMAT:
            raise ArtifactError(f"{path}: format={texts['format']!r}, expected {FORMAT!r}")
        if _digest(arrays, texts) != digest:
            raise ArtifactError(
                f"{path}: content digest does not match (the file was modified or is corrupt)"
            )
        try:
            dictionary = DictionarySpec.from_json(texts["dictionary"])
            disturbance = DisturbanceMap.from_dict(json.loads(texts["disturbance"]))
            metadata = json.loads(texts["metadata"])
            model = cls(
                arrays["A"],
                arrays["B"],
                arrays["E"],
                dictionary,
                disturbance,
                dt=float(metadata["dt"]),
                process_cov=arrays["Q"],
                measurement_cov=arrays["R"],
                control_low=arrays["control_low"],
                control_high=arrays["control_high"],
                metadata=metadata,
            )
        except (ConfigError, ShapeError, ValueError, KeyError, TypeError) as exc:
            raise ArtifactError(f"{path}: inconsistent Koopman model ({exc})") from None
        if not np.array_equal(model.C, arrays["C"]):
            raise ArtifactError(f"{path}: stored map back C disagrees with the dictionary's scale")
        return model


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")
