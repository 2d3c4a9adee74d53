"""The layer registry (pih.display.LAYERS) and the shared palette: every layer has a viewer
drawer and a recorder logger, and both sides draw the same thing in the same colour and order.

The viewer side is pure numpy (node specs, no server); the recorder side logs into a stand-in
stream that keeps the archetypes, so no file is written."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from itertools import combinations

import numpy as np
import pytest

from pih import display
from pih.display import LAYERS, STAGES
from viewer import draw
from viewer.layers import DRAWERS, layer_key, layer_specs, missing

rr = pytest.importorskip("rerun")

from pih import record  # noqa: E402


def test_every_layer_has_a_viewer_drawer_and_a_recorder_logger():
    keys = [lay.key for lay in LAYERS]
    assert len(set(keys)) == len(keys), "layer keys are unique"
    assert missing() == [], "layers without a viewer drawer (viewer/layers.py: @drawer)"
    assert set(DRAWERS) == set(keys)
    assert sorted(set(keys) - set(record.LOGGERS)) == [], "layers without a recorder logger (pih/record.py: @logger)"
    assert set(record.LOGGERS) == set(keys)
    for lay in LAYERS:
        assert lay.stage in STAGES and lay.label and isinstance(lay.default, bool)
        assert lay.node.startswith("/") and lay.node.count("/") >= 2, "viewer nodes are named as a tree"
        assert not lay.entity.startswith("/") and "/" in lay.entity
        assert DRAWERS[lay.key].layer is lay and record.LOGGERS[lay.key].layer is lay
        assert DRAWERS[lay.key].reads, "a drawer says what it reads (when to redraw)"
    # Prediction layers run in pipeline order after the scene's own.
    order = [STAGES.index(lay.stage) for lay in LAYERS]
    assert order == sorted(order)


def test_registering_a_drawer_or_logger_for_an_unknown_or_taken_key_fails():
    from viewer.layers import drawer

    with pytest.raises(KeyError, match="not a layer"):
        drawer("no_such_layer", "index")(lambda v: [])
    with pytest.raises(KeyError, match="two drawers"):
        drawer("lanes", "index")(lambda v: [])
    with pytest.raises(KeyError, match="not a layer"):
        record.logger("no_such_layer")(lambda ctx: None)
    with pytest.raises(KeyError, match="two loggers"):
        record.logger("lanes")(lambda ctx: None)
    with pytest.raises(ValueError, match="unknown stage"):
        display.Layer("x", "X", "no_stage", True, "/a/x", "a/x")


def test_layer_key_compares_predictions_by_identity():
    a, b = object(), object()
    v = {"index": 1, "dropped": frozenset({3}), "prediction": a, "compare_prediction": None}
    assert layer_key("lanes", v) == (1, frozenset({3}))
    assert layer_key("paths", v) == layer_key("paths", dict(v))
    assert layer_key("paths", v) != layer_key("paths", {**v, "prediction": b})
    assert layer_key("final", v) != layer_key("final", {**v, "compare_prediction": b})
    assert layer_specs("paths", {**v, "drawing": None}) == []


# ------------------------------------------------------------------------------ one palette, one order


class _Stream:
    """A recording-stream stand-in: keeps (layer key, entity, archetype) of every log call."""

    def __init__(self) -> None:
        self.key: str | None = None
        self.logs: list[tuple[str | None, str, object]] = []

    def log(self, entity: str, *archetypes, static: bool = False) -> None:
        self.logs += [(self.key, entity, a) for a in archetypes]


def _rgb(packed: list[int]) -> set[tuple[int, int, int]]:
    return {((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255) for c in packed}


def _arch_colours(a) -> list[int]:
    c = getattr(a, "colors", None)
    return [] if c is None else c.as_arrow_array().to_pylist()


def _spec_colours(sp: draw.NodeSpec) -> np.ndarray:
    c = sp.args.get("colors", sp.args.get("color"))
    return np.zeros((0, 3), np.uint8) if c is None else np.asarray(c, np.uint8).reshape(-1, 3)


def _spec_z(sp: draw.NodeSpec) -> float:
    for k in ("points", "vertices"):
        if k in sp.args:
            return float(np.asarray(sp.args[k])[..., 2].min())
    return float(sp.args["position"][2])


@pytest.fixture(scope="module")
def both_sides():
    """(viewer specs by layer, recorder logs by layer, stage geometry) of one sample scene with
    the compared model drawn too."""
    from pih.data.av2 import find_scenario_dirs
    from pih.predictor import Predictor
    from tests.conftest import SAMPLE_SCENES, read_quiet

    dirs = find_scenario_dirs(SAMPLE_SCENES)
    if not dirs:
        pytest.skip("needs a sample scene")
    scene = read_quiet(dirs[0])
    pred = Predictor.from_checkpoint(None).predict(scene)
    g = display.stage_geometry(pred)
    d = draw.SceneDrawing(scene)
    view = dict(
        index=0,
        drawing=d,
        dropped=frozenset(),
        frame=None,
        target=None,
        prediction=pred,
        compare_prediction=pred,
        stages=g,
        cmp_stages=g,
    )
    viewer = {lay.key: layer_specs(lay.key, view) for lay in LAYERS}

    stream = _Stream()
    loggers = dict(record.LOGGERS)

    def tagged(key, fn):
        def log(ctx):
            stream.key = key
            try:
                fn(ctx)
            finally:
                stream.key = None

        return log

    try:
        for key, lg in loggers.items():
            record.LOGGERS[key] = dataclasses.replace(lg, log=tagged(key, lg.log))
        origin = record.scene_origin(scene)
        record.log_map(stream, "R", scene, origin, static=True)
        record.log_tracks(stream, "R", scene, origin, static=True)
        record.log_boxes(stream, "R", scene, scene.current_step, origin)
        record.log_prediction_stages(stream, "R", pred, origin)
        record.log_prediction_stages(stream, "R/compare", pred, origin, compare=True)
    finally:
        record.LOGGERS.update(loggers)
    logs = defaultdict(list)
    for key, entity, arch in stream.logs:
        logs[key].append((entity, arch))
    assert None not in logs, "everything of the scene and stages is logged by a layer's logger"
    return viewer, logs, g


def test_viewer_and_recorder_pick_the_same_colour_for_the_same_thing(both_sides):
    viewer, logs, g = both_sides
    for key, specs in viewer.items():
        v = set(map(tuple, np.concatenate([_spec_colours(sp) for sp in specs] + [np.zeros((0, 3), np.uint8)])))
        r = set().union(*(_rgb(_arch_colours(a)) for _, a in logs[key]))
        assert v <= r, f"layer {key}: the viewer draws {v - r} that the recorder never uses"
    by_entity = {e: a for k in logs for e, a in logs[k]}
    # The target agent: blue on both sides (it was orange in Rerun), its future pink.
    assert display.FOCAL == draw.FOCAL
    focal_box = [sp for sp in viewer["agents"] if sp.name == "/agents/focal"][0]
    assert tuple(focal_box.args["color"]) == display.FOCAL
    hist = [e for e in by_entity if e.endswith("/history") and _rgb(_arch_colours(by_entity[e])) == {display.FOCAL}]
    assert len(hist) == 1
    assert _rgb(_arch_colours(by_entity[hist[0].replace("/history", "/future_gt")])) == {display.FUTURE_GT}
    # Final trajectories: full PiH green, the compared model orange, on both sides.
    assert _rgb(_arch_colours(by_entity["R/pih/prediction"])) == {display.FULL}
    assert _rgb(_arch_colours(by_entity["R/compare/pih/prediction"])) == {display.COMPARE}
    assert {tuple(c) for sp in viewer["final"] if sp.name.startswith("/pih/") for c in _spec_colours(sp)} == {
        display.FULL
    }
    assert {tuple(c) for sp in viewer["final"] if sp.name.startswith("/compare/") for c in _spec_colours(sp)} == {
        display.COMPARE
    }
    # Per item: each lateral path, each goal and each decoded trajectory's cluster.
    order = np.argsort(g.path_prob)
    per = g.paths.shape[1] - 1
    vp = _spec_colours(viewer["paths"][0]).reshape(-1, 2, 3)[::per, 0]  # first segment of each path
    rp = np.array(
        [[(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255] for c in _arch_colours(by_entity["R/pih/lateral/paths"])],
        np.uint8,
    )
    np.testing.assert_array_equal(vp, rp[order])
    rc = _rgb(_arch_colours(by_entity["R/pih/selector/clusters"]))
    assert rc == set(map(tuple, display.cluster_colors(g.decoded_cluster)))
    assert set(map(tuple, draw.cluster_colors(g.decoded_cluster))) == rc


def test_viewer_and_recorder_draw_in_the_same_order(both_sides):
    viewer, logs, _ = both_sides
    z = {k: min(_spec_z(sp) for sp in specs) for k, specs in viewer.items() if specs}
    rank = {}
    for k, items in logs.items():
        orders = [a.draw_order.as_arrow_array().to_pylist()[0] for _, a in items if getattr(a, "draw_order", None)]
        if orders:
            rank[k] = min(orders)
    both = sorted(set(z) & set(rank))
    assert len(both) >= 10
    for a, b in combinations(both, 2):
        assert np.sign(z[a] - z[b]) == np.sign(rank[a] - rank[b]), (a, b, z[a], z[b], rank[a], rank[b])
    assert list(display.Z) == sorted(display.Z, key=display.Z.get), "pih.display.Z is listed bottom to top"
