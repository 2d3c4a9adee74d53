"""Measure how fast the viewer opens a folder and what it holds in memory while the scenes table fills.

    python -m viewer.startup --scenes DIR [--fill-s 60]

Starts the app on DIR exactly as ``pih view`` does (the bundled checkpoints, the scenes table on,
session recording off), connects one headless tab and reports, as JSON: seconds to list the
folder (the catalog), seconds until the first scene's prediction is drawn in the tab, and the
process's resident memory then and after ``--fill-s`` seconds of background table filling
(with the number of table rows filled by then, the fill rate over those seconds, the resident
memory of the table's worker processes and the proportional memory of all the viewer's
processes together; ``--table-workers 0`` fills in the viewer's
process, as before they existed). Clears nothing: run it twice to see the results cache at
work, or pass ``--no-results-cache``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path


def rss_mb(pid: int | str = "self") -> float:
    """Current resident set size of a process (Linux /proc; default this one), in MB."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def descendants(pid: int) -> list[int]:
    """Process ids of every descendant of ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def tree_pss_mb() -> float:
    """Proportional set size of this process and all its descendants (the table's forkserver and
    workers), in MB: pages shared between them counted once in all, unlike summed RSS."""
    total = 0.0
    for pid in [os.getpid(), *descendants(os.getpid())]:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1]) / 1024
                    break
        except OSError:
            pass
    return total


def measure(
    scenes: Path, fill_s: float, results_cache: bool = True, timeout_s: float = 120.0, table_workers: int | None = None
) -> dict:
    from viewer.app import ViewerApp
    from viewer.headless import HeadlessClient

    t0 = time.perf_counter()
    app = ViewerApp(
        scenes,
        port=0,
        session_recording=False,
        record_dir=Path(tempfile.mkdtemp(prefix="pih-rec-")),
        results_cache=None if results_cache else False,
        table_workers=table_workers,
    )
    t_catalog = time.perf_counter() - t0
    app.start()
    client = HeadlessClient(app.url)
    try:
        s = app.wait_for_session(timeout=timeout_s)
        end = time.monotonic() + timeout_s
        while not s.timings and time.monotonic() < end:
            time.sleep(0.005)
        if not s.timings:
            raise TimeoutError("the first scene was not drawn")
        t_first = time.perf_counter() - t0
        rss_first = rss_mb()
        table = app.table
        filled_first = table.done_count if table is not None else 0
        # Sample the memory of all the viewer's processes (every second) while the table fills.
        peak_pss, end = tree_pss_mb(), time.monotonic() + fill_s
        while (left := end - time.monotonic()) > 0:
            time.sleep(min(1.0, left))
            peak_pss = max(peak_pss, tree_pss_mb())
        filled = table.done_count if table is not None else 0
        pool = app._table_pool
        workers_mb = [rss_mb(p) for p in pool.pids()] if pool else []
        return {
            "scenes": len(app.catalog),
            "catalog_s": round(t_catalog, 2),
            "first_scene_drawn_s": round(t_first, 2),
            "rss_mb_at_first_scene": round(rss_first, 0),
            "fill_s": fill_s,
            "table_rows_filled": filled,
            "table_rows_per_s": round((filled - filled_first) / fill_s, 1) if fill_s > 0 else None,
            "table_workers": app.table_workers_used,
            "rss_mb_after_fill": round(rss_mb(), 0),
            "rss_mb_workers_after_fill": [round(m, 0) for m in workers_mb],
            "pss_mb_all_processes_after_fill": round(tree_pss_mb(), 0),
            "pss_mb_all_processes_peak": round(peak_pss, 0),
            "table_finished": bool(table is not None and table.finished),
            # Seconds from the app's start to the last row, where the table finished within --fill-s.
            "table_fill_elapsed_s": round(table.elapsed_s, 1) if table is not None and table.finished else None,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0),
        }
    finally:
        client.close()
        app.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, required=True, help="Folder of scenes to open.")
    ap.add_argument("--fill-s", type=float, default=60.0, help="Seconds of table filling before the last reading.")
    ap.add_argument("--no-results-cache", action="store_true", help="Neither read nor write the results cache.")
    ap.add_argument(
        "--table-workers", type=int, default=None, help="Table worker processes (default: pih view's; 0: none)."
    )
    args = ap.parse_args(argv)
    res = measure(args.scenes, args.fill_s, not args.no_results_cache, table_workers=args.table_workers)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
