"""`pih view`: any agent as the target, and time scrubbing (issue 11, parts 3 and 4).

Server side, as in test_app: the app runs in-process and a headless websocket client is the
tab. The scene is synth_102 (21 agents, 110 steps, current step 49): agent rows 2 (valid to
step 81), 4 (to 34), 14 (from 42) give the awkward cases.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from pih.display import Z
from pih.scene import map_drop_lane_ids
from tests.viewer.test_app import app, checkpoints, index_of, scenes_dir, wait_for  # noqa: F401 - fixtures
from viewer import draw
from viewer.headless import HeadlessClient

SCENE = "synth_102_000000"


@pytest.fixture
def tab(app):  # noqa: F811
    before = set(app.sessions)
    c = HeadlessClient(app.url)
    s = app.wait_for_session(timeout=60, exclude=before)
    s.select(index_of(app, SCENE))
    yield c, s
    s.set_playing(False)
    c.close()


@pytest.fixture
def calls(app, monkeypatch):  # noqa: F811
    """Counts calls of the main model's Predictor.predict (the cache is emptied first)."""
    app.clear_prediction_cache()
    n = {"predict": 0}
    real = app.predictor.predict

    def counting(scene, sel, **kw):
        n["predict"] += 1
        return real(scene, sel, **kw)

    monkeypatch.setattr(app.predictor, "predict", counting)
    return n


def pos(s, agent: int, step: int) -> np.ndarray:
    return s.base.agents.position_m[agent, step]


def label_of(s, agent: int) -> str:
    return next(lbl for lbl, a in s._target_labels.items() if a == agent)


def focal_mesh_centre(s) -> np.ndarray:
    return s.nodes["/agents/focal"].vertices[:, :2].mean(0) + s.drawing.origin


# ------------------------------------------------------------------------------ any target agent


def test_target_dropdown_lists_valid_agents_focal_first(tab):
    _, s = tab
    opts = list(s.g_target.options)
    ag, step = s.base.agents, s.base.current_step
    assert opts[0].startswith(f"{ag.track_id[s.base.focal_index]} · vehicle · focal")
    assert s.g_target.value == opts[0]
    rows = [s._target_labels[o] for o in opts]
    assert all(ag.valid[a, step] and ag.valid[a, step - 19 : step + 1].sum() >= 2 for a in rows)
    assert 4 not in rows and 5 not in rows  # gone before the current step
    assert sorted(rows) == [a for a in range(ag.num_agents) if ag.valid[a, step]]
    for o in opts:
        a = s._target_labels[o]
        assert o.startswith(f"{ag.track_id[a]} · {ag.object_type[a]}")
        assert ("★ scored" in o) == (int(ag.object_category[a]) == 2)
    marked = [("★" in o) for o in opts[1:]]
    assert marked == sorted(marked, reverse=True)  # scored agents before the rest


def test_switching_target_moves_the_prediction_and_cache_tells_targets_apart(app, tab, calls):  # noqa: F811
    _, s = tab
    s.update(reason="fresh")  # cache emptied: predicts the focal again
    first = s.prediction
    n = calls["predict"]
    tid = str(s.base.agents.track_id[7])
    s.g_target.value = label_of(s, 7)  # as the browser sends it
    assert s.target == 7 and s.prediction.scene.focal_track_id == tid and calls["predict"] == n + 1
    assert tid in s.g_status.content and tid in s.g_time_md.content
    here = pos(s, 7, 49)
    assert np.allclose(s.prediction.features.origin_m, here)
    w = s.prediction.world_trajectories()
    assert np.linalg.norm(w[:, 0] - here, axis=-1).max() < 4.0
    assert np.linalg.norm(w[:, 0] - pos(s, 0, 49), axis=-1).min() > 6.0  # not the old focal's
    # Every layer follows: the filled box, the blue history and the ground-truth future.
    assert np.linalg.norm(focal_mesh_centre(s) - here) < 0.5
    h = s.nodes["/agents/history"]
    blue = (h.colors.reshape(-1, 2, 3)[:, 0] == draw.FOCAL).all(-1)
    blue_xy = h.points[blue].reshape(-1, 3)[:, :2] + s.drawing.origin
    assert blue.any() and np.linalg.norm(blue_xy - pos(s, 7, 49), axis=-1).min() < 1e-3
    assert np.linalg.norm(blue_xy - pos(s, 0, 49), axis=-1).min() > 1.0
    fut = s.nodes["/agents/future_gt_end"].points[0, :2] + s.drawing.origin
    assert np.allclose(fut, pos(s, 7, 79), atol=1e-3)
    assert "minFDE" in s.g_metrics.content
    # The cache: back to the focal is the first prediction (no model run), then the target again.
    s.set_target(0)
    assert s.prediction is first and s.timings[-1].cached and calls["predict"] == n + 1
    s.set_target(7)
    assert s.prediction.scene.focal_index == 7 and s.timings[-1].cached and calls["predict"] == n + 1
    keys = [k for k in app._pred_cache if k[0] == id(app.predictor) and k[1] == s.index]
    assert {k[3] for k in keys} >= {0, 7}


