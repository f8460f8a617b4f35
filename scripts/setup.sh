#!/usr/bin/env bash
# Create or refresh .venv with the pinned requirements and the package itself (editable).
# Idempotent: when requirements.txt and setup.py are unchanged since the last successful run,
# it only checks that the venv still imports, and returns in about a second.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"
stamp="$venv/.cert_mppi_setup_stamp"
want="$(cat requirements.txt setup.py setup.cfg | sha256sum | cut -d' ' -f1)"

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
   && "$venv/bin/python" -c "import rclpy, torch, cvxpy, cert_mppi_ros" 2>/dev/null; then
  exit 0
fi

echo "[setup] installing into $venv (first run takes a minute or two)" >&2
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r requirements.txt 2>&1 \
  | grep -v "is ignored: it is neither a file nor a directory" >&2 || true
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e . 2>&1 \
  | grep -v "is ignored: it is neither a file nor a directory" >&2 || true
"$venv/bin/python" -c "import rclpy, torch, cvxpy, cert_mppi_ros" \
  || { echo "[setup] the venv does not import rclpy/torch/cvxpy/cert_mppi_ros" >&2; exit 1; }
echo "$want" > "$stamp"
echo "[setup] done" >&2
