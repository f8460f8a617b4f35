#!/usr/bin/env bash
# Set everything up, then run the main job: simulate both benchmarks under their default scenarios
# and write out/simulate/simulate.png.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup.sh
exec .venv/bin/cert-mppi simulate "$@"
