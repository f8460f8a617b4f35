#!/usr/bin/env bash
# Set everything up, then run the whole test suite (ruff, mypy, then pytest). Extra args go to pytest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup.sh
.venv/bin/ruff check cert_mppi_ros test scripts
.venv/bin/mypy
exec .venv/bin/python -m pytest -q --durations=15 "$@" test
