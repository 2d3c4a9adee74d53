"""`pih view` server side: the app runs in-process on a free port and a headless websocket
client (viewer.headless, accepted by viser as a real tab) gets a per-tab session. Tests drive
the GUI handles and the session's actions from Python and assert on what the tab's scene
graph then holds."""

from __future__ import annotations

import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pih.checkpoint import BUNDLED, TrainConfig, bundled_checkpoint, save_checkpoint, variant_config
from pih.errors import CheckpointError, PiHError
from pih.model import PiH
from pih.scene import map_drop_lane_ids
from tests.conftest import SAMPLE_SCENES
from viewer import draw
from viewer.app import LAYERS, ViewerApp, multi_mode_key
from viewer.headless import HeadlessClient

SCENES = ["synth_101_000000", "synth_102_000000", "synth_103_000000", "synth_113_000000"]


def random_checkpoint(path: Path, variant: str) -> Path:
    """An untrained checkpoint (the bundled ones may be absent in a fresh checkout)."""
    torch.manual_seed(0)
    cfg = TrainConfig(variant=variant, model=variant_config(variant))
    m = cfg.model.features.anchors.num_waypoints
    s = torch.arange(1, m + 1).float() * 2.0
    anchors = torch.stack([torch.stack([s, k * 0.002 * s**2], -1) for k in np.linspace(-1, 1, cfg.model.num_free_move)])
    save_checkpoint(path, PiH(cfg.model, anchors.float() if cfg.model.uses_free_move else None), cfg, 0, [])
    return path


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    if all(bundled_checkpoint(v).is_file() for v in BUNDLED):
        return {v: bundled_checkpoint(v) for v in BUNDLED}
    d = tmp_path_factory.mktemp("ckpt")
    return {v: random_checkpoint(d / f"{v}.pt", v) for v in BUNDLED}


def _no_future_scene(src: Path, out_root: Path) -> Path:
    """A copy of a sample scene cut at its current step (no ground-truth future)."""
    from pih.data.av2 import write_scenario
    from tests.conftest import read_quiet
    from tests.helpers import cut_scene

    s = read_quiet(src)
    cut = cut_scene(s, s.num_observed, "nofuture_000")
    return write_scenario(cut, out_root)


@pytest.fixture(scope="module")
def scenes_dir(tmp_path_factory) -> Path:
    """Four sample scenes, one without a future, and two unreadable folders."""
    root = tmp_path_factory.mktemp("scenes")
    for name in SCENES:
        shutil.copytree(SAMPLE_SCENES / name, root / name)
    shutil.copy(SAMPLE_SCENES / "index.json", root / "index.json")
    _no_future_scene(SAMPLE_SCENES / SCENES[0], root)
    bad = root / "zz_broken_parquet"
    bad.mkdir()
    (bad / "scenario_zz.parquet").write_text("not a parquet file")
    (bad / "log_map_archive_zz.json").write_text("{}")
    only_map = root / "zz_map_only"
    only_map.mkdir()
    (only_map / "log_map_archive_q.json").write_text("{}")
    return root


@pytest.fixture(scope="module")
def app(scenes_dir, checkpoints, tmp_path_factory):
    a = ViewerApp(
        scenes_dir,
        checkpoint=checkpoints["full"],
        compare_checkpoint=checkpoints["road_only"],
        port=0,
        record_dir=tmp_path_factory.mktemp("rec"),
        session_recording=False,
    ).start()
    yield a
    a.stop()


@pytest.fixture
def tab(app):
    """(client, session) of a fresh browser-tab stand-in."""
    before = set(app.sessions)
    c = HeadlessClient(app.url)
    s = app.wait_for_session(timeout=60, exclude=before)
    s.select(index_of(app, SCENES[1]))
    yield c, s
    c.close()


def index_of(app, name: str) -> int:
    return next(i for i, e in enumerate(app.catalog.entries) if e.path.name == name)


def lane_on_path(s) -> int:
    """A lane of the most likely road-following candidate that a click at its midpoint picks."""
    f = s.prediction.features
    lanes = [int(x) for row in f.road_path_lane_ids[f.road_paths_valid] for x in row if x >= 0]
    for lid in lanes:
        if s.drawing.nearest_lane(s.drawing.lane_midpoint(lid)) == lid:
            return lid
    pytest.skip("no unambiguous lane on a road-following path")


