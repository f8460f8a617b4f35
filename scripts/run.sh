#!/usr/bin/env bash
# Set everything up, then run the main job: the full ROS 2 demo. Every node (plant, estimator, ICODE-MPPI
# controller, certificate monitor, recorder) runs as its own process over DDS on localhost; the double lane
# change with the friction drop at t = 5 s is recorded to bags/, and tracking RMSE, compute time per control
# step and the monitor's final status are printed. Extra arguments go to `cert-mppi demo`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup.sh
exec .venv/bin/cert-mppi demo "$@"
