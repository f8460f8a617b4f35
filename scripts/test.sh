#!/usr/bin/env bash
# Set everything up, then run the whole test suite (ruff, mypy, then pytest). Extra args go to pytest.
# pytest runs in TEST_WORKERS processes (default 2, pytest-xdist; 0: one process): every test that starts
# ROS processes runs in one of them, in file order (test/conftest.py), the others take the rest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup.sh
.venv/bin/ruff check cert_mppi_ros test scripts
.venv/bin/mypy
workers="${TEST_WORKERS:-2}"
case "$workers" in
  ''|*[!0-9]*) echo "TEST_WORKERS=$workers: expected a number of processes (0: no xdist)" >&2; exit 2 ;;
esac
parallel=()
[ "$workers" -gt 0 ] && parallel=(-n "$workers" --dist loadgroup)
exec .venv/bin/python -m pytest -q --durations=15 "${parallel[@]}" "$@" test
