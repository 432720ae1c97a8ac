#!/usr/bin/env bash
# The whole test suite with two CPU-bound processes beside it (issue: a suite that holds under load).
#   bash benchmarks/suite_under_load.sh [pytest args...]
# Prints the suite's result and its wall time; the hogs are killed however the suite ends.
set -uo pipefail
cd "$(dirname "$0")/.."
python -c 'while True: pass' & HOG1=$!
python -c 'while True: pass' & HOG2=$!
trap 'kill $HOG1 $HOG2 2>/dev/null' EXIT
echo "two CPU hogs running: pids $HOG1 $HOG2; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
start=$(date +%s)
python -m pytest -q -n 2 --dist loadfile -m "not serial" "$@" && python -m pytest -q -m serial "$@"   # as CI (.ci/run)
rc=$?
echo "suite exit code $rc after $(( $(date +%s) - start )) s beside two CPU hogs; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
exit $rc
