"""`pih view` in a real browser: headless Chromium (software WebGL) loads the page, the canvas
shows the map, a layer toggle in the page changes the picture, and a mouse click on a lane
drops it on the server. Screenshots go to test-artifacts/viewer/."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from tests.conftest import ARTIFACTS, SAMPLE_SCENES
from tests.viewer.test_app import checkpoints  # noqa: F401 - shared fixture
from viewer.screenshot import canvas_box, chromium_path, save_png, wait_settled, world_to_screen

pytestmark = pytest.mark.browser
OUT = ARTIFACTS / "viewer"
SCENE = "synth_102_000000"


@pytest.fixture(scope="module")
def page_and_session(checkpoints, tmp_path_factory):  # noqa: F811
    if chromium_path() is None:
        if os.environ.get("PIH_REQUIRE_BROWSER"):  # CI installs chromium: a missing browser is a failure there
            pytest.fail("PIH_REQUIRE_BROWSER is set but chromium is not installed")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    pytest.importorskip("playwright.sync_api")
    from viewer.app import ViewerApp
    from viewer.screenshot import browser_page

    app = ViewerApp(
        SAMPLE_SCENES,
        checkpoint=checkpoints["full"],
        compare_checkpoint=checkpoints["road_only"],
        port=0,
        record_dir=tmp_path_factory.mktemp("rec"),
        session_recording=False,
    ).start()
    try:
        with browser_page(app.url, 1600, 900) as page:
            s = app.wait_for_session(timeout=90)
            i = next(k for k, e in enumerate(app.catalog.entries) if e.path.name == SCENE)
            s.select(i)
            yield app, page, s
    finally:
        app.stop()


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def _clip(page) -> dict:
    b = canvas_box(page)
    # Leave out the control panel (right) so that only the 3-D view is compared.
    return {"x": b["x"], "y": b["y"], "width": b["width"] * 0.68, "height": b["height"]}


def test_canvas_renders_the_scene(page_and_session):
    app, page, s = page_and_session
    OUT.mkdir(parents=True, exist_ok=True)
    full = wait_settled(page)
    save_png(full, OUT / "01_page.png")
    img = wait_settled(page, _clip(page))
    assert img.std() > 10, "the canvas looks blank"
    # The map is drawn: many distinct colours (lanes, drivable area, paths, goals, trajectories).
    colours = np.unique((img // 16).reshape(-1, 3), axis=0)
    assert len(colours) > 20
    # Green final trajectories are on screen.
    green = (img[..., 1] > 130) & (img[..., 0] < 80) & (img[..., 2] < 120)
    assert green.sum() > 200
    assert page.get_by_text("Layers").count() > 0 and page.get_by_text(SCENE).count() > 0


def test_layer_toggle_changes_the_image(page_and_session):
    app, page, s = page_and_session
    clip = _clip(page)
    before = wait_settled(page, clip)
    # Click the checkbox in the page, as a user does.
    page.get_by_text("Drivable area", exact=True).click()
    t_end = time.monotonic() + 20
    while s.layers["drivable"] and time.monotonic() < t_end:
        time.sleep(0.05)
    assert s.layers["drivable"] is False and "/map/drivable" not in s.nodes
    after = wait_settled(page, clip)
    save_png(after, OUT / "02_no_drivable.png")
    assert _diff(before, after) > 0.5, "hiding the drivable area did not change the picture"
    page.get_by_text("Drivable area", exact=True).click()
    t_end = time.monotonic() + 20
    while not s.layers["drivable"] and time.monotonic() < t_end:
        time.sleep(0.05)
    again = wait_settled(page, clip)
    assert s.layers["drivable"] and _diff(before, again) < _diff(before, after)


def _clickable_lane(s, page) -> tuple[int, tuple[float, float]]:
    """A lane of the predicted road-following paths, with a page pixel on its centreline that
    picks it, inside the 3-D view and away from every label (labels sit above the canvas)."""
    box = canvas_box(page)
    d = s.drawing
    f = s.prediction.features
    on_path = [int(x) for row in f.road_path_lane_ids[f.road_paths_valid] for x in row if x >= 0]
    others = [int(x) for x in d.lane_id if int(x) not in on_path]
    label_px = [
        world_to_screen(np.asarray(h.position[:2]), s.client.camera, box)
        for n, h in s.nodes.items()
        if "/labels/" in n or n.startswith("/map/lane_ids/")
    ]

    def in_view(x: float, y: float) -> bool:
        return box["x"] + 30 < x < box["x"] + 0.65 * box["width"] and box["y"] + 30 < y < box["y"] + box["height"] - 30

    for lid in on_path + others:
        k = int(np.flatnonzero(d.lane_id == lid)[0])
        # Most of the lane on screen, so that its dashed "dropped" outline is visible to count.
        if np.mean([in_view(*world_to_screen(q, s.client.camera, box)) for q in d.centerline[k]]) < 0.8:
            continue
        for j in (5, 8, 12, 15):
            p = d.centerline[k, j]
            if d.nearest_lane(p, max_dist_m=4.0) != lid:
                continue
            # No other lane within 1.5 m: a pixel or two of error still picks this one.
            others_d = [np.linalg.norm(d.centerline[m] - p, axis=-1).min() for m in range(len(d.lane_id)) if m != k]
            if others_d and min(others_d) < 1.5:
                continue
            x, y = world_to_screen(p, s.client.camera, box)
            if in_view(x, y) and all(np.hypot(x - lx, y - ly) > 45 for lx, ly in label_px):
                return lid, (x, y)
    pytest.fail("no lane of the scene could be clicked on screen")


def test_click_on_a_lane_drops_it(page_and_session):
    app, page, s = page_and_session
    clip = _clip(page)
    before = wait_settled(page, clip)
    lid, (x, y) = _clickable_lane(s, page)
    n = len(s.timings)
    page.mouse.click(x, y)
    t_end = time.monotonic() + 30
    # The click marks the lane dropped first, then re-runs the model; wait for both.
    while (lid not in s.dropped or len(s.timings) <= n) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert lid in s.dropped, f"clicking at ({x:.0f}, {y:.0f}) did not drop lane {lid} (last click {s.last_click})"
    assert len(s.timings) > n and lid not in set(s.prediction.scene.lanes.lane_id.tolist())
    assert "/map/lanes_dropped" in s.nodes
    after = wait_settled(page, clip)
    save_png(after, OUT / "03_lane_dropped.png")
    assert _diff(before, after) > 0.05
    # The dropped lane is drawn dashed red where it was.
    red = (after[..., 0] > 190) & (after[..., 1] < 120) & (after[..., 2] < 120)
    assert red.sum() > 20
    # Click it again to restore it.
    page.mouse.click(x, y)
    t_end = time.monotonic() + 30
    while lid in s.dropped and time.monotonic() < t_end:
        time.sleep(0.05)
    assert lid not in s.dropped


def test_compare_mode_screenshot(page_and_session):
    app, page, s = page_and_session
    s.set_drop_rate(10, 0)
    s.set_compare(True)
    img = wait_settled(page)
    save_png(img, OUT / "04_compare_drop10.png")
    orange = (img[..., 0] > 220) & (img[..., 1] > 100) & (img[..., 1] < 170) & (img[..., 2] < 60)
    assert orange.sum() > 100, "the road-only model's trajectories (orange) are not visible"
    s.set_compare(False)
    s.reset()


_OPEN_WS = """([url, proto]) => new Promise((resolve) => {
    const ws = new WebSocket(url, [proto]);
    ws.onopen = () => { resolve("open"); ws.close(); };
    ws.onerror = () => resolve("error");
    setTimeout(() => resolve("timeout"), 15000);
})"""


def test_a_foreign_page_cannot_connect(page_and_session):
    """A page of another origin on the same host (same-site: the browser even sends the token
    cookie) cannot open the viewer's websocket; the viewer's own page can."""
    import http.server
    import threading

    import viser

    app, page, s = page_and_session

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            body = b"<html><body>another site</body></html>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    ws_url, proto = f"ws://127.0.0.1:{app.port}/", f"viser-v{viser.__version__}"
    other = page.context.new_page()
    try:
        other.goto(f"http://127.0.0.1:{srv.server_port}/", wait_until="domcontentloaded")
        refused = app.guard.refused
        assert other.evaluate(_OPEN_WS, [ws_url, proto]) == "error"
        assert app.guard.refused > refused and app.guard.last_refusal == "foreign Origin"
        # The viewer's own page opens the same URL (no query string: the cookie carries the token).
        assert page.evaluate(_OPEN_WS, [ws_url, proto]) == "open"
    finally:
        other.close()
        srv.shutdown()


def test_scenes_table_sort_and_open_the_worst_scene(page_and_session):
    """In the page: sort the Scenes table by minFDE (worst first) with its dropdown, click the
    first row's button, and the worst scene opens with its prediction drawn."""
    app, page, s = page_and_session
    assert app.table is not None and app.table.wait(120)
    s.set_table_query(sort="scenario id")
    page.get_by_label("Sort by").first.click()
    page.get_by_role("option", name="minFDE K6 (worst first)").first.click()
    t_end = time.monotonic() + 20
    while s.table_query.sort != "minFDE K6 (worst first)" and time.monotonic() < t_end:
        time.sleep(0.05)
    assert s.table_query.sort == "minFDE K6 (worst first)"
    scored = [r for r in app.table.rows() if r["state"] == "done"]
    worst = max(scored, key=lambda r: r["minFDE_K6"])
    assert s.table_page.rows[0]["index"] == worst["index"]
    label = s.g_tbl_open[0].label
    assert worst["scenario_id"] in label
    page.get_by_text("Dataset", exact=True).first.scroll_into_view_if_needed()
    OUT.mkdir(parents=True, exist_ok=True)
    save_png(wait_settled(page), OUT / "05_dataset_panel.png")
    n = len(s.timings)
    page.get_by_role("button", name=label).first.click()
    t_end = time.monotonic() + 60
    while (
        s.base is None or s.base.scenario_id != worst["scenario_id"] or len(s.timings) <= n
    ) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert s.base.scenario_id == worst["scenario_id"] and s.prediction is not None
    assert s.metrics["K6"]["minFDE"] == pytest.approx(worst["minFDE_K6"], rel=1e-4, abs=1e-4)
    assert "/pih/prediction/trajectories" in s.nodes
    img = wait_settled(page, _clip(page))
    save_png(wait_settled(page), OUT / "06_worst_scene_from_table.png")
    green = (img[..., 1] > 130) & (img[..., 0] < 80) & (img[..., 2] < 120)
    assert green.sum() > 200, "the opened scene's prediction (green) is not drawn"


