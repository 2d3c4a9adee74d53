#!/bin/bash
# Twelfth speed run of 2026-12-15 (the machine of runs i-k): the viewer's start on the 25,000-scene
# folder (hard links to pih synth --n 5000 --seed 5, as in run j) with a cold page cache (dropped
# before each cold run: sync; echo 3 > /proc/sys/vm/drop_caches, as root) and then warm; old = the
# commit before the threaded folder listing (a worktree at /work/ref_walk), new = main, alternating.
# Output: reports/speed_2026-12-15l.txt (the summary at its end is computed by reports/speed_summary.py).
set -u
S5=/tmp/synth5k
PY=/work/main/.venv/bin/python
cd /work/main
[ -d /work/ref_walk ] || git -C /work/main worktree add -f /work/ref_walk d73986a -q
if [ ! -d $S5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out $S5 > /dev/null 2>&1; fi
if [ ! -d /tmp/big25k ]; then for j in 0 1 2 3 4; do mkdir -p /tmp/big25k/copy$j; cp -al $S5/. /tmp/big25k/copy$j/; done; fi
for round in 1 2 3; do
  for tree in ref_walk main; do
    cd /work/$tree
    sync; echo 3 > /proc/sys/vm/drop_caches
    echo "$tree | startup cold $tree | $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 1 --no-results-cache 2>/dev/null | tr -d '\n ')"
    echo "$tree | startup warm $tree | $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 1 --no-results-cache 2>/dev/null | tr -d '\n ')"
  done
done
