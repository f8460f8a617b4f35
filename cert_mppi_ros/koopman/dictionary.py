r"""Koopman dictionaries (observables) as serializable specs: monomials and Gaussian radial basis functions.

A dictionary maps a state ``x`` (n,) to a lifted state ``z = g(x)`` (N,). It is plain data
(:class:`DictionarySpec`, JSON), evaluated by the same code on numpy arrays and torch tensors.

Base variables
    ``b = [x_0 / s_0, ..., x_{n-1} / s_{n-1}, cos x_a, sin x_a (for each angle index a)]``: every state
    scaled by ``s`` (its RMS on the training data; no centering, so the map back stays linear and no
    constant observable is needed), then each angle lifted to its cosine and sine.
Features
    ``monomials``: products ``prod_i b_i^{e_i}`` for exponent vectors ``e`` over the base variables. The
    first ``n`` monomials are always the scaled states themselves, so the state is read back linearly,
    ``x = C z`` with ``C = [diag(s), 0]``. Then Gaussian RBFs
    ``exp(-||b_V - c||^2 / (2 w^2))`` over the base-variable subset ``V`` (``rbf_variables``).

There is deliberately no constant observable: ``1`` is an eigenfunction with eigenvalue 1 and would make
every identified model fail the ISS LMI. Products of angle features keep the sine exponent <= 1 (because
``sin^2 = 1 - cos^2``, higher powers would make the features linearly dependent).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from ..core.arrays import namespace
from ..core.dynamics import Array
from ..core.errors import ConfigError, ShapeError

FORMAT = "cert_mppi_ros.koopman.dictionary"
VERSION = 1
KINDS = ("polynomial", "sindy-rbf", "custom")


@dataclass(frozen=True)
class DictionarySpec:
    """A dictionary of observables; see the module docstring for the meaning of each field.

    Attributes
    ----------
    state_names : names of the n state components.
    scale : (n,) positive scales ``s`` of the states [state units].
    angles : state indices that are angles [rad], lifted as (cos, sin) base variables.
    monomials : (K, n_base) non-negative integer exponents; row i < n must be the unit vector e_i.
    rbf_variables : base-variable indices the RBFs act on (d of them).
    rbf_centers : (R, d) centres in base-variable coordinates.
    rbf_width : RBF width ``w`` in base-variable units.
    kind : 'polynomial', 'sindy-rbf' or 'custom' (informational).
    """

    state_names: tuple[str, ...]
    scale: tuple[float, ...]
    angles: tuple[int, ...] = ()
    monomials: tuple[tuple[int, ...], ...] = ()
    rbf_variables: tuple[int, ...] = ()
    rbf_centers: tuple[tuple[float, ...], ...] = ()
    rbf_width: float = 1.0
    kind: str = "custom"
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "state_names", tuple(str(s) for s in self.state_names))
        object.__setattr__(self, "scale", tuple(float(s) for s in self.scale))
        object.__setattr__(self, "angles", tuple(int(a) for a in self.angles))
        object.__setattr__(self, "monomials", tuple(tuple(int(e) for e in row) for row in self.monomials))
        object.__setattr__(self, "rbf_variables", tuple(int(v) for v in self.rbf_variables))
        object.__setattr__(
            self, "rbf_centers", tuple(tuple(float(c) for c in row) for row in self.rbf_centers)
        )
        n = len(self.state_names)
        if n == 0:
            raise ConfigError("dictionary: state_names is empty")
        if len(self.scale) != n:
            raise ConfigError(
                f"dictionary: scale has {len(self.scale)} entries, expected {n} (one per state)"
            )
        for name, s in zip(self.state_names, self.scale, strict=True):
            if not (np.isfinite(s) and s > 0):
                raise ConfigError(f"dictionary: scale of {name!r} is {s!r}; expected a finite number > 0")
        if len(set(self.angles)) != len(self.angles) or any(not 0 <= a < n for a in self.angles):
            raise ConfigError(
                f"dictionary: angles={list(self.angles)} must be distinct state indices in [0, {n})"
            )
        if self.kind not in KINDS:
            raise ConfigError(f"dictionary: kind={self.kind!r} is unknown; expected one of {KINDS}")
        nb = self.base_dim
        if len(self.monomials) < n:
            raise ConfigError(
                f"dictionary: {len(self.monomials)} monomials; the first {n} must be the states"
            )
        for i, row in enumerate(self.monomials):
            if len(row) != nb:
                raise ConfigError(
                    f"dictionary: monomial {i} has {len(row)} exponents, expected {nb} (base dim)"
                )
            if min(row) < 0 or sum(row) < 1:
                raise ConfigError(
                    f"dictionary: monomial {i} exponents {list(row)} must be >= 0 with degree >= 1"
                )
            if i < n and row != tuple(int(j == i) for j in range(nb)):
                raise ConfigError(
                    f"dictionary: monomial {i} is {list(row)}; the first {n} monomials must be the unit "
                    "vectors of the states (so the state is read back linearly)"
                )
        if len(set(self.monomials)) != len(self.monomials):
            raise ConfigError("dictionary: monomials contain a duplicate")
        if any(not 0 <= v < nb for v in self.rbf_variables) or len(set(self.rbf_variables)) != len(
            self.rbf_variables
        ):
            raise ConfigError(
                f"dictionary: rbf_variables={list(self.rbf_variables)} must be distinct base indices in [0, {nb})"
            )
        d = len(self.rbf_variables)
        for i, c in enumerate(self.rbf_centers):
            if len(c) != d:
                raise ConfigError(f"dictionary: rbf centre {i} has {len(c)} coordinates, expected {d}")
            if not np.isfinite(c).all():
                raise ConfigError(f"dictionary: rbf centre {i} is not finite: {list(c)}")
        if self.rbf_centers and d == 0:
            raise ConfigError("dictionary: rbf_centers given but rbf_variables is empty")
        if not (np.isfinite(self.rbf_width) and self.rbf_width > 0):
            raise ConfigError(f"dictionary: rbf_width={self.rbf_width!r} must be a finite number > 0")

    # ----------------------------------------------------------------------------------------- sizes
    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def base_dim(self) -> int:
        return self.state_dim + 2 * len(self.angles)

    @property
    def size(self) -> int:
        """Lifted dimension N."""
        return len(self.monomials) + len(self.rbf_centers)

    @property
    def base_names(self) -> list[str]:
        names = [f"{s}/s" for s in self.state_names]
        for a in self.angles:
            names += [f"cos({self.state_names[a]})", f"sin({self.state_names[a]})"]
        return names

    def feature_names(self) -> list[str]:
        base = self.base_names
        names = []
        for row in self.monomials:
            parts = [base[i] + (f"^{e}" if e > 1 else "") for i, e in enumerate(row) if e]
            names.append("*".join(parts))
        names += [f"rbf{j}" for j in range(len(self.rbf_centers))]
        return names

    def map_back(self) -> np.ndarray:
        """(n, N) matrix ``C`` with ``x = C z``."""
        c = np.zeros((self.state_dim, self.size))
        c[np.arange(self.state_dim), np.arange(self.state_dim)] = self.scale
        return c

    # ----------------------------------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "kind": self.kind,
            "state_names": list(self.state_names),
            "scale": list(self.scale),
            "angles": list(self.angles),
            "base_names": self.base_names,
            "monomials": [list(r) for r in self.monomials],
            "rbf_variables": list(self.rbf_variables),
            "rbf_centers": [list(c) for c in self.rbf_centers],
            "rbf_width": self.rbf_width,
            "rbf_kind": "gaussian",
            "size": self.size,
        }

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no whitespace): what :attr:`sha256` hashes."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DictionarySpec:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ConfigError(f"dictionary: format={got!r}, expected {FORMAT!r}")
        if data.get("version") != VERSION:
            raise ConfigError(f"dictionary: version={data.get('version')!r}, expected {VERSION}")
        if data.get("rbf_kind", "gaussian") != "gaussian":
            raise ConfigError(f"dictionary: rbf_kind={data.get('rbf_kind')!r}, only 'gaussian' is supported")
        try:
            spec = cls(
                state_names=tuple(data["state_names"]),
                scale=tuple(data["scale"]),
                angles=tuple(data.get("angles", ())),
                monomials=tuple(tuple(r) for r in data["monomials"]),
                rbf_variables=tuple(data.get("rbf_variables", ())),
                rbf_centers=tuple(tuple(c) for c in data.get("rbf_centers", ())),
                rbf_width=float(data.get("rbf_width", 1.0)),
                kind=data.get("kind", "custom"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"dictionary: malformed spec ({type(exc).__name__}: {exc})") from None
        if "size" in data and data["size"] != spec.size:
            raise ConfigError(
                f"dictionary: size field says {data['size']}, the spec has {spec.size} features"
            )
        return spec

    @classmethod
    def from_json(cls, text: str) -> DictionarySpec:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"dictionary: invalid JSON ({exc})") from None
        return cls.from_dict(data)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def subset(
        self, monomials: Sequence[int], rbfs: Sequence[int], kind: str | None = None
    ) -> DictionarySpec:
        """The dictionary made of the given monomial and RBF indices (the first n monomials are kept)."""
        mono = list(range(self.state_dim)) + [i for i in monomials if i >= self.state_dim]
        return DictionarySpec(
            state_names=self.state_names,
            scale=self.scale,
            angles=self.angles,
            monomials=tuple(self.monomials[i] for i in dict.fromkeys(mono)),
            rbf_variables=self.rbf_variables if rbfs else (),
            rbf_centers=tuple(self.rbf_centers[j] for j in rbfs),
            rbf_width=self.rbf_width,
            kind=kind or self.kind,
        )

    # ----------------------------------------------------------------------------------------- evaluation
    @cached_property
    def _plan(self) -> dict[str, np.ndarray]:
        """Index tables for vectorized evaluation: each monomial is a product of <= F gathered powers."""
        nb = self.base_dim
        max_deg = max((max(r) for r in self.monomials), default=1)
        width = max(sum(1 for e in r if e) for r in self.monomials)
        # flat power table column of b_i^d is 1 + (d - 1) * nb + i; column 0 holds ones
        factors = np.zeros((len(self.monomials), width), dtype=np.int64)
        for k, row in enumerate(self.monomials):
            cols = [1 + (e - 1) * nb + i for i, e in enumerate(row) if e]
            factors[k, : len(cols)] = cols
        centers = np.asarray(self.rbf_centers, dtype=float).reshape(
            len(self.rbf_centers), len(self.rbf_variables)
        )
        return {
            "max_deg": np.array(max_deg),
            "nb": np.array(nb),
            "factors": factors,
            "angles": np.asarray(self.angles, dtype=np.int64),
            "inv_scale": 1.0 / np.asarray(self.scale),
            "rbf_vars": np.asarray(self.rbf_variables, dtype=np.int64),
            "centers": centers,
            "centers_sq": (centers**2).sum(1),
        }

    def _torch_plan(self, like: Any) -> dict[str, Any]:
        key = (str(like.dtype), str(like.device))
        plan = self._cache.get(key)
        if plan is None:
            import torch

            plan = {}
            for name, value in self._plan.items():
                if value.dtype.kind == "i":
                    plan[name] = torch.as_tensor(value, device=like.device)
                else:
                    plan[name] = torch.as_tensor(value, dtype=like.dtype, device=like.device)
            self._cache[key] = plan
        return plan

    def base(self, state: Array) -> Array:
        """Base variables (B, n_base) of states (B, n)."""
        xp = namespace(state)
        plan = self._plan if xp is np else self._torch_plan(state)
        scaled = state * plan["inv_scale"]
        if not self.angles:
            return scaled
        if xp is np:
            ang = state[:, plan["angles"]]
            trig = np.stack([np.cos(ang), np.sin(ang)], -1).reshape(len(state), 2 * len(self.angles))
            return np.concatenate([scaled, trig], 1)
        ang = state.index_select(1, plan["angles"])
        trig = xp.stack([xp.cos(ang), xp.sin(ang)], -1).reshape(state.shape[0], 2 * len(self.angles))
        return xp.cat([scaled, trig], 1)

    def lift(self, state: Array) -> Array:
        """Lifted state ``z = g(x)`` of shape (B, N) for states (B, n); numpy or torch (same dtype).

        Raises :class:`ShapeError` unless ``state`` is 2-D with n columns.
        """
        if getattr(state, "ndim", None) != 2 or state.shape[-1] != self.state_dim:
            raise ShapeError(
                f"dictionary.lift: state expected shape (*, {self.state_dim}), got {tuple(getattr(state, 'shape', ()))}"
            )
        xp = namespace(state)
        is_np = xp is np
        if is_np:
            state = np.asarray(state, dtype=np.float64) if state.dtype.kind != "f" else state
        plan = self._plan if is_np else self._torch_plan(state)
        b = self.base(state)
        max_deg = int(plan["max_deg"])
        powers = [b[:, :1] * 0 + 1, b]
        for _ in range(max_deg - 1):
            powers.append(powers[-1] * b)
        factors = plan["factors"]
        if is_np:
            table = np.concatenate(powers, 1)
            feats = table[:, factors[:, 0]]
            for j in range(1, factors.shape[1]):
                feats = feats * table[:, factors[:, j]]
        else:
            table = xp.cat(powers, 1)
            feats = table.index_select(1, factors[:, 0])
            for j in range(1, factors.shape[1]):
                feats = feats * table.index_select(1, factors[:, j])
        if not self.rbf_centers:
            return feats
        v = b[:, plan["rbf_vars"]] if is_np else b.index_select(1, plan["rbf_vars"])
        sq = (v * v).sum(-1, keepdims=True) if is_np else (v * v).sum(-1, keepdim=True)
        sq = sq - 2.0 * (v @ plan["centers"].T) + plan["centers_sq"]
        sq = np.maximum(sq, 0.0) if is_np else sq.clamp_min(0.0)
        rbf = xp.exp(sq * (-0.5 / self.rbf_width**2))
        return np.concatenate([feats, rbf], 1) if is_np else xp.cat([feats, rbf], 1)


# ------------------------------------------------------------------------------------------------ builders
@dataclass(frozen=True)
class BaseVariables:
    """How a benchmark's state becomes base variables, and which of them enter nonlinear features.

    ``nonlinear`` lists base indices used in monomials of degree >= 2 and in RBFs. For the bicycle these are
    speed and the heading's cos/sin, never the positions or the raw heading: the dynamics are invariant to
    translation and rotation, and polynomials of unbounded positions would extrapolate badly.
    """

    state_names: tuple[str, ...]
    scale: tuple[float, ...]
    angles: tuple[int, ...]
    nonlinear: tuple[int, ...]

    @property
    def base_dim(self) -> int:
        return len(self.state_names) + 2 * len(self.angles)

    def sine_indices(self) -> set[int]:
        n = len(self.state_names)
        return {n + 2 * j + 1 for j in range(len(self.angles))}


def default_base(benchmark: str, scale: Sequence[float]) -> BaseVariables:
    """Base variables of ``benchmark``: its states (scaled) and the cos, sin of each angle state of its record.
    The nonlinear features are of the states that are neither a position (a vehicle's dynamics do not change
    when it is moved) nor an angle (which enters through its cos and sin): bicycle [p_x, p_y, psi, v] ->
    features in v, cos psi, sin psi; Duffing [q, q_dot] -> in q, q_dot."""
    from ..plants.benchmark import get_benchmark

    record = get_benchmark(benchmark)
    n = record.state_dim
    scale = tuple(float(s) for s in scale)
    if len(scale) != n:
        raise ConfigError(f"scale has {len(scale)} entries, expected {n} for {benchmark}")
    skipped = set(record.position_states) | set(record.angle_states)
    plain = tuple(i for i in range(n) if i not in skipped)
    trigonometric = tuple(range(n, n + 2 * len(record.angle_states)))  # cos, sin of each angle
    names = tuple(record.plant_type.state_names)
    return BaseVariables(names, scale, angles=record.angle_states, nonlinear=plain + trigonometric)


def estimate_scale(states: np.ndarray, floor: float = 1e-3) -> tuple[float, ...]:
    """RMS of each state over (..., n) samples (no centering), floored at ``floor``."""
    states = np.asarray(states, dtype=np.float64)
    flat = states.reshape(-1, states.shape[-1])
    rms = np.sqrt(np.mean(flat**2, axis=0))
    return tuple(float(max(r, floor)) for r in rms)


def candidate_monomials(base: BaseVariables, degree: int) -> list[tuple[int, ...]]:
    """The states' unit monomials, then every monomial of total degree 1..``degree`` in ``base.nonlinear``
    (sine exponents <= 1), ordered by degree; duplicates of the unit monomials are skipped."""
    if isinstance(degree, bool) or not isinstance(degree, int | np.integer) or degree < 1:
        raise ConfigError(f"degree={degree!r} must be an integer >= 1")
    nb, n = base.base_dim, len(base.state_names)
    units = [tuple(int(j == i) for j in range(nb)) for i in range(n)]
    out, seen = list(units), set(units)
    sines = base.sine_indices()
    for deg in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(base.nonlinear, deg):
            row = [0] * nb
            for i in combo:
                row[i] += 1
            if any(row[i] > 1 for i in sines):
                continue
            key = tuple(row)
            if key not in seen:
                seen.add(key)
                out.append(key)
    return out


def polynomial_dictionary(base: BaseVariables, degree: int = 3) -> DictionarySpec:
    """The degree-``degree`` polynomial baseline: states plus all monomials of the nonlinear base variables."""
    return DictionarySpec(
        state_names=base.state_names,
        scale=base.scale,
        angles=base.angles,
        monomials=tuple(candidate_monomials(base, degree)),
        kind="polynomial",
    )


def farthest_point_centers(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    """``count`` rows of ``points`` (P, d) chosen by farthest-point sampling from a seeded random start.

    The order is nested: the first r centres of a call with ``count`` are the centres of a call with r.
    """
    points = np.asarray(points, dtype=np.float64)
    if count > len(points):
        raise ConfigError(f"rbf count {count} exceeds the {len(points)} candidate points")
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(points)))]
    dist = np.sum((points - points[chosen[0]]) ** 2, 1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.sum((points - points[nxt]) ** 2, 1))
    return points[chosen]


def median_width(points: np.ndarray, seed: int, sample: int = 2000) -> float:
    """Half the median pairwise distance of (a seeded subsample of) ``points``: the RBF width heuristic."""
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    if len(points) > sample:
        points = points[rng.choice(len(points), sample, replace=False)]
    diff = points[:, None, :] - points[None, :, :]
    dist = np.sqrt((diff**2).sum(-1))[np.triu_indices(len(points), 1)]
    return float(max(0.5 * np.median(dist), 1e-6))


def stlsq(
    gram: np.ndarray, cross: np.ndarray, threshold: float, ridge: float = 1e-10, max_iter: int = 20
) -> np.ndarray:
    """Sequentially thresholded least squares (SINDy, Brunton et al. 2016) from normal equations.

    Solves ``min ||Y - Theta Xi||^2`` column by column, given ``gram = Theta^T Theta`` (L, L) and
    ``cross = Theta^T Y`` (L, t); after each solve, coefficients whose standardized size
    ``|Xi_ij| sqrt(G_ii) / sqrt(sum_i Xi_ij^2 G_ii)`` falls below ``threshold`` are zeroed and the rest refit.

    Returns
    -------
    (L, t) sparse coefficients.
    """
    gram = np.asarray(gram, dtype=np.float64)
    cross = np.asarray(cross, dtype=np.float64)
    if gram.ndim != 2 or gram.shape[0] != gram.shape[1] or cross.shape[0] != gram.shape[0]:
        raise ShapeError(f"stlsq: gram {gram.shape} and cross {cross.shape} do not agree")
    if not (np.isfinite(threshold) and threshold >= 0):
        raise ConfigError(f"sindy threshold={threshold!r} must be finite and >= 0")
    size = gram.shape[0]
    col_scale = np.sqrt(np.maximum(np.diag(gram), 1e-300))
    reg = ridge * np.mean(np.diag(gram)) * np.eye(size)
    xi = np.zeros(cross.shape)
    for t in range(cross.shape[1]):
        active = np.ones(size, dtype=bool)
        for _ in range(max_iter):
            idx = np.flatnonzero(active)
            coef = np.zeros(size)
            if len(idx):
                coef[idx] = np.linalg.solve(gram[np.ix_(idx, idx)] + reg[np.ix_(idx, idx)], cross[idx, t])
            contrib = np.abs(coef) * col_scale
            total = np.sqrt(np.sum(contrib**2))
            keep = contrib >= threshold * total if total > 0 else np.zeros(size, dtype=bool)
            if np.array_equal(keep, active):
                break
            active = keep
        xi[:, t] = coef * active
    return xi
