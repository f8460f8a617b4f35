"""The bounded CPU load of ``cert-mppi demo --cpu-hog`` (rostools.load)."""

import os
import time

import pytest

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.rostools.load import cpu_hog, default_hog_cpu


def test_the_hog_burns_its_core_and_ends_by_itself_at_its_bound():
    with cpu_hog(0.8) as report:
        time.sleep(1.6)  # the busy loop ends at 0.8 s on its own
    assert report["cpu"] == default_hog_cpu() == max(os.sched_getaffinity(0))
    assert 0.4 < report["busy_s"] < 1.3, report  # it ran (CPU time), and not for the whole 1.6 s
    assert report["wall_s"] >= 1.6


def test_the_hog_stops_when_its_context_exits():
    with cpu_hog(120.0) as report:
        time.sleep(0.5)
    assert report["wall_s"] < 10.0 and report["busy_s"] < 5.0, report


@pytest.mark.parametrize(
    ("seconds", "cpu", "field"),
    [(0.0, None, "seconds=0.0"), (float("inf"), None, "seconds=inf"), (1.0, 4096, "cpu=4096")],
)
def test_a_bad_hog_is_refused_naming_the_field(seconds, cpu, field):
    with pytest.raises(ConfigError, match=field), cpu_hog(seconds, cpu):
        pass
