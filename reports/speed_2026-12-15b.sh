#!/bin/bash
# Second speed run of 2026-12-15: old = 1ce7fa4 (start of this session, in a worktree at /work/old),
# new = main. Same machine state for both, machine otherwise idle. Output: reports/speed_2026-12-15b.txt
set -u
D=/work/main/runs/report_real/data/test_seed3_n2000
P=/tmp/packed_test3
PY=/work/main/.venv/bin/python
[ -d /work/old ] || git -C /work/main worktree add -f /work/old 1ce7fa4 -q
cd /work/main
rm -rf $P
/usr/bin/time -f "pih pack 2000 scenes: wall %e s user %U s" $PY -m pih.cli pack --data $D --out $P 2>&1 | grep -E "wall"
for round in 1 2 3; do
  cd /work/old
  /usr/bin/time -f "old eval (AV2 files) wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data $D 2>&1 | grep -E "wall|on 2000"
  cd /work/main
  /usr/bin/time -f "new eval (AV2 files) wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data $D --no-cache 2>&1 | grep -E "wall|on 2000"
  /usr/bin/time -f "new eval (packed) wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data $P --no-cache 2>&1 | grep -E "wall|on 2000"
done
for tree in old main; do
  cd /work/$tree
  $PY -m pih.cli bench --repeats 60 --json /tmp/bench_$tree.json > /dev/null 2>&1
  echo "$tree bench: $(cat /tmp/bench_$tree.json | tr -d '\n ' | head -c 600)"
done
# 5,000 scenes, the size issue 11 quotes (run separately, after the lines above; machine idle):
$PY -m pih.cli synth --n 5000 --seed 5 --out /tmp/synth5k
/usr/bin/time -f "pack 5000 wall %e user %U" $PY -m pih.cli pack --data /tmp/synth5k --out /tmp/packed5k 2>&1 | tail -1
for i in 1 2 3; do
  /usr/bin/time -f "packed 5000 wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data /tmp/packed5k 2>&1 | grep -E "wall|on 5000"
done
/usr/bin/time -f "AV2 5000 wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data /tmp/synth5k 2>&1 | grep -E "wall|on 5000"