def test_record_these_from_the_page(page_and_session):
    """In the page: filter the table to the scenes at least 2 m off, click "Record these" and the
    panel names the written recording, which holds those scenes."""
    app, page, s = page_and_session
    assert app.table is not None and app.table.wait(120)
    s.set_table_query(sort="minFDE K6 (worst first)", threshold_on="minFDE K6", threshold=2.0)
    wanted = {r["scenario_id"] for r in s.table_page.rows}
    assert wanted, "no sample scene is 2 m off: pick a lower threshold"
    button = page.get_by_role("button", name="Record these (.rrd)").first
    button.scroll_into_view_if_needed()
    button.click()
    t_end = time.monotonic() + 120
    while not s.g_tbl_record_md.content.startswith(("Wrote", "⚠")) and time.monotonic() < t_end:
        time.sleep(0.1)
    assert s.g_tbl_record_md.content.startswith("Wrote"), s.g_tbl_record_md.content
    assert s.last_record is not None and s.last_record.is_file() and s.last_record.parent == app.record_dir
    assert f"({len(wanted)} scenes)" in s.g_tbl_record_md.content
    page.get_by_text("Wrote", exact=False).first.scroll_into_view_if_needed()
    save_png(wait_settled(page), OUT / "07_record_these.png")
    s.set_table_query(threshold=None)


