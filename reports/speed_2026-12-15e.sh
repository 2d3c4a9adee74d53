#!/bin/bash
# Fifth speed run of 2026-12-15: only `pih eval` on the 5,000 AV2 folders, 8 rounds, old = b5a8c1e
# (/work/ref_b5a) and new = main alternating (which goes first alternates too), machine otherwise idle.
# Output: reports/speed_2026-12-15e.txt
set -u
S5=/tmp/synth5k
PY=/work/main/.venv/bin/python
[ -d /work/ref_b5a ] || git -C /work/main worktree add -f /work/ref_b5a b5a8c1e -q
if [ ! -d $S5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out $S5; fi
run() {  # tree
  cd /work/$1
  /usr/bin/time -o /tmp/speed_time.txt -f "wall %e s user %U s sys %S s" $PY -m pih.cli eval --data $S5 2>/dev/null | head -1
  echo "$1 AV2 5000: $(cat /tmp/speed_time.txt)"
}
for round in 1 2 3 4 5 6 7 8; do
  if [ $((round % 2)) -eq 1 ]; then run ref_b5a; run main; else run main; run ref_b5a; fi
done
