#!/bin/bash
# Third speed run of 2026-12-15: old = a505cc7 (start of this session, in a worktree at /work/ref_net),
# new = main. Old and new alternate in every round, machine otherwise idle. Output: reports/speed_2026-12-15c.txt
# Data: the 2,000-scene synthetic test set (AV2 folders) and its packed copy; 5,000 new synthetic scenes packed.
set -u
D=/work/main/runs/report_real/data/test_seed3_n2000
P=/tmp/packed_test3
P5=/tmp/packed5k
PY=/work/main/.venv/bin/python
[ -d /work/ref_net ] || git -C /work/main worktree add -f /work/ref_net a505cc7 -q
[ -d $P ] || $PY -m pih.cli pack --data $D --out $P
if [ ! -d $P5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out /tmp/synth5k && $PY -m pih.cli pack --data /tmp/synth5k --out $P5; fi
run() {  # tree label data
  cd /work/$1
  /usr/bin/time -o /tmp/speed_time.txt -f "wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data $3 2>/dev/null | head -1
  echo "$1 $2: $(cat /tmp/speed_time.txt)"
}
for round in 1 2 3; do
  run ref_net "AV2 2000" $D; run main "AV2 2000" $D
  run ref_net "packed 2000" $P; run main "packed 2000" $P
  run ref_net "packed 5000" $P5; run main "packed 5000" $P5
  run ref_net "packed --limit 64" "$P --limit 64"; run main "packed --limit 64" "$P --limit 64"
done
for round in 1 2; do
  for tree in ref_net main; do
    cd /work/$tree
    $PY -m pih.cli bench --repeats 60 --json /tmp/bench_$tree.json > /dev/null 2>&1
    echo "$tree bench: $(tr -d '\n ' < /tmp/bench_$tree.json | head -c 700)"
  done
done
# The viewer on a 25,000-scene folder (hard links to the 2,000 AV2 test scenes), old and new alternating
# (after one cold run that warms the directory cache).
for round in 1 2 3; do
  for tree in ref_net main; do
    cd /work/$tree
    echo "$tree $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 1 --no-results-cache 2>&1 | grep -E 'catalog|first_scene_drawn|rss_mb_at_first' | tr -d '\n ')"
  done
done
