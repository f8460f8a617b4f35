r"""Proposition 1 (dictionary sensitivity), checked on data.

The paper claims: for dictionaries of sizes N < M with EDMD residuals eps_N >= eps_M, the optimal gains
satisfy gamma*_N >= gamma*_M. :func:`dictionary_sweep` fits nested dictionaries of growing size from one
pass over the data (all sub-dictionaries' moments are sub-blocks of the largest one's), and tabulates the
training and test residuals and gamma* of each. :func:`monotonicity` then checks, for every pair N < M
whose residuals satisfy the premise, whether the conclusion holds, and reports the violations. We report
what the data say; nothing here assumes the proposition is true.

Residual used for the premise: the one-step residual of the *state* (the first n lifted coordinates,
scaled), whose targets are the same for every dictionary, so it is comparable across sizes and, on the
training data with nested dictionaries, non-increasing by construction (up to the regularization).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..certify.certificate import check_subject, subject_system
from ..certify.hinf import exact_gain
from ..core.errors import ConfigError
from ..data.dataset import Dataset
from ..koopman.dictionary import (
    BaseVariables,
    DictionarySpec,
    candidate_monomials,
    default_base,
    estimate_scale,
    farthest_point_centers,
    median_width,
)
from ..koopman.edmd import EdmdFit, residual_rms
from ..koopman.training import KoopmanConfig, KoopmanFitter, primary_subject


@dataclass(frozen=True)
class SweepRow:
    family: str
    label: str
    size: int
    train_state_residual: float
    test_state_residual: float
    test_relative_residual: float
    spectral_radius: float
    gamma: float
    stable: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in self.__dict__.items()
        }


def _degree(row: tuple[int, ...]) -> int:
    return int(sum(row))


def build_sweep_dictionary(
    benchmark_base: BaseVariables, max_degree: int, max_rbf: int, points: np.ndarray, seed: int
) -> DictionarySpec:
    """Largest dictionary: all monomials up to ``max_degree`` then ``max_rbf`` RBFs (farthest-point order)."""
    monomials = candidate_monomials(benchmark_base, max_degree)
    centers = farthest_point_centers(points, max_rbf, seed) if max_rbf else np.zeros((0, points.shape[1]))
    return DictionarySpec(
        state_names=benchmark_base.state_names,
        scale=benchmark_base.scale,
        angles=benchmark_base.angles,
        monomials=tuple(monomials),
        rbf_variables=benchmark_base.nonlinear if max_rbf else (),
        rbf_centers=tuple(map(tuple, centers)),
        rbf_width=median_width(points, seed),
        kind="custom",
    )


def dictionary_sweep(
    data: str | Path,
    test: str | Path | None = None,
    degrees: tuple[int, ...] = (1, 2, 3, 4, 5),
    rbf_counts: tuple[int, ...] = (0, 5, 10, 20, 40, 80),
    rbf_degree: int = 3,
    regularization: float = 1e-8,
    subject: str | None = None,
    max_trajectories: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> tuple[list[SweepRow], dict[str, Any]]:
    """Fit the nested families (polynomial degree ``degrees``; degree-``rbf_degree`` polynomial plus
    ``rbf_counts`` RBFs) and return their rows and a description of the setup."""
    if not degrees and not rbf_counts:
        raise ConfigError("dictionary_sweep: give some degrees or rbf_counts")
    if any(d < 1 for d in degrees) or any(r < 0 for r in rbf_counts) or rbf_degree < 1:
        raise ConfigError(f"degrees={degrees} must be >= 1, rbf_counts={rbf_counts} >= 0, rbf_degree >= 1")
    cfg = KoopmanConfig(regularization=regularization, max_trajectories=max_trajectories, seed=seed)
    # scale, base variables and RBF candidate points from the first shard (as KoopmanFitter does)
    ds = Dataset(data)
    first = next(iter(ds.shards()))
    scale = estimate_scale(first.states)
    base = default_base(ds.benchmark, scale)
    b = DictionarySpec(base.state_names, base.scale, base.angles, tuple(candidate_monomials(base, 1))).base(
        first.states.reshape(-1, len(base.state_names)).astype(np.float64)
    )
    rng = np.random.default_rng(seed)
    pool = b[rng.choice(len(b), min(5000, len(b)), replace=False)][:, list(base.nonlinear)]
    max_deg = max([*degrees, rbf_degree if rbf_counts else 1])
    max_rbf = max(rbf_counts, default=0)
    spec = build_sweep_dictionary(base, max_deg, max_rbf, pool, seed)
    fitter = KoopmanFitter(data, cfg, test=test, dictionary=spec, progress=progress)
    subject = subject or primary_subject(fitter.benchmark)
    check_subject(subject)
    n = spec.state_dim
    k = len(spec.monomials)
    configs: list[tuple[str, str, list[int], list[int]]] = []
    for d in degrees:
        mono = [i for i in range(k) if i < n or _degree(spec.monomials[i]) <= d]
        configs.append(("polynomial", f"degree {d}", mono, []))
    if rbf_counts:
        mono = [i for i in range(k) if i < n or _degree(spec.monomials[i]) <= rbf_degree]
        for r in rbf_counts:
            configs.append(("poly+rbf", f"degree {rbf_degree} + {r} rbf", mono, list(range(r))))
    rows = []
    for family, label, mono, rbfs in configs:
        sub = spec.subset(mono, rbfs)
        feats = list(dict.fromkeys(list(range(n)) + [i for i in mono if i >= n])) + [k + j for j in rbfs]
        train_m = fitter.train_moments_.subset(feats)
        test_m = fitter.test_moments_.subset(feats)
        model = fitter.fit(regularization, moments=train_m, dictionary=sub)
        fit = EdmdFit(model.A, model.B, model.E, regularization)
        tr, te = residual_rms(train_m, fit), residual_rms(test_m, fit)
        system = subject_system(model, subject)
        gain = exact_gain(system.A, system.E)
        rows.append(
            SweepRow(
                family,
                label,
                sub.size,
                float(np.sqrt(np.sum(np.asarray(tr["per_feature"][:n]) ** 2))),
                float(np.sqrt(np.sum(np.asarray(te["per_feature"][:n]) ** 2))),
                float(te["relative"]),
                gain.spectral_radius,
                gain.gamma,
                gain.stable,
            )
        )
    setup = {
        "benchmark": fitter.benchmark,
        "subject": subject,
        "regularization": regularization,
        "train_pairs": fitter.train_moments_.count,
        "test_pairs": fitter.test_moments_.count,
        "largest_dictionary": spec.size,
        "rbf_width": spec.rbf_width,
        "data_manifest_sha256": fitter.dataset.manifest_hash,
        "seed": seed,
    }
    return rows, setup


def monotonicity(rows: list[SweepRow], residual: str = "train_state_residual") -> dict[str, Any]:
    """Within each family, for all pairs N < M with ``eps_N >= eps_M``: does ``gamma_N >= gamma_M`` hold?

    Pairs where both gains are infinite (both models unstable) are counted as ``vacuous``, not as holding;
    ``monotone`` needs at least one informative pair and no violation.
    """
    out: dict[str, Any] = {"residual": residual, "families": {}}
    for family in dict.fromkeys(r.family for r in rows):
        fam = sorted((r for r in rows if r.family == family), key=lambda r: r.size)
        pairs = premise = holds = vacuous = 0
        violations = []
        for a, b in itertools.combinations(fam, 2):
            if a.size >= b.size:
                continue
            pairs += 1
            if getattr(a, residual) >= getattr(b, residual):
                premise += 1
                ga, gb = a.gamma, b.gamma
                if not np.isfinite(ga) and not np.isfinite(gb):
                    vacuous += 1
                elif ga >= gb:
                    holds += 1
                else:
                    violations.append({"N": a.size, "M": b.size, "gamma_N": ga, "gamma_M": gb})
        out["families"][family] = {
            "pairs": pairs,
            "premise_holds": premise,
            "conclusion_holds": holds,
            "vacuous": vacuous,
            "violations": violations,
            "monotone": holds > 0 and not violations,
        }
    return out
