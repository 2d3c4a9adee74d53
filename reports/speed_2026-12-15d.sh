#!/bin/bash
# Fourth speed run of 2026-12-15: old = b5a8c1e (start of this session, in a worktree at /work/ref_b5a),
# new = main. Old and new alternate in every round, machine otherwise idle. Output: reports/speed_2026-12-15d.txt
# Data: 5,000 synthetic scenes as AV2 folders (pih synth --n 5000 --seed 5) and their packed copy.
set -u
S5=/tmp/synth5k
P5=/tmp/packed5k
PY=/work/main/.venv/bin/python
[ -d /work/ref_b5a ] || git -C /work/main worktree add -f /work/ref_b5a b5a8c1e -q
if [ ! -d $S5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out $S5; fi
[ -d $P5 ] || $PY -m pih.cli pack --data $S5 --out $P5
run() {  # tree label data
  cd /work/$1
  /usr/bin/time -o /tmp/speed_time.txt -f "wall %e s user %U s sys %S s maxrss %M KB" $PY -m pih.cli eval --data $3 2>/dev/null | head -1
  echo "$1 $2: $(cat /tmp/speed_time.txt)"
}
for round in 1 2 3 4 5; do
  run ref_b5a "AV2 5000" $S5; run main "AV2 5000" $S5
  run ref_b5a "packed 5000" $P5; run main "packed 5000" $P5
  run ref_b5a "packed 5000, --drop-rate 0.1" "$P5 --drop-rate 0.1"; run main "packed 5000, --drop-rate 0.1" "$P5 --drop-rate 0.1"
  run ref_b5a "AV2 --limit 192 (start-up)" "$S5 --limit 192"; run main "AV2 --limit 192 (start-up)" "$S5 --limit 192"
done
for round in 1 2; do
  for tree in ref_b5a main; do
    cd /work/$tree
    $PY -m pih.cli bench --repeats 60 --json /tmp/bench_$tree.json > /dev/null 2>&1
    echo "$tree bench: $(tr -d '\n ' < /tmp/bench_$tree.json | head -c 900)"
  done
done
