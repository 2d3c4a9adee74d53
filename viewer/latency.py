"""Measure the viewer's click -> prediction-sent time, server side, over real websocket clicks.

    python -m viewer.latency [--scene synth_102_000000] [--edits 20] [--checkpoint PATH] [--compare]

A headless client (viewer.headless) clicks on lanes near the focal agent exactly as the browser
does (a ScenePointerMessage with a camera ray); each click drops or restores a lane and the
app re-predicts. Every edit changes the map, so no prediction comes from the cache. Prints
the median total and the median of each part (features / network / selector / metrics /
drawing) as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def click_lanes(session, n_lanes: int = 6) -> list[int]:
    """Lanes near the focal agent whose midpoint picks the lane itself (unambiguous clicks)."""
    d = session.drawing
    dist = np.linalg.norm(d.lane_mid, axis=-1)
    out = []
    for r in np.argsort(dist):
        lid = int(d.lane_id[r])
        if d.nearest_lane(d.lane_mid[r]) == lid:
            out.append(lid)
        if len(out) == n_lanes:
            break
    return out


def measure(app, client, session, edits: int = 20, timeout_s: float = 30.0) -> dict:
    """Click ``edits`` times on distinct lanes (drop, then restore in order)."""
    lanes = click_lanes(session, n_lanes=edits)
    if not lanes:
        raise RuntimeError("no clickable lane in this scene")
    timings = []
    # Drop lanes one by one (each map is new, so every edit predicts afresh); if the scene has
    # fewer clickable lanes than edits, restore them in the same order (again new maps).
    seq: list[int] = []
    while len(seq) < edits:
        seq += lanes + lanes[:-1]
    for lid in seq[:edits]:
        n0 = len(session.timings)
        mid = session.drawing.lane_midpoint(lid)
        client.click((float(mid[0]), float(mid[1]), 150.0), (0.0, 0.0, -1.0))
        t_end = time.monotonic() + timeout_s
        while len(session.timings) == n0 and time.monotonic() < t_end:
            time.sleep(0.002)
        if len(session.timings) == n0:
            raise TimeoutError("the click produced no update")
        timings.append(session.timings[-1])
    fresh = [t for t in timings if not t.cached]

    def med(xs):
        return float(np.median(xs)) if xs else None

    return {
        "edits": len(timings),
        "fresh_predictions": len(fresh),
        "median_total_ms": med([t.total_ms for t in timings]),
        "p90_total_ms": float(np.percentile([t.total_ms for t in timings], 90)),
        "max_total_ms": float(max(t.total_ms for t in timings)),
        "median_features_ms": med([t.features_ms for t in fresh]),
        "median_network_ms": med([t.network_ms for t in fresh]),
        "median_selector_ms": med([t.selector_ms for t in fresh]),
        "median_metrics_ms": med([t.metrics_ms for t in timings]),
        "median_drawing_ms": med([t.drawing_ms for t in timings]),
        "totals_ms": [round(t.total_ms, 1) for t in timings],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, default=None)
    ap.add_argument("--scene", default="synth_102_000000")
    ap.add_argument("--edits", type=int, default=20)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--compare-checkpoint", type=Path, default=None)
    ap.add_argument("--compare", action="store_true", help="also run the compared model on every edit")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the viewer's default: 1)")
    ap.add_argument(
        "--table-workers",
        type=int,
        default=None,
        help="Scenes-table worker processes (default: pih view's; 0: the table fills in the viewer's process). "
        "On a folder of many scenes the table fills while the clicks are measured.",
    )
    args = ap.parse_args(argv)

    from viewer.headless import HeadlessClient, open_scene, start_tool_app

    app = start_tool_app(
        args.scenes,
        args.checkpoint,
        args.compare_checkpoint,
        torch_threads=args.threads,
        table_workers=args.table_workers,
        results_cache=False,
    )
    client = HeadlessClient(app.url)
    try:
        try:
            s = open_scene(app, args.scene, args.compare)
        except ValueError as e:
            ap.error(str(e))
        table = app.table
        if table is not None:  # measure while the table fills, not while its workers start
            end = time.monotonic() + 60.0
            while table.done_count == 0 and not table.finished and time.monotonic() < end:
                time.sleep(0.05)
        rows_before = table.done_count if table is not None else 0
        if args.warmup:
            measure(app, client, s, edits=2 * args.warmup)  # warm-up: allocator, torch
            s.reset()
            app.clear_prediction_cache()  # every measured edit predicts afresh
        res = measure(app, client, s, edits=args.edits)
        res["scene"] = s.base.scenario_id
        res["compare"] = bool(args.compare)
        # Rows the table filled while the clicks were measured (0: it was not filling).
        res["table_rows_filled_meanwhile"] = (table.done_count if table is not None else 0) - rows_before
        res["table_workers"] = app.table_workers_used
        print(json.dumps(res, indent=1))
    finally:
        client.close()
        app.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
