r"""The ICODE residual used inside MPPI (paper Section IV-A): nominal plant + continuous-time residual.

The rollout model is

.. math::

    \dot x = f(t, x, u, \xi_{\mathrm{nom}}) + R\bigl(x,\;
        \textstyle\sum_j s_j(\xi)\, N_j\, [\phi(x, u); 1] + W_3\,\sigma(W_2\,\sigma(W_1 [\phi; s] + b_1) + b_2)
    \bigr)

where ``f`` is the SAME plant code (:mod:`cert_mppi_ros.plants`) evaluated at a fixed nominal extrinsic input
``xi_nom``, ``phi`` and ``s`` are the invariant state/control and extrinsic features of
:mod:`~cert_mppi_ros.neural.features`, and ``R`` maps the body-frame output back to ``dx/dt`` (a rotation by
the heading for the bicycle). The bilinear term ``sum_j s_j N_j [phi; 1]`` is the ICODE coupling of eq. (5)
(xi as an explicit input modulating the vector field); the MLP (at most 2 hidden layers of 32 ``tanh``
units) is ``g_theta``. Because the true xi is an input, the residual corrects the nominal model when the
friction drops or the wind rises, which is what MPPI needs.

Nominal extrinsic inputs (documented defaults): bicycle ``mu = 0.9, wind = 0`` (dry road, calm);
Duffing ``a_w = 0`` (undisturbed).

Everything is batched: one call evaluates (B, n) states with no Python loop over samples.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..core.dynamics import Array
from ..core.errors import ArtifactError, ConfigError, ShapeError
from ..plants import (  # NOMINAL_EXTRINSIC re-exported by neural
    NOMINAL_EXTRINSIC,
    Plant,
    make_plant,
    parameter_mismatch,
    plant_parameters,
)
from .features import Frame, make_frame
from .io import default_model_path, read_artifact, write_artifact
from .rollout import ContinuousRolloutMixin

# Output scale of the residual (units of the frame's output): the network works in O(1) numbers.
OUTPUT_SCALE: dict[str, tuple[float, ...]] = {"bicycle": (0.5, 0.5, 5.0, 5.0), "duffing": (0.5, 1.0)}
MAX_HIDDEN_LAYERS = 2
MAX_HIDDEN_WIDTH = 32


class ResidualNet(nn.Module):
    """Continuous-time ICODE residual ``r(t, x, u, xi)`` of one benchmark, shape (B, n).

    Parameters
    ----------
    benchmark : 'bicycle' or 'duffing'
    hidden : widths of the hidden ``tanh`` layers of ``g_theta`` (at most 2 layers of at most 32 units;
        empty for a purely bilinear residual)
    seed : seed of the weight initialization (the same seed gives bit-identical weights)
    init_scale : standard deviation of the output layer and of the N_j at initialization (small, so an
        untrained residual is a small perturbation of the nominal model)
    plant_parameters : the nominal plant's parameters (the vehicle's wheelbase and limits; fields of
        :class:`~cert_mppi_ros.plants.BicycleParams`), None for the defaults; they set the features' control
        limits and are recorded in the artifact
    """

    def __init__(
        self,
        benchmark: str,
        hidden: Sequence[int] = (16, 16),
        seed: int = 0,
        init_scale: float = 1e-2,
        plant_parameters: Mapping[str, float] | None = None,
    ) -> None:
        super().__init__()
        hidden = tuple(int(h) for h in hidden)
        if len(hidden) > MAX_HIDDEN_LAYERS or any(h < 1 or h > MAX_HIDDEN_WIDTH for h in hidden):
            raise ConfigError(
                f"hidden={hidden!r}: the MPPI residual allows at most {MAX_HIDDEN_LAYERS} hidden layers of "
                f"1..{MAX_HIDDEN_WIDTH} units"
            )
        if not (np.isfinite(init_scale) and init_scale >= 0):
            raise ConfigError(f"init_scale={init_scale!r} must be finite and >= 0")
        self.benchmark = benchmark
        self.plant: Plant = make_plant(benchmark, plant_parameters)
        self.frame: Frame = make_frame(self.plant)
        self.hidden = hidden
        self.seed = int(seed)
        self.init_scale = float(init_scale)
        p, q, n = self.frame.feature_dim, self.frame.extrinsic_feature_dim, self.frame.state_dim
        generator = torch.Generator().manual_seed(self.seed)
        widths = (p + q, *hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.out = nn.Linear(widths[-1], n)
        # ICODE coupling: N_j = [weight_j, bias_j] (n, p + 1) for each extrinsic feature j, acting on [phi; 1].
        self.coupling = nn.Linear(p, q * n)
        with torch.no_grad():
            for layer in self.layers:
                bound = 1.0 / np.sqrt(layer.in_features)
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)
            self.out.weight.normal_(0.0, self.init_scale, generator=generator)
            self.out.bias.zero_()
            self.coupling.weight.normal_(0.0, self.init_scale, generator=generator)
            self.coupling.bias.normal_(0.0, self.init_scale, generator=generator)
        self.register_buffer("scale", torch.tensor(OUTPUT_SCALE[benchmark], dtype=torch.float32))

    @property
    def state_dim(self) -> int:
        return self.frame.state_dim

    def interaction_matrices(self) -> torch.Tensor:
        """The ICODE matrices ``N_j`` as a (q, n, p + 1) tensor (before the output scale and frame)."""
        q, p = self.frame.extrinsic_feature_dim, self.frame.feature_dim
        n = self.frame.state_dim
        weight = self.coupling.weight.detach().reshape(q, n, p)
        return torch.cat([weight, self.coupling.bias.detach().reshape(q, n, 1)], -1)

    def forward(
        self, time: torch.Tensor | float, state: torch.Tensor, control: torch.Tensor, extrinsic: torch.Tensor
    ) -> torch.Tensor:
        """Residual ``dx/dt`` correction (B, n) for state (B, n), control (B, m), extrinsic (B, k)."""
        phi = self.frame.inputs(state, control)
        s = self.frame.extrinsic_features(time, extrinsic)
        h = torch.cat([phi, s], -1)
        for layer in self.layers:
            h = torch.tanh(layer(h))
        coupled = self.coupling(phi).unflatten(-1, (s.shape[-1], -1))  # (B, q, n): N_j [phi; 1]
        bilinear = (s.unsqueeze(-1) * coupled).sum(-2)
        out = (self.out(h) + bilinear) * self.scale
        return self.frame.to_derivative(state, out)


class ResidualDynamics(ContinuousRolloutMixin):
    """Nominal plant at ``nominal_extrinsic`` plus a :class:`ResidualNet`; a ``ContinuousDynamics``.

    ``derivative(time, state, control, extrinsic) = plant.derivative(time, state, control, xi_nom)
    + net(time, state, control, extrinsic)`` with the TRUE extrinsic input going to the network only.

    Torch tensors are evaluated as given (autograd is the caller's choice: wrap MPPI rollouts in
    ``torch.no_grad()``); numpy arrays are converted, evaluated without gradients and returned as numpy.
    The network runs in its own dtype (float32 by default) and the result is cast to the state's dtype.

    Parameters
    ----------
    plant : the benchmark plant whose code gives the nominal model
    net : the residual network of the same benchmark
    nominal_extrinsic : (k,) nominal xi; defaults to :data:`NOMINAL_EXTRINSIC` of the benchmark
    metadata : the artifact's metadata when loaded from disk (training record, metrics)
    """

    def __init__(
        self,
        plant: Plant,
        net: ResidualNet,
        nominal_extrinsic: Sequence[float] | np.ndarray | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        if getattr(plant, "name", None) != net.benchmark:
            raise ConfigError(
                f"plant {getattr(plant, 'name', type(plant).__name__)!r} does not match the residual network's "
                f"benchmark {net.benchmark!r}"
            )
        mismatch = parameter_mismatch(plant_parameters(net.plant), plant)
        if mismatch:
            raise ConfigError(
                f"the nominal plant's parameters differ from the residual network's: {_describe(mismatch)}"
            )
        if nominal_extrinsic is None:
            nominal_extrinsic = NOMINAL_EXTRINSIC[net.benchmark]
        nominal = np.asarray(nominal_extrinsic, dtype=float).reshape(-1)
        if nominal.shape != (plant.extrinsic_dim,) or not np.isfinite(nominal).all():
            raise ShapeError(
                f"nominal_extrinsic: expected {plant.extrinsic_dim} finite values, got {nominal.tolist()}"
            )
        self.plant = plant
        self.net = net
        self.nominal_extrinsic = nominal
        self.metadata = metadata or {}
        self.state_dim = plant.state_dim
        self.control_dim = plant.control_dim
        self.extrinsic_dim = plant.extrinsic_dim
        self._nominal_cache: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}
        self._net_dtype = next(net.parameters()).dtype

    def _nominal(self, like: torch.Tensor) -> torch.Tensor:
        key = (like.dtype, like.device)
        if key not in self._nominal_cache:
            self._nominal_cache[key] = torch.as_tensor(
                self.nominal_extrinsic, dtype=like.dtype, device=like.device
            )
        return self._nominal_cache[key]

    def to(self, device: torch.device | str) -> ResidualDynamics:
        """Move the network to ``device`` (e.g. 'cuda'); returns ``self``."""
        self.net.to(device)
        return self

    def nominal_derivative(self, time: Array | float, state: Array, control: Array) -> Array:
        """``dx/dt`` of the nominal plant alone (B, n)."""
        if isinstance(state, torch.Tensor):
            xi = self._nominal(state).expand(state.shape[:-1] + (self.extrinsic_dim,))
        else:
            xi = np.broadcast_to(self.nominal_extrinsic, np.shape(state)[:-1] + (self.extrinsic_dim,))
        return self.plant.derivative(time, state, control, xi)

    def residual(self, time: Array | float, state: Array, control: Array, extrinsic: Array) -> Array:
        """The network's correction alone (B, n)."""
        if not isinstance(state, torch.Tensor):
            with torch.no_grad():
                out = self.residual(
                    _as_tensor(time, self._net_dtype),
                    torch.as_tensor(np.asarray(state), dtype=self._net_dtype),
                    torch.as_tensor(np.asarray(control), dtype=self._net_dtype),
                    torch.as_tensor(np.asarray(extrinsic), dtype=self._net_dtype),
                )
            return out.numpy().astype(np.asarray(state).dtype, copy=False)
        dt = self._net_dtype
        if state.dtype != dt:
            t = time.to(dt) if isinstance(time, torch.Tensor) else time
            return self.net(t, state.to(dt), control.to(dt), extrinsic.to(dt)).to(state.dtype)
        return self.net(time, state, control, extrinsic)

    def derivative(self, time: Array | float, state: Array, control: Array, extrinsic: Array) -> Array:
        """``dx/dt`` (B, n) for time (B,) or scalar [s], state (B, n), control (B, m), extrinsic (B, k)."""
        return self.nominal_derivative(time, state, control) + self.residual(time, state, control, extrinsic)

    def architecture(self) -> dict[str, Any]:
        return residual_metadata(self.net, self.nominal_extrinsic)["architecture"]