def test_invalid_target_is_refused_with_a_note(tab, calls):
    _, s = tab
    before, n = s.prediction, calls["predict"]
    assert s.set_target(4) is False  # its track ended at step 34
    assert "not valid at step 49" in s.g_status.content
    assert s.target == 0 and s.prediction is before and calls["predict"] == n
    assert s.g_target.value.startswith(str(s.base.agents.track_id[0]))


def test_map_drop_protocol_uses_the_target_future(app, tab):  # noqa: F811
    _, s = tab
    s.set_target(13)
    s.set_drop_rate(10, 0)
    expect = set(map_drop_lane_ids(s.base.replace(focal_index=13), 0.10, 0, future_len=app.future_steps).tolist())
    assert expect and s.dropped == expect
    assert expect != set(map_drop_lane_ids(s.base, 0.10, 0, future_len=app.future_steps).tolist())


def test_click_on_an_agent_box_picks_it(tab):
    c, s = tab
    rows, _, centres, _ = s.drawing.boxes_at(s.frame)
    k = int(np.flatnonzero(rows == 13)[0])
    n = len(s.timings)
    c.click((centres[k][0], centres[k][1], 150.0), (0.0, 0.0, -1.0))
    wait_for(lambda: len(s.timings) > n)
    assert s.target == 13 and s.last_click["agent"] == 13 and not s.dropped
    assert "click on agent" in s.timings[-1].reason


# ------------------------------------------------------------------------------ time


def test_scrubbing_moves_the_drawn_agents_without_predicting(tab, calls):
    _, s = tab
    s.set_target(7)
    before, n = s.prediction, calls["predict"]
    boxes = s.nodes["/agents/boxes"].points.copy()
    s.g_frame.value = 70  # as the browser sends it
    assert s.frame == 70 and s.prediction is before and calls["predict"] == n
    moved = s.nodes["/agents/boxes"].points
    assert moved.shape != boxes.shape or not np.allclose(moved, boxes)
    assert np.linalg.norm(focal_mesh_centre(s) - pos(s, 7, 70)) < 0.5  # the target's box at frame 70
    want = s.drawing.agent_nodes(70, 7)[0].args["points"]
    assert np.array_equal(moved, want)
    # The target's outline is drawn again above every prediction layer, at its frame-70 box.
    outline = s.nodes["/agents/target_outline"].points
    assert (outline[..., 2] > Z["final"]).all() and (outline[..., 2] > Z["goals"]).all()
    assert np.linalg.norm(outline[..., :2].reshape(-1, 2).mean(0) + s.drawing.origin - pos(s, 7, 70)) < 1.5
    # Ground-truth future from the frame, history up to it.
    end = s.nodes["/agents/future_gt_end"].points[0, :2] + s.drawing.origin
    assert np.allclose(end, pos(s, 7, 100), atol=1e-3)
    hist = s.nodes["/agents/history"].points.reshape(-1, 3)[:, :2] + s.drawing.origin
    assert np.linalg.norm(hist - pos(s, 7, 70), axis=-1).min() < 1e-3
    assert np.linalg.norm(hist - pos(s, 7, 49), axis=-1).min() > 1e-3  # outside the 2 s trail now
    assert "Frame **70**" in s.g_time_md.content and "+2.1 s" in s.g_time_md.content
    # The prediction layers did not move.
    assert "/pih/prediction/trajectories" in s.nodes and s.prediction.scene.current_step == 49


