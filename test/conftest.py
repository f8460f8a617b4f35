"""Shared pytest configuration: one torch thread per test process (the machine has 2 cores)."""

import os

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is a hard dependency, but the core tests do not need it
    pass


def _starts_ros(item) -> bool:
    return item.get_closest_marker("ros") is not None or item.path.name.startswith("test_ros_")


PARTS = ("ros", "compute")


@pytest.hookimpl(trylast=True)  # after -m / -k have deselected what they do
def pytest_collection_modifyitems(config, items):
    """``CERT_MPPI_TEST_PART=ros``: only the tests that start ROS processes (marked ``ros`` or in a
    ``test_ros_*`` file); ``compute``: only the others. ``TEST_PARTS=2 scripts/test.sh`` runs the two parts
    at once, the compute part at nice 19 (opt-in: see scripts/test.sh for what it measured)."""
    part = os.environ.get("CERT_MPPI_TEST_PART", "")
    if not part:
        return
    if part not in PARTS:
        raise pytest.UsageError(f"CERT_MPPI_TEST_PART={part!r}: expected one of {PARTS} (or unset: all)")
    keep = [item for item in items if _starts_ros(item) == (part == "ros")]
    dropped = [item for item in items if _starts_ros(item) != (part == "ros")]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
    items[:] = keep
