"""Command-line options shared by several subcommands (cheap imports only)."""

from __future__ import annotations

import argparse

from ..plants.benchmark import DEFAULT_HORIZON, DEFAULT_SAMPLES


def add_mppi_size_options(parser: argparse.ArgumentParser) -> None:
    """``--samples`` (MPPI rollouts M) and ``--horizon`` (T [s]), defaulting to the benchmark records'."""
    parser.add_argument(
        "--samples", type=int, default=DEFAULT_SAMPLES, help=f"MPPI rollouts M (default {DEFAULT_SAMPLES})"
    )
    parser.add_argument(
        "--horizon",
        type=float,
        default=DEFAULT_HORIZON,
        help=f"MPPI horizon T [s] (default {DEFAULT_HORIZON:g})",
    )
