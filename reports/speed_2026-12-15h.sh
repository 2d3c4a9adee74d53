#!/bin/bash
# Eighth speed run of 2026-12-15: `pih bench` three times on main only (after the one-call linear and
# the MCG without the any_valid multiply, c8ec693 and later), machine otherwise idle.
# Output: reports/speed_2026-12-15h.txt (one line per run, then the summary of reports/speed_summary.py).
set -u
PY=/work/main/.venv/bin/python
cd /work/main
for round in 1 2 3; do
  $PY -m pih.cli bench --repeats 60 --json /tmp/bench_main.json > /dev/null 2>&1
  echo "main | bench | $(tr -d '\n ' < /tmp/bench_main.json)"
done
