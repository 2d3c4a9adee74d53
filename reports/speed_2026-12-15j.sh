#!/bin/bash
# Tenth speed run of 2026-12-15 (the machine of run i): the scenes table's worker processes against
# the fill in the viewer's process (--table-workers 0, what the viewer did before), in alternating
# rounds on main, machine otherwise idle; then pih bench three times after the selector's min/mask trim.
# Output: reports/speed_2026-12-15j.txt (the summary at its end is computed by reports/speed_summary.py).
# Data: 5,000 synthetic scenes as AV2 folders (pih synth --n 5000 --seed 5); a 25,000-scene folder of
# hard links to them (5 copies, the size of the AV2 validation split) and a 1,000-scene one.
set -u
S5=/tmp/synth5k
PY=/work/main/.venv/bin/python
cd /work/main
if [ ! -d $S5 ]; then $PY -m pih.cli synth --n 5000 --seed 5 --out $S5 > /dev/null 2>&1; fi
if [ ! -d /tmp/big25k ]; then for j in 0 1 2 3 4; do mkdir -p /tmp/big25k/copy$j; cp -al $S5/. /tmp/big25k/copy$j/; done; fi
if [ ! -d /tmp/s1k ]; then mkdir -p /tmp/s1k; for d in $(ls $S5 | head -1000); do cp -al $S5/$d /tmp/s1k/; done; fi
for round in 1 2 3; do
  for w in 0 default; do
    opt=""; [ $w = default ] || opt="--table-workers $w"
    # The first scene, then 20 s of table filling, on 25,000 scenes (results cache off).
    echo "main | startup workers=$w | $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 20 --no-results-cache $opt 2>/dev/null | tr -d '\n ')"
  done
  for w in 0 default; do
    opt=""; [ $w = default ] || opt="--table-workers $w"
    # 60 lane clicks on one scene while the table of 1,000 scenes fills (results cache off).
    echo "main | latency workers=$w | $($PY -m viewer.latency --scenes /tmp/s1k --scene synth_5_000000 --edits 60 $opt 2>/dev/null | $PY -c 'import json,sys; d=json.load(sys.stdin); print(json.dumps({k: v for k, v in d.items() if not isinstance(v, list)}))')"
  done
done
# One full fill of the 25,000-scene table by the workers: memory of all the viewer's processes at the end.
echo "main | startup full fill workers=default | $($PY -m viewer.startup --scenes /tmp/big25k --fill-s 150 --no-results-cache 2>/dev/null | tr -d '\n ')"
for round in 1 2 3; do
  $PY -m pih.cli bench --repeats 60 --json /tmp/bench_main.json > /dev/null 2>&1
  echo "main | bench | $(tr -d '\n ' < /tmp/bench_main.json)"
done
