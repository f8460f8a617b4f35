r"""Fitting Koopman models from dataset shards: dictionary construction, streamed EDMD, evaluation.

:class:`KoopmanFitter` makes one pass over the shards (memory bounded by one chunk of trajectories),
accumulating the EDMD moments of the training and the test trajectories; afterwards :meth:`KoopmanFitter.fit`
solves for any regularization in milliseconds (the Koopman+ISS procedure re-identifies this way), and
:meth:`KoopmanFitter.evaluate` gives one-step RMSEs (from the test moments) and multi-step RMSEs (rollouts
on a subset of test trajectories).

Dictionaries (``KoopmanConfig.dictionary``):

``polynomial``
    the baseline: all monomials of degree <= ``degree`` (default 3) in the nonlinear base variables
    (bicycle: v, cos psi, sin psi; Duffing: q, q_dot), plus the states.
``sindy-rbf``
    the paper's experimental dictionary: monomials selected by sequentially thresholded least squares
    (SINDy) of the base variables' time derivatives on all monomials of degree <= ``sindy_degree`` and the
    inputs, fitted on the first shard; augmented with ``rbf_count`` Gaussian RBFs whose centres are
    farthest-point samples of the nonlinear base variables (seeded), width by the median heuristic.

Frame and structure (``KoopmanConfig.frame``, ``bilinear``; issue 15):

``frame='pose'`` (bicycle)
    every snapshot pair is lifted in the frame of an anchor pose, the state at the start of its block of
    ``anchor_steps`` samples (default 100 = 2 s at 50 Hz), so the pairs cover the relative poses a 2 s
    prediction from its initial state visits (:mod:`~cert_mppi_ros.koopman.frame`). The observables that
    depend only on the invariant states (the speed) are regressed on invariant observables and the inputs
    only: the speed does not depend on where the vehicle is, and this block is the subsystem the ISS
    certificate is about.
``bilinear=True``
    the regressors gain ``q (x) z`` and the higher input terms of ``q = [u, w, u (x) w, u^3, u (x) w^2]``
    (:func:`~cert_mppi_ros.koopman.model.input_features`; controls clipped to the
    plant's limits, as the model does), so steering enters through its products with the speed
    observables and friction and wind through theirs.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..core.errors import ConfigError, DatasetError
from ..data.dataset import Dataset, Shard
from ..plants import get_benchmark, make_plant, plant_parameters
from .dictionary import (
    DictionarySpec,
    candidate_monomials,
    default_base,
    estimate_scale,
    farthest_point_centers,
    median_width,
    polynomial_dictionary,
    stlsq,
)
from .disturbance import DisturbanceMap, default_disturbance
from .edmd import EdmdFit, Moments, fit_edmd, fit_edmd_structured, residual_covariance, residual_rms
from .frame import WORLD, PoseFrame, pose_frame
from .model import KoopmanModel, coupling_features, input_feature_dim, input_features

REFERENCE_STATES = 500  # states kept in a bag-trained model's metadata for its estimator certificate

DICTIONARIES = ("polynomial", "sindy-rbf")
FRAMES = ("world", "pose")


def primary_subject(benchmark: str) -> str:
    """The certificate subject that gates a Koopman model of ``benchmark``: 'estimator' (the lifted Kalman
    filter's error dynamics) for a plant with a position (the predictor's positions integrate, so its own
    ISS LMI is infeasible by construction), else 'model' (the predictor itself)."""
    from ..plants.benchmark import get_benchmark

    return "estimator" if get_benchmark(benchmark).position_states else "model"


EVAL_HORIZONS = (1, 10, 25, 50, 100)


@dataclass(frozen=True)
class KoopmanConfig:
    """Settings of :class:`KoopmanFitter` (see the module docstring)."""

    dictionary: str = "polynomial"
    degree: int = 3
    sindy_degree: int = 3
    sindy_threshold: float = 0.05
    rbf_count: int = 20
    rbf_width: float | None = None
    regularization: float = 1e-8
    test_fraction: float = 0.1
    max_trajectories: int | None = None
    eval_trajectories: int = 64
    eval_horizon: int = 100
    eval_stride: int = 50
    measurement_std: tuple[float, ...] | None = None
    seed: int = 0
    chunk_pairs: int = 200_000
    frame: str = "world"
    bilinear: bool = False
    anchor_steps: int = 100

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ConfigError(f"frame={self.frame!r} is unknown; expected one of {FRAMES}")
        if not isinstance(self.bilinear, bool):
            raise ConfigError(f"bilinear={self.bilinear!r} must be true or false")
        if self.dictionary not in DICTIONARIES:
            raise ConfigError(f"dictionary={self.dictionary!r} is unknown; expected one of {DICTIONARIES}")
        if self.frame == "pose" and self.dictionary != "polynomial":
            raise ConfigError(
                f"dictionary={self.dictionary!r} with frame='pose': the pose frame supports the 'polynomial' "
                "dictionary (its SINDy selection differentiates across anchor changes)"
            )
        for name in (
            "degree",
            "sindy_degree",
            "eval_trajectories",
            "eval_horizon",
            "eval_stride",
            "chunk_pairs",
            "anchor_steps",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ConfigError(f"{name}={v!r} must be an integer >= 1")
        if (
            isinstance(self.rbf_count, bool)
            or not isinstance(self.rbf_count, int | np.integer)
            or self.rbf_count < 0
        ):
            raise ConfigError(f"rbf_count={self.rbf_count!r} must be an integer >= 0")
        if not (np.isfinite(self.regularization) and self.regularization >= 0):
            raise ConfigError(f"regularization={self.regularization!r} must be finite and >= 0")
        if not (0.0 < self.test_fraction < 1.0):
            raise ConfigError(f"test_fraction={self.test_fraction!r} must be in (0, 1)")
        if self.rbf_width is not None and not (np.isfinite(self.rbf_width) and self.rbf_width > 0):
            raise ConfigError(f"rbf_width={self.rbf_width!r} must be a finite number > 0")
        if self.max_trajectories is not None and int(self.max_trajectories) < 2:
            raise ConfigError(f"max_trajectories={self.max_trajectories!r} must be >= 2")
        if int(self.seed) < 0:
            raise ConfigError(f"seed={self.seed!r} must be >= 0")


def trajectory_disturbance(dmap: DisturbanceMap, extrinsic: np.ndarray, dt: float, t0: int = 0) -> np.ndarray:
    """``w`` (S, T, p) for extrinsic (S, T, k) sampled at ``t_k = (t0 + k) dt`` (trajectories start at 0)."""
    s, t, k = extrinsic.shape
    times = np.tile((t0 + np.arange(t)) * dt, s)
    return dmap(times, extrinsic.reshape(s * t, k).astype(np.float64)).reshape(s, t, dmap.dim)


class KoopmanFitter:
    """Streams a dataset once and fits Koopman models from the accumulated moments.

    Parameters
    ----------
    data : training dataset directory.
    config : :class:`KoopmanConfig`.
    test : optional test dataset directory; without it the last ``test_fraction`` of the trajectories
        (by index) are held out.
    dictionary : use this dictionary instead of building one (its scale is kept).
    progress : show a tqdm bar over the shards.

    Attributes (after construction)
    -------------------------------
    dictionary_ : the DictionarySpec; train_moments_, test_moments_ : Moments; eval_ : Shard (test subset);
    selection_ : how the dictionary was built; timings_ : seconds per phase.
    """

    def __init__(
        self,
        data: str | Path,
        config: KoopmanConfig | None = None,
        test: str | Path | None = None,
        dictionary: DictionarySpec | None = None,
        progress: bool = True,
    ) -> None:
        self.config = config or KoopmanConfig()
        self.dataset = Dataset(data)
        self.test_dataset = Dataset(test) if test is not None else None
        self.benchmark = self.dataset.benchmark
        if self.test_dataset is not None:
            if self.test_dataset.benchmark != self.benchmark:
                raise DatasetError(
                    f"test dataset is {self.test_dataset.benchmark!r}, training dataset is {self.benchmark!r}"
                )
            if abs(self.test_dataset.dt - self.dataset.dt) > 1e-12:
                raise DatasetError(
                    f"test dt={self.test_dataset.dt} differs from training dt={self.dataset.dt}"
                )
        self.plant = make_plant(self.benchmark, self.dataset.plant_parameters)  # the vehicle's limits
        self.dt = self.dataset.dt
        self.disturbance = default_disturbance(self.benchmark)
        self.frame: PoseFrame = pose_frame(self.benchmark) if self.config.frame == "pose" else WORLD
        self.progress = progress
        total = self.dataset.trajectories
        if self.config.max_trajectories is not None:
            total = min(total, int(self.config.max_trajectories))
        self.total_ = total
        if self.test_dataset is None:
            n_test = max(1, int(round(self.config.test_fraction * total)))
            if n_test >= total:
                raise ConfigError(f"{total} trajectories leave none for training with test_fraction")
            self.train_count_ = total - n_test
        else:
            self.train_count_ = total
        self.timings_: dict[str, float] = {}
        t0 = time.perf_counter()
        first = next(self._iter_shards(self.dataset, 0, self.train_count_))
        if self.frame.is_pose:  # the scales and the dictionary are those of the anchored states
            first = Shard(self._anchored(first.states)[0], first.controls, first.extrinsic)
        self.scale_ = estimate_scale(first.states)
        self.base_ = default_base(self.benchmark, self.scale_)
        self.selection_: dict[str, Any] = {}
        if dictionary is not None:
            if dictionary.state_dim != self.plant.state_dim:
                raise ConfigError(
                    f"dictionary has {dictionary.state_dim} states; {self.benchmark} has {self.plant.state_dim}"
                )
            self.dictionary_ = dictionary
            self.selection_ = {"kind": dictionary.kind, "given": True}
        else:
            self.dictionary_ = self._build_dictionary(first)
        self.timings_["dictionary_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._accumulate()
        self.timings_["accumulate_s"] = time.perf_counter() - t0

    # ------------------------------------------------------------------------------------------ data
    def _iter_shards(self, dataset: Dataset, start: int, stop: int) -> Iterator[Shard]:
        """Shards restricted to global trajectory indices [start, stop)."""
        offset = 0
        for shard in dataset.shards():
            size = len(shard.states)
            lo, hi = max(start - offset, 0), min(stop - offset, size)
            if lo < hi:
                yield Shard(shard.states[lo:hi], shard.controls[lo:hi], shard.extrinsic[lo:hi])
            offset += size
            if offset >= stop:
                break

    def _anchored(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose frame: states (S, T+1, n) -> (x_k, x_{k+1}) (S, T, n) each, in the frame of the anchor
        ``x_a``, ``a = anchor_steps * floor(k / anchor_steps)``."""
        t = states.shape[1] - 1
        anchors = states[:, (np.arange(t) // self.config.anchor_steps) * self.config.anchor_steps]
        return (
            self.frame.to_relative(states[:, :-1], anchors),
            self.frame.to_relative(states[:, 1:], anchors),
        )

    def _lifted_pairs(
        self, dictionary: DictionarySpec, shard: Shard
    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """(z, u, w, z_next) chunks of a shard, each about ``chunk_pairs`` pairs; for a bilinear fit ``w`` is
        ``[w, q[m + p:], q (x) z]`` (:meth:`fit` splits its coefficients)."""
        s, t1, n = shard.states.shape
        t = t1 - 1
        chunk = self.config.chunk_pairs // (8 if self.config.bilinear else 1)
        per = max(1, chunk // t)
        for lo in range(0, s, per):
            states = shard.states[lo : lo + per].astype(np.float64)
            rows = len(states)
            u = shard.controls[lo : lo + per].astype(np.float64).reshape(rows * t, -1)
            w = trajectory_disturbance(self.disturbance, shard.extrinsic[lo : lo + per], self.dt).reshape(
                rows * t, -1
            )
            if self.frame.is_pose:
                before, after = self._anchored(states)
                z = dictionary.lift(before.reshape(-1, n))
                z1 = dictionary.lift(after.reshape(-1, n))
            else:
                lifted = dictionary.lift(states.reshape(-1, n)).reshape(rows, t1, -1)
                big = lifted.shape[-1]
                z, z1 = lifted[:, :-1].reshape(-1, big), lifted[:, 1:].reshape(-1, big)
            if self.config.bilinear:
                u = np.clip(u, self.plant.control_low, self.plant.control_high)
                q = input_features(u, w)
                w = np.concatenate([w, q[:, u.shape[1] + w.shape[1] :], coupling_features(q, z)], 1)
            yield z, u, w, z1

    def _moment_dims(self, spec: DictionarySpec) -> tuple[int, int, int]:
        m, p = self.plant.control_dim, self.disturbance.dim
        if not self.config.bilinear:
            return spec.size, m, p
        q = input_feature_dim(m, p)
        return spec.size, m, p + (q - m - p) + q * spec.size  # w, q[m + p:], q (x) z

    def invariant_features(self, spec: DictionarySpec | None = None) -> list[int]:
        """Pose frame: indices of the observables that depend only on the invariant states (not on the
        relative position or heading); empty in the world frame."""
        spec = spec or self.dictionary_
        if not self.frame.is_pose:
            return []
        n = spec.state_dim
        pose_base = {self.frame.x, self.frame.y, self.frame.heading}
        pose_base |= {
            n + 2 * j + k for j, a in enumerate(spec.angles) if a == self.frame.heading for k in (0, 1)
        }
        out = [i for i, row in enumerate(spec.monomials) if not any(row[b] for b in pose_base)]
        if not pose_base & set(spec.rbf_variables):
            out += [len(spec.monomials) + r for r in range(len(spec.rbf_centers))]
        return out

    def _structure(self, spec: DictionarySpec) -> list[tuple[list[int], list[int]]] | None:
        """Pose frame: the (target rows, regressor columns) blocks of the invariant observables, or None
        (an unstructured fit). The invariant block is graded by monomial degree: the speed's update is affine
        in the speed (``v+ = alpha v + beta(u, xi)``, drag linear, the inputs' effect independent of v), so
        ``(v^k)+`` depends on ``v^j`` for ``j <= k`` and the inputs couple only to ``j < k``."""
        rows = self.invariant_features(spec)
        if not rows:
            return None
        big, m, p = spec.size, self.plant.control_dim, self.disturbance.dim
        degree = {i: sum(spec.monomials[i]) for i in rows}
        blocks = []
        for row in rows:
            same_or_lower = [j for j in rows if degree[j] <= degree[row]]
            lower = [j for j in rows if degree[j] < degree[row]]
            columns = same_or_lower + list(range(big, big + m + p))
            if self.config.bilinear:
                start = big + m + p
                q = input_feature_dim(m, p)
                columns += list(range(start, start + q - m - p))
                start += q - m - p
                columns += [start + k * big + j for k in range(q) for j in lower]
            blocks.append(([row], columns))
        return blocks

    def _build_dictionary(self, first: Shard) -> DictionarySpec:
        cfg = self.config
        base = self.base_
        if cfg.dictionary == "polynomial":
            self.selection_ = {"kind": "polynomial", "degree": cfg.degree}
            return polynomial_dictionary(base, cfg.degree)
        # SINDy: regress base-variable derivatives on candidate monomials and the inputs (first shard)
        cand = DictionarySpec(
            base.state_names, base.scale, base.angles, tuple(candidate_monomials(base, cfg.sindy_degree))
        )
        n = len(base.state_names)
        s, t1, _ = first.states.shape
        states = first.states.astype(np.float64)
        feats = cand.lift(states.reshape(-1, n)).reshape(s, t1, -1)
        b = cand.base(states.reshape(-1, n)).reshape(s, t1, -1)
        targets = ((b[:, 1:] - b[:, :-1]) / self.dt).reshape(-1, b.shape[-1])
        w = trajectory_disturbance(self.disturbance, first.extrinsic, self.dt).reshape(
            -1, self.disturbance.dim
        )
        lib = np.concatenate(
            [
                feats[:, :-1].reshape(-1, feats.shape[-1]),
                first.controls.reshape(-1, self.plant.control_dim),
                w,
            ],
            1,
        )
        xi = stlsq(lib.T @ lib, lib.T @ targets, cfg.sindy_threshold)
        k = len(cand.monomials)
        used = np.flatnonzero(np.any(xi[:k] != 0, axis=1))
        selected = [int(i) for i in used if i >= n]
        names = cand.feature_names()
        nonlin = b[:, :, list(base.nonlinear)].reshape(-1, len(base.nonlinear))
        rng = np.random.default_rng(cfg.seed)
        pool = nonlin[rng.choice(len(nonlin), min(5000, len(nonlin)), replace=False)]
        centers = (
            farthest_point_centers(pool, cfg.rbf_count, cfg.seed)
            if cfg.rbf_count
            else np.zeros((0, len(base.nonlinear)))
        )
        width = cfg.rbf_width if cfg.rbf_width is not None else median_width(pool, cfg.seed)
        self.selection_ = {
            "kind": "sindy-rbf",
            "sindy_degree": cfg.sindy_degree,
            "sindy_threshold": cfg.sindy_threshold,
            "sindy_candidates": k,
            "sindy_selected": [names[i] for i in selected],
            "sindy_pairs": int(len(lib)),
            "rbf_count": cfg.rbf_count,
            "rbf_width": width,
            "rbf_variables": [base.state_names[i] if i < n else cand.base_names[i] for i in base.nonlinear],
            "seed": cfg.seed,
        }
        return DictionarySpec(
            state_names=base.state_names,
            scale=base.scale,
            angles=base.angles,
            monomials=tuple(cand.monomials[i] for i in list(range(n)) + selected),
            rbf_variables=base.nonlinear if cfg.rbf_count else (),
            rbf_centers=tuple(map(tuple, centers)),
            rbf_width=width,
            kind="sindy-rbf",
        )

    def _accumulate(self) -> None:
        spec = self.dictionary_
        dims = self._moment_dims(spec)
        self.train_moments_ = Moments(*dims)
        self.test_moments_ = Moments(*dims)
        eval_parts: list[Shard] = []
        need = self.config.eval_trajectories

        from_bags = (self.dataset.manifest.get("spec") or {}).get("source") == "bags"
        self.state_samples_: list[np.ndarray] = []

        def consume(shard: Shard, moments: Moments) -> None:
            for z, u, w, z1 in self._lifted_pairs(spec, shard):
                moments.add(z, u, w, z1)
            if from_bags:  # the reference states of its estimator certificate (a bag dataset is small)
                self.state_samples_.append(shard.states[:, ::10].reshape(-1, self.plant.state_dim))

        def keep(shard: Shard) -> None:
            nonlocal need
            if need > 0:
                eval_parts.append(Shard(*(a[:need] for a in shard)))
                need -= min(need, len(shard.states))

        sources: list[tuple[Dataset, int, int, Moments]] = [
            (self.dataset, 0, self.train_count_, self.train_moments_)
        ]
        if self.test_dataset is None:
            sources.append((self.dataset, self.train_count_, self.total_, self.test_moments_))
        else:
            sources.append((self.test_dataset, 0, self.test_dataset.trajectories, self.test_moments_))
        shards_total = sum(len(ds.manifest["shards"]) for ds in {id(s[0]): s[0] for s in sources}.values())
        bar = tqdm(
            total=shards_total, desc=f"koopman EDMD {self.benchmark}", unit="shard", disable=not self.progress
        )
        try:
            if self.test_dataset is None:
                # one pass: split each shard by global index
                offset = 0
                for shard in self.dataset.shards():
                    size = len(shard.states)
                    cut = min(max(self.train_count_ - offset, 0), size)
                    stop = min(max(self.total_ - offset, 0), size)
                    if cut > 0:
                        consume(Shard(*(a[:cut] for a in shard)), self.train_moments_)
                    if stop > cut:
                        part = Shard(*(a[cut:stop] for a in shard))
                        consume(part, self.test_moments_)
                        keep(part)
                    offset += size
                    bar.update(1)
                    if offset >= self.total_:
                        break
            else:
                for shard in self._iter_shards(self.dataset, 0, self.train_count_):
                    consume(shard, self.train_moments_)
                    bar.update(1)
                for shard in self.test_dataset.shards():
                    consume(shard, self.test_moments_)
                    keep(shard)
                    bar.update(1)
        finally:
            bar.close()
        if self.train_moments_.count == 0 or self.test_moments_.count == 0:
            raise DatasetError(
                f"need training and test pairs, got {self.train_moments_.count} and {self.test_moments_.count}"
            )
        self.eval_ = Shard(*(np.concatenate(a) for a in zip(*eval_parts, strict=True)))

    # ------------------------------------------------------------------------------------------ fitting
    def fit(
        self,
        regularization: float | None = None,
        moments: Moments | None = None,
        dictionary: DictionarySpec | None = None,
        structured: bool = True,
    ) -> KoopmanModel:
        """Fit ``z+ = A z + B u + E w`` with relative Tikhonov ``regularization`` (default: the config's)."""
        lam = self.config.regularization if regularization is None else float(regularization)
        moments = moments or self.train_moments_
        spec = dictionary or self.dictionary_
        structure = self._structure(spec) if structured and spec is self.dictionary_ else None
        if structure is None:
            fit = fit_edmd(moments, lam)
        else:
            fit = fit_edmd_structured(moments, lam, structure)
        q = residual_covariance(moments, fit)
        std = self.config.measurement_std or get_benchmark(self.benchmark).measurement_std
        if len(std) != self.plant.state_dim:
            raise ConfigError(f"measurement_std has {len(std)} entries, expected {self.plant.state_dim}")
        meta = self._metadata(fit, spec)
        if structure is not None:
            meta["invariant_features"] = [rows[0] for rows, _ in structure]
        p = self.disturbance.dim
        mp = input_feature_dim(self.plant.control_dim, p) - self.plant.control_dim - p
        bilinear = self.config.bilinear
        return KoopmanModel(
            fit.A,
            fit.B,
            fit.E[:, :p],
            spec,
            self.disturbance,
            self.dt,
            process_cov=q,
            measurement_cov=np.diag(np.asarray(std, dtype=float) ** 2),
            control_low=self.plant.control_low,
            control_high=self.plant.control_high,
            metadata=meta,
            cross=fit.E[:, p : p + mp] if bilinear else None,
            coupling=fit.E[:, p + mp :] if bilinear else None,
            frame=self.frame,
        )

    def _reference_states(self) -> list[list[float]] | None:
        """For a dataset converted from bags (no generator to simulate its distribution again): up to
        :data:`REFERENCE_STATES` states of its trajectories (every 10th, then evenly strided), which the
        lifted estimator certificate averages its noise covariance over. None for a simulated dataset (the
        estimator re-simulates its spec)."""
        if not getattr(self, "state_samples_", None):
            return None
        states = np.concatenate(self.state_samples_).astype(np.float64)
        stride = max(1, int(np.ceil(len(states) / REFERENCE_STATES)))
        return states[::stride].tolist()

    def _metadata(self, fit: EdmdFit, spec: DictionarySpec) -> dict[str, Any]:
        test = self.test_dataset
        extra = {} if (refs := self._reference_states()) is None else {"reference_states": refs}
        return {
            **extra,
            "benchmark": self.benchmark,
            "dt": self.dt,
            "state_names": list(self.plant.state_names),
            "control_names": list(self.plant.control_names),
            "extrinsic_names": list(self.plant.extrinsic_names),
            # the vehicle the data came from (bag datasets record it; simulated ones: the default plant)
            "plant_parameters": plant_parameters(self.plant),
            "disturbance": self.disturbance.describe(),
            "primary_subject": primary_subject(self.benchmark),
            "regularization": fit.regularization,
            "regularization_note": "relative Tikhonov: lambda * trace(G)/d * I added to the Gram matrix",
            "dictionary_kind": spec.kind,
            "dictionary_size": spec.size,
            "dictionary_sha256": spec.sha256,
            "selection": self.selection_
            if spec is self.dictionary_
            else {"kind": spec.kind, "subset_of": self.dictionary_.sha256},
            "train_pairs": int(self.train_moments_.count),
            "test_pairs": int(self.test_moments_.count),
            "data": {
                "path": str(self.dataset.path),
                "manifest_sha256": self.dataset.manifest_hash,
                "content_hash": self.dataset.content_hash,
                "trajectories_used": self.train_count_,
                "seed": self.dataset.manifest.get("seed"),
                "spec": self.dataset.manifest.get("spec"),
                "generated_by": _dataset_command(self.dataset),
                "test": (
                    {"held_out": f"trajectories [{self.train_count_}, {self.total_}) of the training set"}
                    if test is None
                    else {
                        "path": str(test.path),
                        "manifest_sha256": test.manifest_hash,
                        "content_hash": test.content_hash,
                        "trajectories": test.trajectories,
                        "seed": test.manifest.get("seed"),
                        "generated_by": _dataset_command(test),
                    }
                ),
            },
            "config": asdict(self.config),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": " ".join(sys.argv),
        }

    # ------------------------------------------------------------------------------------------ evaluation
    def evaluate(
        self, model: KoopmanModel, moments: Moments | None = None, multistep: bool = True
    ) -> dict[str, Any]:
        """Prediction metrics of ``model`` on the test data (state units).

        ``one_step``: RMSE per state of ``x_{k+1} - C (A g(x_k) + B u_k + E w_k)`` over all test pairs,
        and the lifted residual (RMS of ||r||, relative). ``multi_step``: RMSE per state after h steps,
        rolled out from test states every ``eval_stride`` steps, for the linear lifted recursion
        (``lifted``: what a certificate of subject 'model' is about) and for re-lifting at every step
        (``relifted``: what :meth:`KoopmanModel.step` does, hence what MPPI sees).
        """
        moments = moments or self.test_moments_
        extended = np.concatenate([model.E, model.F, model.K], 1)
        fit = EdmdFit(model.A, model.B, extended, float(model.metadata.get("regularization", 0.0)))
        stats = residual_rms(moments, fit)
        n = model.state_dim
        scale = np.asarray(model.dictionary.scale)
        per_state = (np.asarray(stats["per_feature"][:n]) * scale).tolist()
        out: dict[str, Any] = {
            "one_step": {
                "rmse": dict(zip(model.dictionary.state_names, per_state, strict=True)),
                "lifted_residual_rms": stats["norm_rms"],
                "lifted_relative_residual": stats["relative"],
                "state_residual_rms_scaled": float(
                    np.sqrt(np.sum(np.asarray(stats["per_feature"][:n]) ** 2))
                ),
            }
        }
        if multistep:
            out["multi_step"] = {
                kind: multistep_rmse(
                    model,
                    self.eval_,
                    self.dt,
                    self.config.eval_horizon,
                    self.config.eval_stride,
                    kind == "relifted",
                )
                for kind in ("lifted", "relifted")
            }
        return out


def _dataset_command(dataset: Dataset) -> str:
    """The ``cert-mppi dataset`` command that regenerates ``dataset`` bit for bit (from its manifest)."""
    import shlex

    from ..data.dataset import dataset_command

    return shlex.join(dataset_command(dataset.manifest, "DIR"))


def multistep_rmse(
    model: KoopmanModel, data: Shard, dt: float, horizon: int, stride: int, relift: bool
) -> dict[str, Any]:
    """RMSE per state after h = 1, 10, 25, 50, 100 steps (those <= horizon) of open-loop prediction."""
    states = data.states.astype(np.float64)
    s, t1, n = states.shape
    t = t1 - 1
    horizon = min(horizon, t)
    starts = np.arange(0, t - horizon + 1, stride)
    x = states[:, starts].reshape(-1, n)
    z = model.lift(x)
    sq = np.zeros((horizon, n))
    pos = np.zeros(horizon)
    position = list(get_benchmark(model.benchmark).position_states) if model.benchmark else []
    with np.errstate(over="ignore", invalid="ignore"):
        _rollout(model, data, states, starts, x, z, dt, horizon, relift, sq, pos, position)
    names = model.dictionary.state_names
    at = {}
    for hz in EVAL_HORIZONS:
        if hz <= horizon:
            row = {name: float(np.sqrt(sq[hz - 1, i])) for i, name in enumerate(names)}
            if position:  # a benchmark with a position in the plane
                row["position"] = float(np.sqrt(pos[hz - 1]))
            at[str(hz)] = row
    finite = bool(np.isfinite(sq).all())
    return {
        "horizon_steps": horizon,
        "starts_per_trajectory": len(starts),
        "trajectories": s,
        "rmse_at_step": at,
        "mean_rmse": {name: float(np.sqrt(np.mean(sq[:, i]))) for i, name in enumerate(names)},
        "finite": finite,
    }


def _rollout(
    model: KoopmanModel,
    data: Shard,
    states: np.ndarray,
    starts: np.ndarray,
    x: np.ndarray,
    z: np.ndarray,
    dt: float,
    horizon: int,
    relift: bool,
    sq: np.ndarray,
    pos: np.ndarray,
    position: list[int],
) -> None:
    s, _, n = states.shape
    x_start = x
    for h in range(horizon):
        idx = starts + h
        u = data.controls[:, idx].astype(np.float64).reshape(-1, model.control_dim)
        xi = data.extrinsic[:, idx].astype(np.float64).reshape(-1, model.extrinsic_dim)
        times = np.tile(idx * dt, s)
        if relift:
            x = model.step(times, x, u, xi, dt)
        else:
            z = model.predict_lifted(z, u, model.disturbance(times, xi))
            x = model.project(z)
            if model.frame.is_pose:
                x = model.frame.to_world(x, x_start)
        err = x - states[:, idx + 1].reshape(-1, n)
        sq[h] = np.mean(err**2, axis=0)
        pos[h] = np.mean(np.sum(err[:, position] ** 2, axis=1)) if position else np.nan
