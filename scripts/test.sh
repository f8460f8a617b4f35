#!/usr/bin/env bash
# Set everything up, then run the whole test suite (ruff, mypy, then pytest). Extra args go to pytest.
# TEST_PARTS=2 (opt-in) runs pytest as two processes at once: the tests that start ROS processes, in file
# order, in the foreground, and the others at nice 19 in the background (their output follows; the exit
# status is the first failing part's; CERT_MPPI_TEST_PART in test/conftest.py). Measured 2026-12-25 on the
# 2-core EPYC VM, fresh clone: 14.3 min instead of about 20, but a wall-clock fault test
# (estimator:KILL@2) saw a 1 s machine stall under the other part's load and failed, so CI (TEST_PARTS=1,
# the default) runs one process.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup.sh
.venv/bin/ruff check cert_mppi_ros test scripts
.venv/bin/mypy
parts="${TEST_PARTS:-1}"
case "$parts" in
  1) exec .venv/bin/python -m pytest -q --durations=15 "$@" test ;;
  2) ;;
  *) echo "TEST_PARTS=$parts: expected 1 or 2" >&2; exit 2 ;;
esac
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
mkdir "$scratch/ros" "$scratch/compute"
CERT_MPPI_TEST_PART=compute nice -n 19 .venv/bin/python -m pytest -q --durations=15 -p no:cacheprovider \
  --basetemp="$scratch/compute" "$@" test > "$scratch/compute.log" 2>&1 &
compute_pid=$!
set +e
CERT_MPPI_TEST_PART=ros .venv/bin/python -m pytest -q --durations=15 --basetemp="$scratch/ros" "$@" test
ros=$?
wait "$compute_pid"
compute=$?
set -e
echo
echo "== the tests without ROS processes (run alongside, at nice 19) =="
cat "$scratch/compute.log"
# 5: a part had no test to run (e.g. -m "not ros"); both empty is an error
if [ "$ros" -eq 5 ] && [ "$compute" -eq 5 ]; then exit 5; fi
for status in "$ros" "$compute"; do
  if [ "$status" -ne 0 ] && [ "$status" -ne 5 ]; then exit "$status"; fi
done
exit 0
