"""``cert-mppi bench WHAT ...``: speed benchmarks that print numbers (never timed unit tests).

Each module in :data:`BENCHES` has ``register(subparsers)`` like a top-level command.
"""

from __future__ import annotations

import argparse
import importlib

# benchmark name -> module with register(subparsers). Add a line here to add a benchmark.
BENCHES: dict[str, str] = {
    "mppi": "cert_mppi_ros.cli.bench_mppi",
    "koopman": "cert_mppi_ros.cli.bench_koopman",
    "train": "cert_mppi_ros.cli.bench_train",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="speed benchmarks (print timings, optionally as JSON)")
    sub = parser.add_subparsers(dest="bench", metavar="WHAT", required=True)
    for module in BENCHES.values():
        importlib.import_module(module).register(sub)
