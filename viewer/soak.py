"""Soak the viewer: several tabs editing at once, with session recording on, for minutes.

    python -m viewer.soak [--tabs 6] [--minutes 10] [--interval-s 1.0] [--scenes DIR]

Starts the app as ``pih view`` does (session recording into a temporary folder), connects
``--tabs`` headless tabs and has each click a lane every ``--interval-s`` seconds: four lanes
dropped, then restored, then the next scene. Every 30 s it samples the process's resident
memory and the session recording's size. Prints JSON: the samples, the clicks, the recorder's
counters (logged / dropped / skipped) and the medians of the first and last minute, so that a
flat memory line is a number, not a feeling.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from viewer.startup import rss_mb


def _tab(app, client, session, stop: threading.Event, interval_s: float, counts: dict, key: int) -> None:
    from viewer.latency import click_lanes

    clicks = 0
    while not stop.is_set():
        try:
            lanes = click_lanes(session, n_lanes=4) or []
            for lid in lanes + lanes:  # drop each, then restore each
                if stop.is_set():
                    break
                mid = session.drawing.lane_midpoint(lid)
                client.click((float(mid[0]), float(mid[1]), 150.0), (0.0, 0.0, -1.0))
                clicks += 1
                counts[key] = clicks
                stop.wait(interval_s)
            session.select((session.index + 1) % len(app.catalog))
            stop.wait(interval_s)
        except Exception as e:  # noqa: BLE001 - a failing tab is reported, not fatal
            counts[f"error_{key}"] = f"{type(e).__name__}: {e}"
            stop.wait(interval_s)


def soak(scenes: Path | None, tabs: int, minutes: float, interval_s: float, sample_s: float = 30.0) -> dict:
    from pih.paths import sample_scenes_dir
    from viewer.app import ViewerApp
    from viewer.headless import HeadlessClient

    rec_dir = Path(tempfile.mkdtemp(prefix="pih-soak-"))
    app = ViewerApp(scenes or sample_scenes_dir(), port=0, session_recording=True, record_dir=rec_dir).start()
    clients, sessions = [], []
    stop = threading.Event()
    counts: dict = {}
    try:
        seen: set[int] = set()
        for _ in range(tabs):
            clients.append(HeadlessClient(app.url))
            s = app.wait_for_session(timeout=60, exclude=seen)
            seen.add(s.client.client_id)
            sessions.append(s)
        threads = [
            threading.Thread(target=_tab, args=(app, c, s, stop, interval_s, counts, k), daemon=True)
            for k, (c, s) in enumerate(zip(clients, sessions))
        ]
        for t in threads:
            t.start()
        samples = []
        t0 = time.monotonic()
        while True:
            el = time.monotonic() - t0
            rec = app.recorder
            size = rec.path.stat().st_size if rec is not None and rec.path.is_file() else 0
            samples.append(
                {
                    "t_s": round(el, 1),
                    "rss_mb": round(rss_mb(), 1),
                    "recording_mb": round(size / 2**20, 2),
                    "clicks": sum(v for k, v in counts.items() if isinstance(k, int)),
                }
            )
            if el >= minutes * 60:
                break
            time.sleep(min(sample_s, max(0.0, minutes * 60 - el)))
        stop.set()
        for t in threads:
            t.join(5)
        first = [x["rss_mb"] for x in samples if x["t_s"] <= 60]
        last = [x["rss_mb"] for x in samples if x["t_s"] >= samples[-1]["t_s"] - 60]
        rec = app.recorder
        return {
            "tabs": tabs,
            "minutes": minutes,
            "interval_s": interval_s,
            "clicks": samples[-1]["clicks"],
            "rss_mb_first_minute_median": float(np.median(first)),
            "rss_mb_last_minute_median": float(np.median(last)),
            "rss_mb_max": max(x["rss_mb"] for x in samples),
            "recording_mb_end": samples[-1]["recording_mb"],
            "recorder": (
                {"logged": rec.logged, "dropped": rec.dropped, "skipped": rec.skipped, "note": rec.note}
                if rec is not None
                else None
            ),
            "tab_errors": {k: v for k, v in counts.items() if isinstance(k, str)},
            "samples": samples,
        }
    finally:
        stop.set()
        for c in clients:
            c.close()
        app.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, default=None, help="Scenes folder (default: the bundled samples).")
    ap.add_argument("--tabs", type=int, default=6)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--interval-s", type=float, default=1.0, help="Seconds between one tab's clicks.")
    ap.add_argument("--json", type=Path, default=None, help="Also write the result here.")
    args = ap.parse_args(argv)
    res = soak(args.scenes, args.tabs, args.minutes, args.interval_s)
    text = json.dumps(res, indent=1)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
