#!/bin/bash
# Same machine state for old (8b0a612, start of this session) and new code; machine otherwise idle.
D=/work/main/runs/report_real/data/test_seed3_n2000
PY=/work/main/.venv/bin/python
for round in 1 2; do
  for tree in old main; do
    cd /work/$tree
    /usr/bin/time -f "$tree eval wall %e s user %U s maxrss %M KB" $PY -m pih.cli eval --data $D 2>&1 | grep -E "wall|on 2000"
  done
done
for tree in old main; do
  cd /work/$tree
  $PY -m pih.cli bench --repeats 60 --json /tmp/bench_$tree.json > /dev/null 2>&1
  echo "$tree bench: $(cat /tmp/bench_$tree.json | tr -d '\n ' | head -c 600)"
done
cd /work/old && timeout 200 $PY -c "
import time; t=time.perf_counter()
from viewer.catalog import SceneCatalog
c=SceneCatalog('/tmp/big25k'); print('old catalog 25k s', round(time.perf_counter()-t,2))"
cd /work/main
for i in 1 2 3; do timeout 300 $PY -m viewer.startup --scenes /tmp/big25k --fill-s 1 --no-results-cache | tr -d '\n ' ; echo; done
timeout 300 $PY -m viewer.startup --scenes /tmp/big25k --fill-s 60 --no-results-cache | tr -d '\n '; echo
timeout 300 $PY -m viewer.latency --edits 20 | tr -d '\n ' | head -c 400; echo
