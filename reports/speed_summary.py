"""Summary of a speed run's output (reports/speed_*.sh): per figure the median of old and new, and
the median and range of the paired ratios new / old (the two runs of one round); for the
viewer's tools (viewer.startup, viewer.latency) the median of each figure per setting.

    python reports/speed_summary.py reports/speed_2026-12-15f.txt
"""

from __future__ import annotations

import json
import re
import sys
from collections import defaultdict

import numpy as np


def main(path: str) -> None:
    walls: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    outs: dict[str, set[str]] = defaultdict(set)
    bench: dict[str, list[dict]] = defaultdict(list)
    viewer: dict[str, list[dict]] = defaultdict(list)  # "startup ..." / "latency ..." label -> runs
    for line in open(path):
        parts = [p.strip() for p in line.split(" | ")]
        if len(parts) == 3 and parts[1] == "bench":
            bench[parts[0]].append(json.loads(parts[2]))
        elif len(parts) == 3 and parts[1].split()[0] in ("startup", "latency"):
            viewer[parts[1]].append(json.loads(parts[2]))
        elif len(parts) >= 4 and (m := re.search(r"wall ([\d.]+) s", parts[-1])):
            # tree | label | the command's first output line (may hold " | " itself) | /usr/bin/time
            walls[parts[1]][parts[0]].append(float(m.group(1)))
            outs[parts[1]].add(" | ".join(parts[2:-1]))
    print("## summary (reports/speed_summary.py)")
    for label, by_tree in walls.items():
        old, new = np.array(by_tree.get("ref_596", [])), np.array(by_tree.get("main", []))
        n = min(len(old), len(new))
        if n == 0:
            continue
        ratio = new[:n] / old[:n]
        line = (
            f"{label}: old median {np.median(old):.1f} s, new median {np.median(new):.1f} s, "
            f"paired ratio median {np.median(ratio):.2f} (range {ratio.min():.2f}-{ratio.max():.2f}, {n} rounds)"
        )
        if label.startswith("eval"):
            scenes = int(re.search(r"(\d+)$", label).group(1))
            line += f"; {scenes / np.median(old):.0f} -> {scenes / np.median(new):.0f} scenes/s"
        print(line)
        print(f"  first output lines seen: {len(outs[label])} distinct")
    for tree, runs in bench.items():
        # The old tree's matmul_share is the run figure (collate + network + selector); main names it
        # run_matmul_share and gives the network alone as matmul_share.
        run_share = [r.get("run_matmul_share", r["matmul_share"]) for r in runs]
        one = [r["one_thread"] for r in runs]
        one_run = [o.get("run_matmul_share", o["matmul_share"]) for o in one]
        line = (
            f"bench {tree}: share of (collate + network + selector), 2 threads "
            + " / ".join(f"{v:.1%}" for v in run_share)
            + "; 1 thread "
            + " / ".join(f"{v:.1%}" for v in one_run)
        )
        if tree == "main":
            line += "; network alone, 2 threads " + " / ".join(f"{r['matmul_share']:.1%}" for r in runs)
            line += "; 1 thread " + " / ".join(f"{r['one_thread']['matmul_share']:.1%}" for r in runs)
        line += "; throughput " + " / ".join(f"{r['throughput_scenes_per_s']:.0f}" for r in runs) + " scenes/s"
        print(line)
    for label, runs in viewer.items():
        # Medians over the runs of every numeric figure of viewer.startup / viewer.latency.
        keys = [k for k, v in runs[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        figures = ", ".join(f"{k} {np.median([r[k] for r in runs]):g}" for k in keys)
        print(f"{label} ({len(runs)} runs, medians): {figures}")


if __name__ == "__main__":
    main(sys.argv[1])
