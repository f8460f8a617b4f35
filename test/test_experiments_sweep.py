"""Proposition 1 sweep: nested dictionaries from one pass, monotone training residual, honest verdicts."""

import itertools
import json

import numpy as np

from cert_mppi_ros.cli.main import main
from cert_mppi_ros.data.dataset import DatasetSpec, generate_dataset
from cert_mppi_ros.experiments.sweep import SweepRow, dictionary_sweep, monotonicity


def _row(size, eps, gamma):
    return SweepRow("f", f"N={size}", size, eps, eps, 0.1, 0.9, gamma, np.isfinite(gamma))


def test_monotonicity_reports_violations():
    good = monotonicity([_row(3, 0.3, 9.0), _row(5, 0.2, 7.0), _row(8, 0.1, 7.0)])["families"]["f"]
    assert good["monotone"] and good["premise_holds"] == 3 and not good["violations"]
    bad = monotonicity([_row(3, 0.3, 5.0), _row(5, 0.2, 7.0)])["families"]["f"]
    assert not bad["monotone"] and bad["violations"] == [{"N": 3, "M": 5, "gamma_N": 5.0, "gamma_M": 7.0}]
    none = monotonicity([_row(3, 0.1, 5.0), _row(5, 0.2, 7.0)])["families"]["f"]
    assert none["premise_holds"] == 0 and not none["monotone"]  # no evidence is not a confirmation
    unstable = monotonicity([_row(3, 0.3, np.inf), _row(5, 0.2, np.inf)])["families"]["f"]
    assert unstable["vacuous"] == 1 and not unstable["monotone"]


def test_sweep_on_tiny_duffing_data(tmp_path):
    data = generate_dataset(
        DatasetSpec("duffing", 10, 4.0, seed=5, shard_size=5), tmp_path / "d", progress=False
    )
    rows, setup = dictionary_sweep(data, degrees=(1, 2, 3), rbf_counts=(0, 3, 6), progress=False)
    poly = [r for r in rows if r.family == "polynomial"]
    assert [r.size for r in poly] == [2, 5, 9]
    # nested dictionaries, same targets: the training residual cannot grow (up to the 1e-8 regularization)
    assert all(
        a.train_state_residual >= b.train_state_residual * (1 - 1e-6) for a, b in itertools.pairwise(poly)
    )
    rbf = [r for r in rows if r.family == "poly+rbf"]
    assert [r.size for r in rbf] == [9, 12, 15]
    assert setup["subject"] == "model" and setup["largest_dictionary"] == 15
    out = tmp_path / "sweep"
    assert (
        main(
            [
                "dictionary-sweep",
                "--data",
                str(data),
                "--out",
                str(out),
                "--degrees",
                "1",
                "2",
                "--rbf-counts",
                "0",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    saved = json.loads((out / "sweep.json").read_text())
    assert len(saved["rows"]) == 4 and "monotonicity" in saved
    assert (out / "sweep.png").stat().st_size > 0 and "Proposition 1" in (out / "sweep.md").read_text()