def test_play_steps_the_frame_and_stops(app, tab, calls):  # noqa: F811
    c, s = tab
    n = calls["predict"]
    s.set_frame(100)
    s.set_playing(True)
    assert s.g_play.label == "⏸ Pause"
    wait_for(lambda: s.frame >= 104, timeout=10)
    wait_for(lambda: not s.playing, timeout=10)  # stops at the last frame
    assert s.frame == s.base.num_timesteps - 1 and s.g_play.label == "▶ Play"
    assert calls["predict"] == n
    # Play again from the end restarts at 0; Pause stops the thread.
    s.set_playing(True)
    wait_for(lambda: 2 <= s.frame < 50, timeout=10)
    s.set_playing(False)
    s._play_thread.join(2)
    assert not s._play_thread.is_alive()
    f = s.frame
    time.sleep(0.3)
    assert s.frame == f
    # Closing the tab ends its play thread.
    s.set_playing(True)
    th = s._play_thread
    c.close()
    wait_for(lambda: not th.is_alive(), timeout=10)


def test_predict_from_here_needs_history_and_a_valid_target(tab, calls):
    _, s = tab
    before, n = s.prediction, calls["predict"]
    s.set_frame(10)
    assert s.predict_from_here() is False
    assert "11 steps of history" in s.g_time_note.content and "needs 20" in s.g_time_note.content
    assert s.prediction is before and s.pred_step == 49 and calls["predict"] == n
    s.set_target(2)  # its track ends at step 81
    n = calls["predict"]
    s.set_frame(90)
    assert s.predict_from_here() is False and "not valid at step 90" in s.g_time_note.content
    s.set_target(14)  # appears at step 42
    s.set_frame(42)
    assert s.predict_from_here() is False and "1 observed step" in s.g_time_note.content
    assert s.pred_step == 49 and calls["predict"] == n + 1  # only the switch to agent 14 ran the model


def test_predict_from_here_moves_the_origin_and_back(tab, calls):
    _, s = tab
    s.set_target(7)
    at49 = s.prediction
    s.set_frame(70)
    n = calls["predict"]
    assert s.predict_from_here() is True and calls["predict"] == n + 1
    p = s.prediction
    assert p.scene.current_step == 70 and p.scene.focal_index == 7 and s.pred_step == 70
    assert np.allclose(p.features.origin_m, pos(s, 7, 70))
    assert np.linalg.norm(p.world_trajectories()[:, 0] - pos(s, 7, 70), axis=-1).max() < 4.0
    assert "current step 70" in s.g_status.content and "Prediction from step **70**" in s.g_time_md.content
    assert "minFDE" in s.g_metrics.content
    # The dropdown now lists the agents valid at step 70.
    rows = set(s._target_labels.values())
    assert rows == {a for a in range(s.base.agents.num_agents) if s._target_problem(a, 70) is None}
    s.back_to_own_step()
    assert s.pred_step == 49 and s.frame == 49 and s.target == 7
    assert s.prediction is at49 and s.timings[-1].cached and calls["predict"] == n + 1


def test_a_target_without_a_future_is_predicted_without_metrics(tab):
    _, s = tab
    s.set_target(2)  # valid to step 81: no 3 s future after step 60
    s.set_frame(60)
    assert s.predict_from_here() is True
    assert s.prediction is not None and s.metrics is None and s.error is None
    assert "No ground truth" in s.g_metrics.content and "PiH scores" in s.g_metrics.content
    assert "/pih/prediction/trajectories" in s.nodes
    # Back at the scene's own step: agent 2 is valid there and keeps being the target.
    s.back_to_own_step()
    assert s.target == 2 and s.metrics is not None


def test_step_buttons_move_the_frame_one_step_and_clamp(tab, calls):
    _, s = tab
    n = calls["predict"]
    s.set_frame(10)
    s.step_frame(+1)
    assert s.frame == 11 and s.g_frame.value == 11
    s.step_frame(-1)
    s.step_frame(-1)
    assert s.frame == 9
    s.step_frame(-100)
    assert s.frame == 0
    s.step_frame(+10_000)
    assert s.frame == s.base.num_timesteps - 1
    assert calls["predict"] == n  # stepping draws, it does not predict
    assert f"Frame **{s.frame}**" in s.g_time_md.content
