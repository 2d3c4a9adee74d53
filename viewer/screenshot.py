"""Screenshots of the viewer in headless Chromium (the README image and the browser test).

    python -m viewer.screenshot --out docs/screenshot.png [--scene synth_113_000000] [--checkpoint PATH]
        [--target TRACK_ID] [--frame STEP [--predict-here]]

Starts the app in-process on a free port, opens it in Debian's Chromium through Playwright
(software WebGL), waits until the canvas has settled and saves a PNG.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def chromium_path() -> str | None:
    for p in (CHROMIUM, shutil.which("chromium"), shutil.which("chromium-browser")):
        if p and Path(p).exists():
            return p
    return None


@contextmanager
def browser_page(url: str, width: int = 1600, height: int = 900):
    """A Playwright page on ``url`` in a fresh headless Chromium profile."""
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        raise RuntimeError("chromium is not installed")
    profile = tempfile.mkdtemp(prefix="pih-chromium-")
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile,
                executable_path=exe,
                headless=True,
                args=CHROMIUM_ARGS,
                viewport={"width": width, "height": height},
                device_scale_factor=1,
            )
            try:
                page = ctx.pages[0] if ctx.pages else ctx.new_page()
                page.goto(url, wait_until="domcontentloaded", timeout=60_000)
                # The "software WebGL" warning toast would cover the map in every screenshot.
                page.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")
                yield page
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def canvas_box(page) -> dict:
    """Bounding box {x, y, width, height} of the 3-D canvas (the largest canvas on the page)."""
    page.wait_for_selector("canvas", timeout=60_000)
    boxes = [c.bounding_box() for c in page.query_selector_all("canvas")]
    boxes = [b for b in boxes if b]
    return max(boxes, key=lambda b: b["width"] * b["height"])


def grab(page, clip: dict | None = None) -> np.ndarray:
    """The page (or ``clip``) as an RGB uint8 array."""
    import io

    from PIL import Image

    png = page.screenshot(clip=clip) if clip else page.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def wait_settled(
    page, clip: dict | None = None, timeout_s: float = 90.0, still_s: float = 1.5, min_std: float = 3.0
) -> np.ndarray:
    """Poll screenshots until the image is non-blank and unchanged for ``still_s``; returns it."""
    t_end = time.monotonic() + timeout_s
    last = grab(page, clip)
    still_since = time.monotonic()
    while time.monotonic() < t_end:
        time.sleep(0.5)
        img = grab(page, clip)
        if img.shape != last.shape or np.abs(img.astype(np.int16) - last.astype(np.int16)).mean() > 0.05:
            still_since = time.monotonic()
        elif img.std() >= min_std and time.monotonic() - still_since >= still_s:
            return img
        last = img
    return last


def world_to_screen(xy: np.ndarray, camera, box: dict) -> tuple[float, float]:
    """Page pixel of the re-centred world point ``xy`` (z = 0) for a camera looking straight
    down (+y up on screen) — the viewer's camera."""
    pos = np.asarray(camera.position, dtype=np.float64)
    h = pos[2]
    half_h = h * np.tan(camera.fov / 2)
    aspect = box["width"] / box["height"]
    u = 0.5 + (xy[0] - pos[0]) / (2 * half_h * aspect)
    v = 0.5 - (xy[1] - pos[1]) / (2 * half_h)
    return box["x"] + u * box["width"], box["y"] + v * box["height"]


def save_png(img: np.ndarray, path: Path | str, max_kb: int = 480) -> Path:
    """Save ``img`` as a palette PNG small enough for the README (shrinks colours if needed)."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    im = Image.fromarray(img)
    for colors in (256, 128, 64):
        im.quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
        if path.stat().st_size <= max_kb * 1024:
            break
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/screenshot.png"))
    ap.add_argument("--scenes", type=Path, default=None)
    ap.add_argument("--scene", default="synth_113_000000", help="scenario folder name to show")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--compare-checkpoint", type=Path, default=None)
    ap.add_argument("--compare", action="store_true", help="overlay the road-following-only model")
    ap.add_argument("--target", default=None, help="track id of the agent to predict (default: the scene's focal)")
    ap.add_argument("--frame", type=int, default=None, help="draw the agents at this step (time scrubbing)")
    ap.add_argument("--predict-here", action="store_true", help="with --frame: predict from that step")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    args = ap.parse_args(argv)

    from viewer.headless import open_scene, start_tool_app

    app = start_tool_app(args.scenes, args.checkpoint, args.compare_checkpoint)
    try:
        with browser_page(app.url, args.width, args.height) as page:
            try:
                s = open_scene(app, args.scene, args.compare)
            except ValueError as e:
                ap.error(str(e))
            if args.target is not None and not s.set_target(s.base.agents.index_of(args.target)):
                ap.error(f"track {args.target} cannot be the target: {s.g_status.content}")
            if args.frame is not None:
                s.set_frame(args.frame)
                if args.predict_here and not s.predict_from_here():
                    ap.error(f"cannot predict from frame {args.frame}: {s.g_time_note.content}")
            wait_settled(page)
            time.sleep(1.0)
            img = wait_settled(page)
            out = save_png(img, args.out)
            print(f"wrote {out} ({out.stat().st_size // 1024} KB)")
    finally:
        app.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
