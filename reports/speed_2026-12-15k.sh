#!/bin/bash
# Eleventh speed run of 2026-12-15 (the machine of runs i and j): one full fill of the 25,000-scene
# table (hard links to the 5,000 synthetic AV2 folders of pih synth --n 5000 --seed 5, as in run j)
# in the viewer's process (--table-workers 0) and by the worker processes, machine otherwise idle.
# Output: reports/speed_2026-12-15k.txt (the summary at its end is computed by reports/speed_summary.py).
set -u
S5=/tmp/synth5k
PY=/work/main/.venv/bin/python
cd /work/main
if [ ! -d $S5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out $S5 > /dev/null 2>&1; fi
if [ ! -d /tmp/big25k ]; then for j in 0 1 2 3 4; do mkdir -p /tmp/big25k/copy$j; cp -al $S5/. /tmp/big25k/copy$j/; done; fi
echo "main | startup full fill workers=default | $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 160 --no-results-cache 2>/dev/null | tr -d '\n ')"
echo "main | startup full fill workers=0 | $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 280 --no-results-cache --table-workers 0 2>/dev/null | tr -d '\n ')"
