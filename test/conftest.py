"""Shared pytest configuration: one torch thread per test process (the machine has 2 cores)."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is a hard dependency, but the core tests do not need it
    pass


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (``-n 2 --dist loadgroup``): every test that starts ROS processes runs in one
    worker, in file order, as without xdist (their domain ids and timing assume one ROS test at a time);
    the other worker takes the rest."""
    import pytest

    for item in items:
        if item.get_closest_marker("ros") is not None or item.path.name.startswith("test_ros_"):
            item.add_marker(pytest.mark.xdist_group("ros"))
