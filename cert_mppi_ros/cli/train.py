"""``cert-mppi train MODEL ...``: offline training commands, one module per model family.

Each module in :data:`TRAINERS` has ``register(subparsers)`` like a top-level command.
"""

from __future__ import annotations

import argparse
import importlib

# model name -> module with register(subparsers). Add a line here to add a trainer.
TRAINERS: dict[str, str] = {
    **{kind: "cert_mppi_ros.cli.train_neural" for kind in ("node", "csode", "icode", "residual")},
    "koopman": "cert_mppi_ros.cli.train_koopman",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train a model from a dataset and write its artifacts")
    sub = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    for module in TRAINERS.values():
        importlib.import_module(module).register(sub)