def _describe(mismatch: dict[str, tuple[float, float]]) -> str:
    return ", ".join(f"{k} {a:g} (network) vs {b:g} (plant)" for k, (a, b) in mismatch.items())


def _as_tensor(time: Array | float, dtype: torch.dtype) -> torch.Tensor | float:
    if isinstance(time, int | float):
        return float(time)
    return torch.as_tensor(np.asarray(time), dtype=dtype)


def residual_metadata(net: ResidualNet, nominal_extrinsic: np.ndarray) -> dict[str, Any]:
    """The architecture part of a residual artifact's metadata."""
    return {
        "model": "residual",
        "benchmark": net.benchmark,
        "architecture": {
            "hidden": list(net.hidden),
            "seed": net.seed,
            "init_scale": net.init_scale,
            "activation": "tanh",
            "output_scale": list(OUTPUT_SCALE[net.benchmark]),
            "feature_dim": net.frame.feature_dim,
            "extrinsic_feature_dim": net.frame.extrinsic_feature_dim,
        },
        "nominal_extrinsic": [float(v) for v in nominal_extrinsic],
        # the vehicle it was trained for: the nominal plant's parameters (wheelbase, limits, ...)
        "plant_parameters": plant_parameters(net.plant),
    }


def save_residual(
    path: str | os.PathLike[str], model: ResidualDynamics, extra: dict[str, Any] | None = None
) -> Path:
    """Write ``model`` as ``{stem}.safetensors`` + ``{stem}.json``; ``extra`` (training record, metrics,
    command) is merged into the metadata. Returns the metadata path."""
    meta = residual_metadata(model.net, model.nominal_extrinsic)
    for key, value in (extra or {}).items():
        if key in meta:
            raise ConfigError(f"extra metadata key {key!r} would overwrite the architecture record")
        meta[key] = value
    return write_artifact(path, model.net.state_dict(), meta)