def test_scrub_the_frame_then_predict_from_here(page_and_session):
    """In the page: the Step button redraws the agents at a later step without re-running the
    model or turning the camera; "Predict from here" then re-runs it from that step."""
    app, page, s = page_and_session
    i = next(k for k, e in enumerate(app.catalog.entries) if e.path.name == SCENE)
    s.select(i)
    t_end = time.monotonic() + 30
    while (s.prediction is None or s.frame != s.base.current_step) and time.monotonic() < t_end:
        time.sleep(0.05)
    pred, cur = s.prediction, s.base.current_step
    step = page.get_by_role("button", name="+1 ▶").first
    step.scroll_into_view_if_needed()
    before = wait_settled(page, _clip(page))
    cam = np.array(s.client.camera.position)
    for k in range(15):  # 15 steps = 1.5 s later
        step.click()
        t_end = time.monotonic() + 10
        while s.frame != cur + k + 1 and time.monotonic() < t_end:
            time.sleep(0.02)
    assert s.frame == cur + 15 and s.prediction is pred  # scrubbing does not predict
    after = wait_settled(page, _clip(page))
    assert np.allclose(np.array(s.client.camera.position), cam, atol=1e-3)  # the view did not turn
    assert _diff(before, after) > 0.05, "the agents did not move on screen"
    save_png(wait_settled(page), OUT / "08_scrubbed_frame.png")
    n = len(s.timings)
    page.get_by_role("button", name="Predict from here").first.click()
    t_end = time.monotonic() + 60
    while (s.prediction is pred or len(s.timings) <= n) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert s.prediction is not pred and s.prediction.scene.current_step == cur + 15
    save_png(wait_settled(page), OUT / "09_predicted_from_here.png")
    s.back_to_own_step()