def wait_for(cond, timeout: float = 20.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


# ------------------------------------------------------------------------------ start-up and safety


def test_start_binds_local_and_draws_the_scene_tree(app, tab):
    c, s = tab
    assert app.host == "127.0.0.1" and app.port > 0 and app.url.startswith("http://127.0.0.1:")
    banner = app.banner()
    assert banner.startswith(f"PiH viewer on http://127.0.0.1:{app.port}/?token={app.guard.token} (")
    assert "scenes" in banner
    names = set(s.nodes)
    for n in (
        "/map/lanes",
        "/map/drivable",
        "/map/crosswalks",
        "/agents/boxes",
        "/agents/history",
        "/agents/future_gt",
        "/pih/anchors/road_following",
        "/pih/lateral/paths",
        "/pih/longitudinal/goals",
        "/pih/prediction/trajectories",
        "/pih/prediction/labels/0",
    ):
        assert n in names, n
    assert "/pih/decoder/trajectories" not in names and "/pih/anchors/free_move" not in names  # off by default
    lanes = s.nodes["/map/lanes"]
    assert lanes.points.dtype == np.float32 and lanes.colors.dtype == np.uint8
    assert lanes.thickness_units == "screen"
    assert np.abs(lanes.points).max() < 2000  # re-centred on the focal agent
    foc = s.base.agents.position_m[s.base.focal_index, s.base.current_step]
    assert np.allclose(s.drawing.origin, foc)
    # Nodes live in this tab's scope, not in the shared server scene.
    assert s.client.scene.get_handle_by_name("/map/lanes") is not None
    assert app.server.scene.get_handle_by_name("/map/lanes") is None
    # Camera: straight down on the focal agent with a narrow fov and +y up.
    cam = s.client.camera
    assert np.allclose(cam.up_direction, (0, 1, 0)) and cam.fov < np.deg2rad(40)
    assert np.allclose(cam.position[:2], cam.look_at[:2]) and cam.position[2] > 50


def test_share_is_disabled(app, tab):
    c, _ = tab
    assert app.server.request_share_url() is None
    n = app.share_requests_refused
    c._send({"type": "ShareUrlRequest"})
    wait_for(lambda: app.share_requests_refused > n)
    time.sleep(0.2)
    assert app.server._share_tunnel is None


def _handshake(port: int, path: str = "/", headers: dict | None = None, websocket: bool = True):
    """(status, headers, body) of one raw HTTP request / websocket handshake to the viewer."""
    import http.client

    import viser

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    h = {"Host": f"127.0.0.1:{port}"}
    if websocket:
        h.update(
            {
                "Upgrade": "websocket",
                "Connection": "Upgrade",
                "Sec-WebSocket-Version": "13",
                "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
                "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}",
            }
        )
    h.update(headers or {})
    conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
    for k, v in h.items():
        conn.putheader(k, v)
    conn.endheaders()
    r = conn.getresponse()
    out = (r.status, dict(r.getheaders()), r.read() if r.status != 101 else b"")
    conn.close()
    return out


def test_foreign_origin_and_missing_token_are_refused(app, tab):
    """Only the viewer's own page (right Host, own Origin or none, this run's token) connects."""
    import viser
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    port, token = app.port, app.guard.token
    sub = [f"viser-v{viser.__version__}"]
    own = f"http://127.0.0.1:{port}"
    # A raw websocket client: a foreign Origin is refused with 403 even with the token.
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null", f"http://127.0.0.1:{port + 1}"):
        with pytest.raises(InvalidStatus) as e:
            connect(f"ws://127.0.0.1:{port}/?token={token}", subprotocols=sub, origin=origin, open_timeout=10)
        assert e.value.response.status_code == 403, origin
    # No token, a wrong token: refused.
    for url in (f"ws://127.0.0.1:{port}/", f"ws://127.0.0.1:{port}/?token=wrong"):
        with pytest.raises(InvalidStatus) as e:
            connect(url, subprotocols=sub, origin=own, open_timeout=10)
        assert e.value.response.status_code == 403
    # DNS rebinding: a foreign Host name is refused (the Origin matches it, the token is right).
    st, _, _ = _handshake(
        port, f"/?token={token}", {"Host": f"rebind.example:{port}", "Origin": f"http://rebind.example:{port}"}
    )
    assert st == 403
    # The right origin (or localhost) with the token is accepted.
    for origin in (own, f"http://localhost:{port}", None):
        ws = connect(f"ws://127.0.0.1:{port}/?token={token}", subprotocols=sub, origin=origin, open_timeout=10)
        ws.close()
    # The page: 403 without the token; with it, 200 and the token as a port-specific cookie...
    st, _, body = _handshake(port, "/", websocket=False)
    assert st == 403 and b"token" in body
    st, hdr, body = _handshake(port, f"/?token={token}", websocket=False)
    assert st == 200 and b"<html" in body
    cookie = hdr["Set-Cookie"]
    assert cookie.startswith(f"pih_token_{port}={token};") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    # ... which the page's websocket (opened without the query string) presents.
    st, _, _ = _handshake(port, "/", {"Origin": own, "Cookie": f"pih_token_{port}={token}"})
    assert st == 101
    st, _, _ = _handshake(port, "/", {"Origin": own, "Cookie": f"pih_token_{port + 1}={token}"})
    assert st == 403
    assert app.guard.refused > 0


def test_guard_rules_for_other_binds():
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    from viewer.guard import ConnectionGuard

    def req(host, origin=None, path="/?token=t"):
        h = Headers({"Host": host})
        if origin:
            h["Origin"] = origin
        return Request(path, h)

    g = ConnectionGuard("0.0.0.0", token="t")
    g.port = 8080
    assert g.refusal(req("myhost:8080", "http://myhost:8080")) is None
    assert g.refusal(req("192.168.1.5:8080")) is None
    assert g.refusal(req("myhost:8080", "http://evil.example:8080")) == "foreign Origin"
    assert g.refusal(req("myhost:8080", path="/")) == "missing or wrong token"
    assert g.refusal(req("myhost:9999")) == "unexpected Host header"
    g = ConnectionGuard("192.168.1.5", token="t")
    g.port = 8080
    assert g.refusal(req("192.168.1.5:8080", "https://192.168.1.5:8080")) is None
    assert g.refusal(req("localhost:8080")) == "unexpected Host header"
    g = ConnectionGuard("::1", token="t")
    g.port = 8080
    assert g.refusal(req("[::1]:8080", "http://localhost:8080")) is None


def test_wrong_kind_checkpoint_is_one_line_error(tmp_path, scenes_dir, monkeypatch, capsys):
    bad = tmp_path / "bad.pt"
    torch.save({"weights": torch.zeros(3)}, bad)
    with pytest.raises(CheckpointError) as e:
        ViewerApp(scenes_dir, checkpoint=bad, port=0, session_recording=False)
    assert "\n" not in str(e.value) and "not a PiH checkpoint" in str(e.value)
    text = tmp_path / "text.pt"
    text.write_text("hello")
    with pytest.raises(CheckpointError):
        ViewerApp(scenes_dir, checkpoint=None, compare_checkpoint=text, port=0, session_recording=False)
    # Through the CLI: one line on stderr and exit code 2, before any server starts.
    from pih import cli

    monkeypatch.setattr(
        sys,
        "argv",
        ["pih", "view", "--scenes", str(scenes_dir), "--checkpoint", str(bad), "--no-session-recording", "--port", "0"],
    )
    with pytest.raises(SystemExit) as ex:
        cli.main()
    assert ex.value.code == 2
    err = [x for x in capsys.readouterr().err.strip().splitlines() if not x.startswith("pih: warning")]
    assert len(err) == 1 and err[0].startswith("pih: error: ") and "bad.pt" in err[0]


def test_missing_scenes_dir_is_one_line_error(tmp_path, checkpoints):
    with pytest.raises(PiHError, match="no such file"):
        ViewerApp(tmp_path / "nope", checkpoint=checkpoints["full"], port=0, session_recording=False)


# ------------------------------------------------------------------------------ scene browser


def test_unreadable_scenes_are_listed_and_skipped(app, tab):
    _, s = tab
    cat = app.catalog
    labels = cat.labels
    broken = [e for e in cat.entries if e.path.name.startswith("zz_")]
    assert len(broken) == 2 and all(e.error and e.label.startswith("⚠ ") and " — " in e.label for e in broken)
    assert "\n" not in broken[0].error
    assert tuple(s.g_scene.options) == tuple(labels)
    # Selecting one shows its error and keeps the current scene.
    cur = s.index
    assert s.select(index_of(app, "zz_map_only")) is False
    assert s.index == cur and "skipped unreadable scene" in s.g_status.content
    # Next from the last readable scene wraps around past the broken ones.
    last_ok = max(i for i, e in enumerate(cat.entries) if not e.error)
    s.select(last_ok)
    s.step(+1)
    assert not cat.entries[s.index].error and s.index != last_ok
    s.step(-1)
    assert s.index == last_ok


def test_select_scene_by_dropdown_and_buttons(app, tab):
    _, s = tab
    i = index_of(app, SCENES[2])
    s.g_scene.value = app.catalog.entries[i].label  # what the browser sends
    assert s.index == i and s.base.scenario_id == SCENES[2]
    assert app.catalog.entries[i].title and app.catalog.entries[i].title in s.g_desc.content
    lanes_i = s.nodes["/map/lanes"].points.copy()
    s.step(+1)
    assert s.index != i and s.g_scene.value == app.catalog.entries[s.index].label
    assert s.nodes["/map/lanes"].points.shape != lanes_i.shape or not np.allclose(s.nodes["/map/lanes"].points, lanes_i)


def test_paths_outside_the_scenes_dir_are_refused(app, tab, tmp_path):
    _, s = tab
    cur = s.index
    for p in ("/etc", "..", "../..", str(tmp_path), f"{SCENES[0]}/../..", str(SAMPLE_SCENES / SCENES[0])):
        assert s.open_path(p) is False, p
        assert s.index == cur
    assert "refused" in s.g_status.content
    link = app.catalog.root / "zz_link_out"
    try:
        link.symlink_to(SAMPLE_SCENES / SCENES[0])
        with pytest.raises(PiHError, match="refused"):
            app.catalog.resolve("zz_link_out")
    finally:
        link.unlink()
    s.g_open_path.value = SCENES[1]
    s._on_open()
    assert s.base.scenario_id == SCENES[1]
    # A dropdown value that is not one of the listed labels is refused too.
    s.g_scene.value = "../../etc"
    assert s.base.scenario_id == SCENES[1] and "not a listed scene" in s.g_status.content


def test_scene_without_future_says_so(app, tab):
    _, s = tab
    s.select(index_of(app, "nofuture_000"))
    assert s.prediction is not None and s.metrics is None
    assert "no ground-truth future" in s.g_metrics.content
    assert "/agents/future_gt" not in s.nodes and "/pih/prediction/trajectories" in s.nodes
    assert s.compute_robustness() is None and "no ground-truth future" in s.g_robust_md.content


# ------------------------------------------------------------------------------ layers and model sliders


def test_first_scene_is_shown_on_connect(app, tab):
    _, s = tab
    assert s.timings[0].reason == "open" and s.timings[0].total_ms > 0
    assert app.catalog.first_readable() == index_of(app, "nofuture_000")


def test_layer_toggles_remove_and_restore_nodes(tab):
    _, s = tab
    # One checkbox per layer of the registry (pih.display.LAYERS), in its order, with its label and default.
    assert [lay.key for lay in LAYERS] == list(s.g_layers)
    assert all(s.g_layers[lay.key].label == lay.label and s.g_layers[lay.key].value == lay.default for lay in LAYERS)
    s.g_layers["paths"].value = False
    assert "/pih/lateral/paths" not in s.nodes and s.client.scene.get_handle_by_name("/pih/lateral/paths") is None
    s.g_layers["lanes"].value = False
    assert "/map/lanes" not in s.nodes
    s.g_layers["final"].value = False
    assert not any(n.startswith("/pih/prediction/") for n in s.nodes)
    s.g_layers["decoded"].value = True
    s.g_layers["free_anchors"].value = True
    assert "/pih/decoder/trajectories" in s.nodes and "/pih/anchors/free_move" in s.nodes
    for k in ("paths", "lanes", "final"):
        s.g_layers[k].value = True
    assert {"/pih/lateral/paths", "/map/lanes", "/pih/prediction/trajectories"} <= set(s.nodes)
    # Layers do not re-run the model.
    n = len(s.timings)
    s.g_layers["goals"].value = False
    assert len(s.timings) == n


def test_selector_sliders(tab):
    _, s = tab
    s.g_layers["decoded"].value = True
    s.g_paths.value = 3
    s.g_goals.value = 5
    o = s.prediction.output
    assert tuple(o.decoded.shape[1:3]) == (3, 5)
    assert int(o.mode_valid.sum()) == 15  # L̄·M̄ decoded trajectories
    f = o.decoded.shape[3]
    assert s.nodes["/pih/decoder/trajectories"].points.shape[0] == 15 * (f - 1)
    assert s.nodes["/pih/lateral/paths"].points.shape[0] == 3 * (o.path_xy.shape[2] - 1)
    s.g_modes.value = 4
    assert s.prediction.output.trajectories.shape[1] == 4
    assert not any(n.startswith("/pih/prediction/labels/") and int(n.rsplit("/", 1)[1]) >= 4 for n in s.nodes)
    assert "(K=4)" in s.g_metrics.content
    s.g_paths.value, s.g_goals.value, s.g_modes.value = 16, 30, 12
    assert tuple(s.prediction.output.decoded.shape[1:3]) == (16, 30)
    assert "L̄=16 M̄=30 K=12" in s.timings[-1].reason


# ------------------------------------------------------------------------------ map editing


def test_click_on_a_lane_drops_and_restores_it(app, tab):
    c, s = tab
    s.select(index_of(app, SCENES[1]))
    before = s.prediction
    lid = lane_on_path(s)
    mid = s.drawing.lane_midpoint(lid)
    n = len(s.timings)
    c.click((mid[0] + 0.3, mid[1] - 0.2, 150.0), (0.0, 0.0, -1.0))  # as the browser sends it
    wait_for(lambda: len(s.timings) > n)
    assert lid in s.dropped and s.last_click["lane"] == lid
    assert lid not in set(s.prediction.scene.lanes.lane_id.tolist())
    assert lid in set(before.scene.lanes.lane_id.tolist())
    assert "/map/lanes_dropped" in s.nodes
    assert s.nodes["/map/lanes"].points.shape[0] < len(s.drawing.boundary_segments) + len(s.drawing.centre_segments)
    assert s.prediction is not before
    assert not np.array_equal(s.prediction.features.x_road, before.features.x_road)
    assert str(lid) in s.g_edits.content and f"drop lane {lid}" == s.timings[-1].reason
    t = s.timings[-1]
    assert t.total_ms > 0 and t.network_ms > 0 and "event → prediction sent" in s.g_timing.content
    # Click again: restored, and the prediction is the original one again (cached).
    n = len(s.timings)
    c.click((mid[0], mid[1], 150.0), (0.0, 0.0, -1.0))
    wait_for(lambda: len(s.timings) > n)
    assert lid not in s.dropped and "/map/lanes_dropped" not in s.nodes
    assert s.prediction is before and s.timings[-1].cached
    # A click far from any lane changes nothing.
    assert s.on_scene_click((5000.0, 5000.0, 100.0), (0.0, 0.0, -1.0)) is None and not s.dropped


def test_drop_rate_slider_applies_the_protocol_and_reset(app, tab):
    _, s = tab
    s.select(index_of(app, SCENES[1]))
    s.g_rate.value = 10
    expect = set(map_drop_lane_ids(s.base, 0.10, 0, future_len=app.future_steps).tolist())
    assert expect and s.dropped == expect
    assert s.prediction.scene.lanes.num_lanes == s.base.lanes.num_lanes - len(expect)
    s.g_seed.value = 3
    assert s.dropped == set(map_drop_lane_ids(s.base, 0.10, 3, future_len=app.future_steps).tolist())
    s.g_rate.value = 4
    assert s.dropped == set(map_drop_lane_ids(s.base, 0.04, 3, future_len=app.future_steps).tolist())
    # Restoring a protocol lane by clicking, then reset.
    lid = sorted(s.dropped)[0]
    s.toggle_lane(lid)
    assert lid not in s.dropped
    s.reset()
    assert not s.dropped and s.g_rate.value == 0 and "/map/lanes_dropped" not in s.nodes
    assert s.prediction.scene.lanes.num_lanes == s.base.lanes.num_lanes


def test_compare_mode_overlays_the_second_model(app, tab):
    _, s = tab
    s.select(index_of(app, SCENES[1]))
    s.g_rate.value = 10
    s.g_compare.value = True
    assert s.compare_prediction is not None  # on the same edited map
    assert np.array_equal(s.compare_prediction.scene.lanes.lane_id, s.prediction.scene.lanes.lane_id)
    assert s.prediction.scene.lanes.num_lanes < s.base.lanes.num_lanes
    assert app.compare_predictor.name == "road_only"
    traj = s.nodes["/compare/prediction/trajectories"]
    assert tuple(traj.colors.reshape(-1, 3)[0]) == draw.COMPARE
    assert tuple(s.nodes["/pih/prediction/trajectories"].colors.reshape(-1, 3)[0]) == draw.FULL
    assert "/compare/prediction/labels/0" in s.nodes
    assert "| road_only |" in s.g_metrics.content.splitlines()[0]
    k = multi_mode_key(s.metrics)
    assert f"{s.compare_metrics[k]['minFDE']:.2f}" in s.g_metrics.content
    s.g_compare.value = False
    assert s.compare_prediction is None and not any(n.startswith("/compare/") for n in s.nodes)


def test_robustness_plot(app, tab):
    _, s = tab
    s.select(index_of(app, SCENES[1]))
    res = s.compute_robustness()
    from pih.evaluate import ROBUSTNESS_RATES

    assert res["rates"] == list(ROBUSTNESS_RATES) and set(res["models"]) == {"PiH", "road_only"}
    assert all(len(v["minADE"]) == len(ROBUSTNESS_RATES) for v in res["models"].values())
    plot = s.g_robust_plot
    assert plot is not None and len(plot.data) == 5 and np.allclose(plot.data[0], np.asarray(ROBUSTNESS_RATES) * 100)
    assert "road_only" in s.g_robust_md.content


def test_two_tabs_do_not_fight(app, tab):
    c1, s1 = tab
    before = set(app.sessions)
    c2 = HeadlessClient(app.url)
    try:
        s2 = app.wait_for_session(timeout=60, exclude=before)
        assert s2 is not s1
        s1.select(index_of(app, SCENES[1]))
        s2.select(index_of(app, SCENES[2]))
        lid = lane_on_path(s1)
        s1.toggle_lane(lid)
        s1.g_layers["paths"].value = False
        assert lid in s1.dropped and not s2.dropped
        assert "/pih/lateral/paths" in s2.nodes and "/pih/lateral/paths" not in s1.nodes
        assert s1.base.scenario_id == SCENES[1] and s2.base.scenario_id == SCENES[2]
        assert s2.client.scene.get_handle_by_name("/map/lanes_dropped") is None
        # Concurrent edits from both tabs (the thread pool runs callbacks in parallel).
        import threading

        th = [
            threading.Thread(target=s1.set_drop_rate, args=(6, 1)),
            threading.Thread(target=s2.set_drop_rate, args=(2, 5)),
        ]
        for t in th:
            t.start()
        for t in th:
            t.join(60)
        assert s1.drop_rate_pct == 6 and s2.drop_rate_pct == 2
        assert s2.dropped == set(map_drop_lane_ids(s2.base, 0.02, 5, future_len=app.future_steps).tolist())
    finally:
        c2.close()


def test_a_failing_prediction_shows_its_error(app, tab, monkeypatch):
    _, s = tab

    def boom(scene, sel):
        raise RuntimeError("simulated network failure\nsecond line")

    monkeypatch.setattr(app.predictor, "predict", boom)
    app.clear_prediction_cache()
    s.g_paths.value = 2
    assert s.prediction is None and "prediction failed: RuntimeError: simulated network failure" in s.g_status.content
    assert "second line" not in s.g_status.content and "/pih/prediction/trajectories" not in s.nodes
    assert "/map/lanes" in s.nodes
    monkeypatch.undo()
    s.g_paths.value = 3
    assert s.prediction is not None and s.error is None and "/pih/prediction/trajectories" in s.nodes


def test_edit_latency_is_measured(app, tab):
    """The median event -> prediction-sent time over 12 fresh edits (no cache hits)."""
    from viewer.latency import measure

    c, s = tab
    s.select(index_of(app, SCENES[1]))
    app.clear_prediction_cache()
    res = measure(app, c, s, edits=12)
    assert res["fresh_predictions"] == 12
    print(
        f"\nviewer edit latency: median {res['median_total_ms']:.1f} ms (network {res['median_network_ms']:.1f}, "
        f"drawing {res['median_drawing_ms']:.1f})"
    )
    assert res["median_total_ms"] < 400  # goal < 100 ms on an idle CPU; loose for shared CI machines


# ------------------------------------------------------------------------------ recording


def test_record_button_and_session_recording(scenes_dir, checkpoints, tmp_path):
    pytest.importorskip("pih.record")
    rec_dir = tmp_path / "rec"
    a = ViewerApp(
        scenes_dir,
        checkpoint=checkpoints["full"],
        compare_checkpoint=checkpoints["road_only"],
        port=0,
        record_dir=rec_dir,
        session_recording=True,
    ).start()
    try:
        assert a.recorder is not None and a.recorder.error is None, a.recorder and a.recorder.error
        c = HeadlessClient(a.url)
        s = a.wait_for_session(timeout=60)
        s.select(index_of(a, SCENES[1]))
        s.toggle_lane(lane_on_path(s))
        s.set_compare(True)
        path = s.record()
        assert path is not None and path.is_file() and path.parent == rec_dir
        assert path.name.startswith(f"{SCENES[1]}_") and path.suffix == ".rrd" and path.stat().st_size > 0
        assert str(path.resolve()) in s.g_record_md.content
        a.recorder.flush()
        n = a.recorder.count
        assert n >= 3
        c.close()
    finally:
        a.stop()
    session = list(rec_dir.glob("session_*.rrd"))
    assert len(session) == 1 and session[0].stat().st_size > 0
    assert a.recorder.logged == n and a.recorder.error is None
    from rerun.chunk import RrdReader

    chunks = list(RrdReader(session[0]).stream())
    assert any("edit" in ch.timeline_names for ch in chunks)


@pytest.mark.parametrize("sid", ["../../x", "/abs/x", "a\x00b", ""])
def test_record_names_from_data_stay_in_the_folder(app, tab, sid):
    """The scenario id only names the recording: ``../../x``, absolute ids, NUL and empty ids
    write a safely named file in the recordings folder and nowhere else."""
    pytest.importorskip("pih.record")
    c, s = tab
    rec_dir = app.record_dir.resolve()
    outside = {p for p in rec_dir.parent.parent.rglob("*")}
    with s.lock:
        s.base = s.base.replace(scenario_id=sid)
    path = s.record()
    assert path is not None, s.g_record_md.content
    assert path.resolve().parent == rec_dir and path.is_file() and path.stat().st_size > 0
    assert "\x00" not in path.name and ".." not in path.name and path.name.endswith(".rrd")
    assert not list(rec_dir.glob(".*.partial"))  # written under a temp name, then renamed
    import os

    # The Scenes table fills its results cache in the background: that folder is not the recorder's.
    results = Path(os.environ.get("PIH_RESULTS_CACHE", "/nonexistent")).resolve()
    new = {p for p in rec_dir.parent.parent.rglob("*") if not p.resolve().is_relative_to(results)} - outside
    assert new == {path.resolve()} or new == {path}


def test_record_file_is_renamed_into_place(tmp_path, app, tab, monkeypatch):
    """record_prediction_file writes a temporary name and renames it; a failure leaves nothing."""
    record = pytest.importorskip("pih.record")
    c, s = tab
    out = record.record_prediction_file(s.prediction, tmp_path / "a.rrd", "test")
    assert out == tmp_path / "a.rrd" and out.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.rrd"]

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(record, "_record_scene", boom)
    with pytest.raises(RuntimeError):
        record.record_prediction_file(s.prediction, tmp_path / "b.rrd", "test")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.rrd"]


# ------------------------------------------------------------------------------ drawing helpers


def test_triangulation_and_colours():
    poly = np.array([[0, 0], [4, 0], [4, 4], [2, 1.5], [0, 4]], dtype=float)  # concave
    f = draw.triangulate_polygon(poly)
    assert f.shape == (3, 3)
    tri = poly[f]
    area = (
        0.5
        * np.abs(
            (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
            - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
        ).sum()
    )
    x, y = poly[:, 0], poly[:, 1]
    assert np.isclose(area, 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))
    c = draw.prob_colors(np.array([0.0, 0.5, 1.0]))
    assert c.dtype == np.uint8 and c.shape == (3, 3) and (c[0] != c[2]).any()
    assert draw.cluster_colors(np.array([0, 1, -1])).dtype == np.uint8


def _tri_area(poly: np.ndarray, faces: np.ndarray) -> float:
    tri = poly[faces]
    return float(
        0.5
        * np.abs(
            (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
            - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
        ).sum()
    )


def _shoelace(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def test_large_polygon_triangulates_exactly():
    """A 20k-point star-shaped (concave) polygon: earcut covers exactly its area. (It took 28 s in
    the old pure-Python ear clipping; no timing is asserted here.)"""
    t = np.linspace(0, 2 * np.pi, 20_000, endpoint=False)
    r = 100 + 20 * np.sin(37 * t)
    poly = np.stack([r * np.cos(t), r * np.sin(t)], 1)
    for p in (poly, poly[::-1], np.concatenate([poly, poly[:1]])):  # either orientation, closed ring
        f = draw.triangulate_polygon(p)
        assert f.shape == (19_998, 3) and f.max() < 20_000
        assert np.isclose(_tri_area(p, f), _shoelace(p[:20_000]), rtol=1e-9)
    assert draw.triangulate_polygon(np.array([[0, 0], [1, 1]])).shape == (0, 3)
    assert draw.triangulate_polygon(np.array([[0, 0], [1, np.nan], [1, 0]])).shape == (0, 3)


def test_scene_drawing_caps_what_one_scene_sends(app, monkeypatch):
    scene = app.catalog.scene(index_of(app, SCENES[1]))
    full = draw.SceneDrawing(scene)
    assert full.notes == []
    monkeypatch.setattr(draw, "MAX_LANES", 5)
    monkeypatch.setattr(draw, "MAX_POLYLINE_POINTS", 3)
    d = draw.SceneDrawing(scene)
    assert len(d.lane_id) == 5 and len(d.boundary_segments) <= 2 * 5 * 2
    assert any("5 lanes nearest" in n for n in d.notes) and any("boundaries simplified" in n for n in d.notes)
    # The kept lanes are the nearest to the focal agent.
    near = np.linalg.norm(full.centerline, axis=-1).min(-1)
    assert set(d.lane_id.tolist()) == set(full.lane_id[np.argsort(near)[:5]].tolist())
    t = np.linspace(0, 2 * np.pi, 5000, endpoint=False)
    ring = np.stack([np.cos(t), np.sin(t)], 1)
    notes: list[str] = []
    kept = draw.bound_polygons(
        [ring * 10, ring * 10 + 1000, ring * 5], "drivable-area", notes, max_points=1000, max_total=2500
    )
    assert len(kept) == 2 and all(len(p) <= 1000 for p in kept)
    assert max(np.abs(p).max() for p in kept) < 20  # the far one is left out
    assert len(notes) == 2


def test_two_tabs_opening_a_scene_build_its_drawing_once(app, monkeypatch):
    import threading

    i = index_of(app, SCENES[2])
    scene = app.catalog.scene(i)
    with app._cache_lock:
        app._drawings.clear()
    calls = []
    real = app.build_drawing

    def slow_build(sc):
        calls.append(sc)
        time.sleep(0.3)  # both tabs arrive while the first computes
        return real(sc)

    monkeypatch.setattr(app, "build_drawing", slow_build)
    out = []
    threads = [threading.Thread(target=lambda: out.append(app.drawing(i, scene))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert len(calls) == 1 and len(out) == 2 and out[0] is out[1]
    # Two real tabs opening it: still no new build.
    before = set(app.sessions)
    c1, c2 = HeadlessClient(app.url), HeadlessClient(app.url)
    try:
        for _ in range(2):
            s = app.wait_for_session(timeout=60, exclude=before)
            before.add(s.client.client_id)
            assert s.select(i) and s.drawing is out[0]
    finally:
        c1.close()
        c2.close()
    # (a new tab first shows the first scene: that one may be built once now)
    assert [c.scenario_id for c in calls].count(scene.scenario_id) == 1


# ------------------------------------------------------------------------------ session recording bounds


def _complete_rrd(path: Path) -> bool:
    """The file ends with Rerun's footer (written when the recording is closed cleanly)."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "RRD file has no footer" is a warning
        try:
            return len(list(RrdReader(path).stream())) > 0
        except Warning:
            return False


class _CountingRecorder:
    error = None
    note = ""

    def __init__(self) -> None:
        self.logged: list[str] = []

    def log(self, pred, label, compare):
        self.logged.append(label)
        return len(self.logged) - 1


def test_cached_predictions_are_not_logged_again(app, tab):
    c, s = tab
    fake = _CountingRecorder()
    app.recorder = fake
    try:
        app.clear_prediction_cache()
        lid = lane_on_path(s)
        s.toggle_lane(lid)  # new prediction: logged
        assert len(fake.logged) == 1 and f"drop lane {lid}" in fake.logged[0]
        s.toggle_lane(lid)  # back to the unedited map: new for this cache, logged
        s.toggle_lane(lid)  # dropped again: the cached prediction, not logged
        s.toggle_lane(lid)
        assert len(fake.logged) == 2 and s.timings[-1].cached
        s.set_layer("goals", False)  # a redraw, no prediction at all
        s.set_layer("goals", True)
        s.select(s.index)  # the same scene again: cached
        assert len(fake.logged) == 2
        s.set_compare(True)  # the compared model's prediction is new: logged with the cached one
        assert len(fake.logged) == 3
    finally:
        app.recorder = None
        s.set_compare(False)


def test_session_queue_is_bounded(tmp_path, monkeypatch):
    """A recorder that falls behind drops (and counts) predictions instead of queueing without end."""
    import types

    import viewer.session.recording as va

    release = threading.Event()
    logged = []

    class SlowRecorder:
        def __init__(self, path, app_id="pih"):
            pass

        def log_prediction(self, pred, index, label, compare):
            release.wait(30)
            logged.append(index)

        def flush(self):
            pass

        def close(self):
            pass

    monkeypatch.setattr(va, "_record_module", lambda: types.SimpleNamespace(SceneRecorder=SlowRecorder))
    r = va.SessionRecorder(tmp_path / "s.rrd", max_queue=3)
    try:
        got = [r.log(object(), f"edit {i}", None) for i in range(20)]
        queued = [g for g in got if g is not None]
        # At most the queue plus the one the worker holds; the rest dropped and counted.
        assert 3 <= len(queued) <= 4 and r.dropped == 20 - len(queued) and "not logged" in r.note
        assert queued == list(range(len(queued)))  # edit indices stay contiguous
    finally:
        release.set()
        r.close()
    assert logged == queued and r.logged == len(queued)


def test_session_recording_stops_at_its_size_cap(app, tab, tmp_path):
    pytest.importorskip("pih.record")
    import viewer.app as va

    c, s = tab
    r = va.SessionRecorder(tmp_path / "session.rrd", max_bytes=50_000)
    try:
        for i in range(40):
            r.log(s.prediction, f"edit {i}", None)
            r.flush()
            if r.stopped:
                break
        assert r.stopped and "cap" in r.note and "--session-recording-max-mb" in r.note
        n = r.logged
        assert 1 <= n < 40
        assert r.log(s.prediction, "after the cap", None) is None and r.skipped >= 1
        size = (tmp_path / "session.rrd").stat().st_size
        assert _complete_rrd(tmp_path / "session.rrd")  # closed with its footer at the cap
        # The app shows the note in every tab's status line.
        app.recorder = r
        try:
            s.update(reason="after cap")
            assert "session recording stopped" in s.g_status.content
        finally:
            app.recorder = None
    finally:
        r.close()
    assert (tmp_path / "session.rrd").stat().st_size == size and r.logged == n


def test_sigterm_closes_the_session_recording(tmp_path, checkpoints):
    """`pih view` ended by SIGTERM (kill, docker stop) writes the session recording's footer."""
    pytest.importorskip("pih.record")
    import os
    import signal
    import subprocess

    rec = tmp_path / "rec"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pih.cli",
            "view",
            "--scenes",
            str(SAMPLE_SCENES),
            "--port",
            "0",
            "--checkpoint",
            str(checkpoints["full"]),
            "--compare-checkpoint",
            str(checkpoints["road_only"]),
            "--record-dir",
            str(rec),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = p.stdout.readline()
        assert line.startswith("PiH viewer on http://127.0.0.1:"), (line, p.stderr.read() if p.poll() else "")
        url = line.split()[3]
        c = HeadlessClient(url)  # opens the first scene: one new prediction to log
        files = []
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            files = list(rec.glob("session_*.rrd"))
            if files and files[0].stat().st_size > 20_000:
                break
            time.sleep(0.1)
        c.close()
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, err
    assert "session recording closed" in err
    assert len(files) == 1 and _complete_rrd(files[0])


# ------------------------------------------------------------------------------ hostile input


def test_a_nul_byte_in_a_typed_path_is_a_one_line_error(app, tab):
    c, s = tab
    with pytest.raises(PiHError, match="NUL"):
        app.catalog.resolve("synth_101\x00000")
    cur = s.index
    assert s.open_path("synth_101\x00000") is False
    assert s.index == cur and "NUL byte" in s.g_status.content and "\x00" not in s.g_status.content
    s.g_open_path.value = "../\x00x"
    s._on_open()  # the UI callback: no exception escapes
    assert "NUL byte" in s.g_status.content


def test_symlinks_out_of_the_scenes_folder_are_not_read(tmp_path):
    from viewer.catalog import SceneCatalog

    root, outside = tmp_path / "scenes", tmp_path / "outside"
    root.mkdir()
    shutil.copytree(SAMPLE_SCENES / SCENES[0], root / SCENES[0])
    shutil.copytree(SAMPLE_SCENES / SCENES[1], outside / SCENES[1])
    shutil.copytree(SAMPLE_SCENES / SCENES[2], outside / SCENES[2])
    # A scene folder whose files link out of the root, and a scene folder that is a link out.
    (root / SCENES[1]).mkdir()
    for f in (outside / SCENES[1]).iterdir():
        (root / SCENES[1] / f.name).symlink_to(f)
    (root / SCENES[2]).symlink_to(outside / SCENES[2], target_is_directory=True)
    cat = SceneCatalog(root)
    names = {e.name: e for e in cat.entries}
    # The linked-out folder is either not listed or listed as refused; it can't be opened by path.
    assert SCENES[0] in names and SCENES[1] in names
    with pytest.raises(PiHError, match="refused"):
        cat.resolve(SCENES[2])
    ok = next(i for i, e in enumerate(cat.entries) if e.name == SCENES[0])
    assert cat.readable(ok)
    for name in [n for n in SCENES[1:3] if n in names]:
        i = next(k for k, e in enumerate(cat.entries) if e.name == name)
        assert not cat.readable(i)
        with pytest.raises(PiHError, match="symlink"):
            cat.scene(i)
        assert "symlink" in cat.entries[i].label and "outside the scenes folder" in cat.entries[i].error
    # A link that stays inside the root is fine.
    (root / "inner").mkdir()
    for f in (root / SCENES[0]).iterdir():
        (root / "inner" / f.name).symlink_to(f)
    cat = SceneCatalog(root)
    assert cat.readable(next(i for i, e in enumerate(cat.entries) if e.name == "inner"))


def test_index_markdown_cannot_load_external_images(app, tab, monkeypatch):
    from viewer.mdsafe import md_code, md_text, safe_markdown

    hostile = (
        'Nice **scene** ![x](http://evil.example/a.png) <img src="http://evil.example/b.png"> '
        "![y][ref] <http://evil.example/auto> [a link](http://example.org)\n\n[ref]: http://evil.example/c.png"
    )
    out = safe_markdown(hostile)
    assert "![" not in out and "<img" not in out and "<http" not in out and "evil.example/c.png" not in out
    assert "**scene**" in out and "[a link](http://example.org)" in out and "x" in out
    assert "![" not in safe_markdown("![a](![b](http://e/x.png))") and "\x00" not in safe_markdown("a\x00b")
    assert md_text("![t](http://e/x.png)<b>") == "\\!\\[t\\](http://e/x.png)&lt;b&gt;"
    assert md_code("a`b\nc") == "`a'b c`"
    c, s = tab
    i = s.index
    e = app.catalog.entries[i]
    monkeypatch.setattr(e, "title", '<img src="http://evil.example/t.png">![t](http://evil.example/t2.png)')
    monkeypatch.setattr(e, "description", hostile)
    s.select(i)
    content = s.g_desc.content
    assert "![" not in content and "<img" not in content and "<http" not in content, content
