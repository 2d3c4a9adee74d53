#!/bin/bash
# Ninth speed run of 2026-12-15, on the machine of a later session (a different host of the same
# 2-core kind: its 1024^2 matmul ran at ~315 GFLOP/s at two threads, against ~410 in run h).
# old = 596389f (the code before runs f-h, in a worktree at /work/ref_596), new = main. Old and new
# alternate in every round (which goes first alternates too), machine otherwise idle.
# Output: reports/speed_2026-12-15i.txt (the summary at its end is computed by reports/speed_summary.py).
# Data: 5,000 synthetic scenes as AV2 folders (pih synth --n 5000 --seed 5) and their packed copy.
set -u
S5=/tmp/synth5k
P5=/tmp/packed5k
PY=/work/main/.venv/bin/python
[ -d /work/ref_596 ] || git -C /work/main worktree add -f /work/ref_596 596389f -q
if [ ! -d $S5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out $S5 > /dev/null 2>&1; fi
[ -d $P5 ] || $PY -m pih.cli pack --data $S5 --out $P5 > /dev/null 2>&1
timed() {  # tree label command...
  local tree=$1 label=$2
  shift 2
  cd /work/$tree
  /usr/bin/time -o /tmp/speed_time.txt -f "wall %e s user %U s sys %S s maxrss %M KB" "$@" > /tmp/speed_out.txt 2>/dev/null
  echo "$tree | $label | $(head -1 /tmp/speed_out.txt) | $(cat /tmp/speed_time.txt)"
}
pair() {  # round label command...
  local round=$1
  shift
  if [ $((round % 2)) -eq 1 ]; then timed ref_596 "$@"; timed main "$@"; else timed main "$@"; timed ref_596 "$@"; fi
}
for round in 1 2 3 4; do
  pair $round "eval AV2 5000" $PY -m pih.cli eval --data $S5
  pair $round "eval packed 5000" $PY -m pih.cli eval --data $P5
done
for round in 1 2 3; do
  for tree in ref_596 main; do
    cd /work/$tree
    $PY -m pih.cli bench --repeats 60 --json /tmp/bench_$tree.json > /dev/null 2>&1
    echo "$tree | bench | $(tr -d '\n ' < /tmp/bench_$tree.json)"
  done
done
