"""Measure how fast the viewer opens a folder and what it holds in memory while the scenes table fills.

    python -m viewer.startup --scenes DIR [--fill-s 60]

Starts the app on DIR exactly as ``pih view`` does (the bundled checkpoints, the scenes table on,
session recording off), connects one headless tab and reports, as JSON: seconds to list the
folder (the catalog), seconds until the first scene's prediction is drawn in the tab, and the
process's resident memory then and after ``--fill-s`` seconds of background table filling
(with the number of table rows filled by then). Clears nothing: run it twice to see the
results cache at work, or pass ``--no-results-cache``.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path


def rss_mb() -> float:
    """Current resident set size of this process (Linux /proc), in MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def measure(scenes: Path, fill_s: float, results_cache: bool = True, timeout_s: float = 120.0) -> dict:
    from viewer.app import ViewerApp
    from viewer.headless import HeadlessClient

    t0 = time.perf_counter()
    app = ViewerApp(
        scenes,
        port=0,
        session_recording=False,
        record_dir=Path(tempfile.mkdtemp(prefix="pih-rec-")),
        results_cache=None if results_cache else False,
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
        time.sleep(fill_s)
        table = app.table
        filled = table.done_count if table is not None else 0
        return {
            "scenes": len(app.catalog),
            "catalog_s": round(t_catalog, 2),
            "first_scene_drawn_s": round(t_first, 2),
            "rss_mb_at_first_scene": round(rss_first, 0),
            "fill_s": fill_s,
            "table_rows_filled": filled,
            "rss_mb_after_fill": round(rss_mb(), 0),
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
    args = ap.parse_args(argv)
    print(json.dumps(measure(args.scenes, args.fill_s, not args.no_results_cache), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