def load_residual(
    path: str | os.PathLike[str] | None = None, benchmark: str | None = None
) -> ResidualDynamics:
    """Load a residual artifact (a stem, ``.json`` or ``.safetensors`` path), verifying its sha256.

    With ``path=None``, loads the shipped default of ``benchmark`` (see :func:`default_residual_path`).
    The nominal plant gets the parameters the artifact records (``plant_parameters``: the vehicle it was
    trained for; an artifact without the record was trained on the default plant).

    Raises
    ------
    ArtifactError
        if the files are missing, tampered with, truncated or do not fit the recorded architecture.
    """
    from .io import load_state

    if path is None:
        if benchmark is None:
            raise ConfigError("load_residual: give a path or a benchmark for the shipped default")
        path = default_model_path("residual", benchmark)
    tensors, meta = read_artifact(path, kind="residual")
    try:
        arch = meta["architecture"]
        net = ResidualNet(
            meta["benchmark"],
            hidden=arch["hidden"],
            seed=arch["seed"],
            init_scale=arch["init_scale"],
            plant_parameters=meta.get("plant_parameters"),  # absent in older artifacts: the defaults
        )
        nominal = meta["nominal_extrinsic"]
    except (KeyError, TypeError, ConfigError) as exc:
        raise ArtifactError(f"{path}: the residual metadata is incomplete or invalid ({exc})") from None
    if benchmark is not None and meta["benchmark"] != benchmark:
        raise ArtifactError(f"{path}: holds a {meta['benchmark']!r} residual, expected {benchmark!r}")
    if list(OUTPUT_SCALE[net.benchmark]) != list(arch.get("output_scale", [])):
        raise ArtifactError(f"{path}: output_scale {arch.get('output_scale')} differs from this code's")
    load_state(net, tensors, str(path))
    net.eval()
    return ResidualDynamics(net.plant, net, nominal, metadata=meta)


def default_residual_path(benchmark: str) -> Path:
    """Metadata path of the shipped default residual of ``benchmark``."""
    return default_model_path("residual", benchmark)
