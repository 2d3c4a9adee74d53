"""Scene model: validation on construction, pure map editing, the map-drop protocol."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pih.errors import SceneError
from pih.scene import LaneGraph, drop_map, lanes_near_points, map_drop_lane_ids, transform_scene, without_lanes
from tests.helpers import straight_lanes, straight_scene


def test_nan_position_of_a_valid_step_is_rejected():
    s = straight_scene()
    pos = s.agents.position_m.copy()
    pos[1, 3, 0] = np.nan
    with pytest.raises(SceneError, match="position_m is not finite for track a1 at timestep 3"):
        dataclasses.replace(s.agents, position_m=pos)


def test_nan_in_an_invalid_step_is_allowed():
    s = straight_scene()
    pos, valid = s.agents.position_m.copy(), s.agents.valid.copy()
    pos[1, 3] = np.nan
    valid[1, 3] = False
    dataclasses.replace(s.agents, position_m=pos, valid=valid)


def test_focal_must_be_valid_at_current_step():
    s = straight_scene()
    valid = s.agents.valid.copy()
    valid[0, s.current_step] = False
    with pytest.raises(SceneError, match="not valid at the current step"):
        s.replace(agents=dataclasses.replace(s.agents, valid=valid))


def test_dangling_successor_is_rejected():
    with pytest.raises(SceneError, match="successor ids \\[999\\]"):
        LaneGraph.build(
            [1],
            [np.array([[0, 1], [10, 1]])],
            [np.array([[0, -1], [10, -1]])],
            [False],
            ["VEHICLE"],
            [[999]],
            [[]],
            [None],
            [None],
        )


def test_without_lanes_removes_lanes_and_every_reference():
    s = straight_scene()
    out = without_lanes(s, [101, 200])
    ids = set(out.lanes.lane_id.tolist())
    assert 101 not in ids and 200 not in ids and len(ids) == s.lanes.num_lanes - 2
    refs = set(out.lanes.successors[out.lanes.successors_valid].tolist())
    refs |= set(out.lanes.predecessors[out.lanes.predecessors_valid].tolist())
    refs |= set(out.lanes.left_neighbor_id.tolist()) | set(out.lanes.right_neighbor_id.tolist())
    assert not refs & {101, 200}
    # Lane 100's successor was 101: now it has none. The original is untouched.
    row = out.lanes.index_by_id[100]
    assert not out.lanes.successors_valid[row].any()
    assert 101 in s.lanes.lane_id


def test_lanes_near_points_measures_distance_to_segments_not_vertices():
    lanes = straight_lanes()
    # A point 2 m above lane y=0, midway between centreline vertices.
    near = lanes_near_points(lanes, np.array([[3.0, 2.0]]), radius_m=2.1)
    hit_ids = set(lanes.lane_id[near].tolist())
    assert 100 in hit_ids and 200 in hit_ids  # lane 200 is at y=3.5: 1.5 m away
    assert not lanes_near_points(lanes, np.array([[3.0, 10.0]]), radius_m=2.0).any()


def _near_by_every_segment(lanes, points, radius_m):
    """lanes_near_points without the bounding-box skip: every point against every segment."""
    a, b = lanes.centerline_m[:, :-1], lanes.centerline_m[:, 1:]
    d = np.array(
        [
            [
                min(
                    np.linalg.norm(
                        p - (x + np.clip(np.dot(p - x, y - x) / max(np.dot(y - x, y - x), 1e-12), 0, 1) * (y - x))
                    )
                    for x, y in zip(ai, bi)
                )
                for ai, bi in zip(a, b)
            ]
            for p in points
        ]
    )
    return d.min(0) <= radius_m


def test_lanes_near_points_skips_only_lanes_that_cannot_be_near():
    """The bounding-box skip gives the answer of the full search, also for points at the radius
    from a lane's end or corner, far from every lane, and for NaN or infinite input."""
    lanes = straight_lanes()
    end = lanes.centerline_m[0, -1]
    rng = np.random.default_rng(4)
    cases = [
        (end[None] + [[3.0, 4.0]], 5.0),  # exactly 5 m beyond the end of lane row 0
        (end[None] + [[3.0, 4.0]], 4.999),
        (rng.normal(0, 30, (9, 2)), 2.0),
        (np.array([[500.0, 500.0]]), 5.0),
        (np.array([[3.0, 2.0], [np.nan, 0.0]]), 5.0),
        (np.array([[3.0, 2.0]]), np.inf),
        (np.array([[3.0, 2.0]]), float("nan")),
    ]
    for points, r in cases:
        got = lanes_near_points(lanes, points, r)
        want = _near_by_every_segment(lanes, points, r)
        if not np.isfinite(points).all() or np.isnan(r):
            want = np.zeros_like(want)  # a NaN distance is never within the radius
        assert got.dtype == bool and np.array_equal(got, want), (points, r)
    assert lanes_near_points(lanes, end[None] + [[3.0, 4.0]], 5.0)[0]


def test_map_drop_count_and_locality_and_determinism():
    s = straight_scene()
    n = s.lanes.num_lanes  # 8
    # 10 % of 8 lanes -> round(0.8) = 1 lane, chosen among lanes near the future.
    ids = map_drop_lane_ids(s, 0.10, seed=3)
    assert len(ids) == 1
    fut = s.agents.position_m[0, s.future_steps(30)]
    near = set(s.lanes.lane_id[lanes_near_points(s.lanes, fut, 5.0)].tolist())
    assert set(ids.tolist()) <= near
    assert np.array_equal(ids, map_drop_lane_ids(s, 0.10, seed=3))
    # A huge rate drops all near lanes (there are fewer than requested) and nothing else.
    all_ids = map_drop_lane_ids(s, 1.0, seed=0)
    assert set(all_ids.tolist()) == near and len(near) < n
    assert drop_map(s, 0.0, 0) is s
    with pytest.raises(SceneError, match="fraction"):
        map_drop_lane_ids(s, 10.0, 0)


def test_map_drop_seed_changes_the_choice():
    s = straight_scene()
    choices = {tuple(map_drop_lane_ids(s, 0.15, seed=k).tolist()) for k in range(12)}
    assert len(choices) > 1


def test_transform_scene_moves_everything_rigidly():
    s = straight_scene()
    t = transform_scene(s, np.pi / 2, (5.0, -2.0))
    np.testing.assert_allclose(t.agents.position_m[0, s.current_step], [5.0, -2.0], atol=1e-9)
    np.testing.assert_allclose(t.agents.heading_rad[0, 0], np.pi / 2, atol=1e-9)
    np.testing.assert_allclose(t.agents.velocity_mps[0, 0], [0.0, 10.0], atol=1e-9)
    # Distances between lane points are preserved.
    d0 = np.linalg.norm(s.lanes.centerline_m[0, 0] - s.lanes.centerline_m[5, 3])
    d1 = np.linalg.norm(t.lanes.centerline_m[0, 0] - t.lanes.centerline_m[5, 3])
    assert d0 == pytest.approx(d1)


# ------------------------------------------------------------------ drop modes (future-blind)


def _future_moved(scene, dy: float):
    import dataclasses

    ag = scene.agents
    fut = (np.arange(ag.num_timesteps) > scene.current_step)[None] & ag.valid
    return scene.replace(
        agents=dataclasses.replace(
            ag, position_m=np.where(fut[..., None], ag.position_m + np.array([0.0, dy]), ag.position_m)
        )
    )


def test_random_drop_mode_is_blind_to_the_future():
    from pih.data import synth
    from pih.scene import map_drop_lane_ids

    scene = synth.generate_scene(4, 0, behaviour="right_turn")
    a = map_drop_lane_ids(scene, 0.1, 3, mode="random")
    b = map_drop_lane_ids(_future_moved(scene, 40.0), 0.1, 3, mode="random")
    assert len(a) > 0
    np.testing.assert_array_equal(a, b)
    # The evaluation rule does follow the future.
    c = map_drop_lane_ids(scene, 0.1, 3, mode="near-future")
    d = map_drop_lane_ids(_future_moved(scene, 40.0), 0.1, 3, mode="near-future")
    assert not np.array_equal(c, d)


def test_route_drop_mode_is_blind_to_the_future_and_follows_a_candidate():
    from pih.data import synth
    from pih.scene import _candidate_route_lanes, drop_pool, map_drop_lane_ids

    hit_route = 0
    for i in range(6):
        scene = synth.generate_scene(i, 0, behaviour="left_turn")
        a = map_drop_lane_ids(scene, 0.1, 3, mode="route")
        # The future moved, and every stored velocity scaled (a source may difference over a later sample).
        moved = _future_moved(scene, 40.0)
        moved = moved.replace(agents=dataclasses.replace(moved.agents, velocity_mps=moved.agents.velocity_mps * 3.0))
        b = map_drop_lane_ids(moved, 0.1, 3, mode="route")
        np.testing.assert_array_equal(a, b)
        assert len(a) > 0
        # The pool surrounds one candidate: it holds all the lanes of at least one candidate route.
        pool_ids = set(scene.lanes.lane_id[drop_pool(scene, "route", seed=3)].tolist())
        routes = _candidate_route_lanes(scene)
        hit_route += int(any(set(r.tolist()) & pool_ids for r in routes))
    assert hit_route == 6
    # Different seeds draw different candidates somewhere.
    scene = synth.generate_scene(1, 0, behaviour="left_turn")
    pools = {tuple(np.flatnonzero(drop_pool(scene, "route", seed=s))) for s in range(8)}
    assert len(pools) > 1


def test_training_cache_refuses_a_drop_mode_that_reads_the_future(tmp_path):
    from pih.cache import build_cache
    from pih.errors import PiHError

    with pytest.raises(PiHError, match="future-blind"):
        build_cache(tmp_path, tmp_path / "c", workers=1, progress=False, max_drop_rate=0.1, drop_modes=("near-future",))


def test_off_route_drop_never_touches_lanes_near_the_true_future():
    from pih.data import synth
    from pih.scene import drop_pool, lanes_near_points

    hits = 0
    for i in range(6):
        scene = synth.generate_scene(i, 0, behaviour="left_turn")
        steps = scene.future_steps(30)
        fut = scene.agents.position_m[scene.focal_index, steps]
        pool = drop_pool(scene, "off-route")
        assert not (pool & lanes_near_points(scene.lanes, fut, 5.0)).any()
        hits += int(pool.any())
    assert hits > 0  # at junctions some route is not taken


def test_unknown_drop_mode_is_an_error():
    from pih.errors import SceneError
    from pih.scene import map_drop_lane_ids
    from tests.helpers import straight_scene

    with pytest.raises(SceneError, match="unknown drop mode"):
        map_drop_lane_ids(straight_scene(), 0.1, 0, mode="nearby")


def test_resample_polylines_matches_one_at_a_time_including_degenerate_lines():
    from pih.scene import pad_polylines, resample_polyline, resample_polylines

    rng = np.random.default_rng(0)
    lines = []
    for i in range(200):
        k = int(rng.integers(2, 30))
        x = np.cumsum(rng.normal(size=(k, 3)) * rng.uniform(0.0, 5.0), 0)
        if i % 5 == 0:
            x[k // 2] = x[k // 2 - 1]  # a zero-length segment
        if i % 9 == 0:
            x[:] = x[0]  # all points equal
        lines.append(x)
    lines.append(np.ones((1, 3)))  # a single point
    pts, valid = pad_polylines(lines, 3)
    batch = resample_polylines(pts[..., :2], valid, 10)
    one = np.stack([resample_polyline(x[:, :2], 10) for x in lines])
    assert batch.shape == (len(lines), 10, 2)
    np.testing.assert_allclose(batch, one, atol=1e-9)
    np.testing.assert_allclose(batch[:, 0], pts[:, 0, :2])  # starts at the first point ...
    ends = pts[np.arange(len(lines)), valid.sum(1) - 1, :2]
    np.testing.assert_allclose(batch[:, -1], ends, atol=1e-9)  # ... and ends at the last valid one


def test_successor_index_matches_a_lookup_per_successor(sample_scenes):
    """The vectorised successor rows equal one dict lookup per successor, also on a sub-graph
    whose valid masks are no longer prefixes."""
    for scene in sample_scenes[:5]:
        lanes = scene.lanes
        for graph in (lanes, lanes.select(np.arange(lanes.num_lanes) % 3 != 1)):
            idx = {int(i): k for k, i in enumerate(graph.lane_id)}
            expected = [[idx[int(s)] for s in row[m]] for row, m in zip(graph.successors, graph.successors_valid)]
            assert graph.successor_index == expected
    assert LaneGraph.build([], [], [], [], [], [], [], [], []).successor_index == []


def test_from_padded_takes_padded_successors_and_still_names_a_bad_lane():
    from pih.scene import pad_ids

    lanes = straight_lanes()
    args = dict(
        lane_id=lanes.lane_id,
        left_boundary_m=lanes.left_boundary_m,
        left_boundary_valid=lanes.left_boundary_valid,
        right_boundary_m=lanes.right_boundary_m,
        right_boundary_valid=lanes.right_boundary_valid,
        is_intersection=lanes.is_intersection,
        lane_type=lanes.lane_type,
        left_neighbor_id=[None] * lanes.num_lanes,
        right_neighbor_id=[None] * lanes.num_lanes,
    )
    succ = [list(r[m]) for r, m in zip(lanes.successors, lanes.successors_valid)]
    pred = [list(r[m]) for r, m in zip(lanes.predecessors, lanes.predecessors_valid)]
    a = LaneGraph.from_padded(**args, successors=succ, predecessors=pred)
    b = LaneGraph.from_padded(**args, successors=pad_ids(succ), predecessors=pad_ids(pred))
    for f in dataclasses.fields(LaneGraph):
        assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name
    bad = lanes.left_boundary_m.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(SceneError, match=f"lane {lanes.lane_id[1]} boundary is not finite"):
        LaneGraph.from_padded(**{**args, "left_boundary_m": bad}, successors=succ, predecessors=pred)
    short = lanes.left_boundary_valid.copy()
    short[0, 1:] = False
    with pytest.raises(SceneError, match=f"lane {lanes.lane_id[0]} has a boundary of < 2 points"):
        LaneGraph.from_padded(**{**args, "left_boundary_valid": short}, successors=succ, predecessors=pred)


def test_both_sides_in_one_resample_pass_equal_one_call_per_side_bit_for_bit():
    """_resample_groups offsets each group's sorted search by that group's own longest line, so
    one pass over left and right boundaries gives exactly the two calls' bits."""
    from pih.scene import _resample_groups, pad_polylines, resample_polylines

    rng = np.random.default_rng(3)
    for trial in range(20):
        n = int(rng.integers(1, 40))
        scale = 10.0 ** rng.integers(-2, 5, size=2)  # sides of very different lengths
        sides = []
        for side in range(2):
            lines = [np.cumsum(rng.normal(size=(int(rng.integers(1, 25)), 2)), 0) * scale[side] for _ in range(n)]
            if trial % 4 == 0:
                lines[0][:] = lines[0][0]  # a degenerate line
            sides.append(pad_polylines(lines, 2))
        p = max(sides[0][0].shape[1], sides[1][0].shape[1])
        (lp, lv), (rp, rv) = [
            (np.pad(x, ((0, 0), (0, p - x.shape[1]), (0, 0))), np.pad(v, ((0, 0), (0, p - v.shape[1]))))
            for x, v in sides
        ]
        both = _resample_groups(np.concatenate([lp, rp]), np.concatenate([lv, rv]), 20, (n, n))
        assert both[:n].tobytes() == resample_polylines(lp, lv, 20).tobytes()
        assert both[n:].tobytes() == resample_polylines(rp, rv, 20).tobytes()


def test_from_padded_checked_equals_the_checking_build():
    """checked=True (boundaries the caller has zero-padded and checked) builds the same graph."""
    lanes = straight_lanes()
    args = dict(
        lane_id=lanes.lane_id,
        left_boundary_m=np.array(lanes.left_boundary_m),
        left_boundary_valid=lanes.left_boundary_valid,
        right_boundary_m=np.array(lanes.right_boundary_m),
        right_boundary_valid=lanes.right_boundary_valid,
        is_intersection=lanes.is_intersection,
        lane_type=lanes.lane_type,
        successors=(lanes.successors, lanes.successors_valid),
        predecessors=(lanes.predecessors, lanes.predecessors_valid),
        left_neighbor_id=[None] * lanes.num_lanes,
        right_neighbor_id=[None] * lanes.num_lanes,
    )
    a, b = LaneGraph.from_padded(**args), LaneGraph.from_padded(**args, checked=True)
    for f in dataclasses.fields(LaneGraph):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), f.name


@pytest.mark.parametrize(
    "rows",
    [[[3, 1], [], [7]], [], [[], []], [[np.int64(4)], [2]], [[1.0, 2.0]], [[True]], [["5"]]],
    ids=["ints", "no-rows", "empty-rows", "numpy-ints", "floats", "bools", "text"],
)
def test_pad_ids_equals_one_row_at_a_time(rows):
    from pih.scene import NO_LANE, pad_ids

    s = max([len(r) for r in rows] + [1])
    out = np.full((len(rows), s), NO_LANE, dtype=np.int64)
    valid = np.zeros((len(rows), s), dtype=bool)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
        valid[i, : len(r)] = True
    got, got_valid = pad_ids(rows)
    assert got.dtype == out.dtype and np.array_equal(got, out) and np.array_equal(got_valid, valid)
    with pytest.raises(OverflowError):
        pad_ids([[2**70]])


def test_pad_polylines_is_pad_prefix_of_the_concatenation():
    from pih.scene import pad_polylines, pad_prefix

    lines = [np.arange(6.0).reshape(2, 3), np.zeros((0, 3)), np.ones((4, 3))]
    pts, valid = pad_polylines(lines, 3)
    ref, ref_valid = pad_prefix(np.concatenate(lines), np.array([2, 0, 4]), 4)
    assert pts.tobytes() == ref.tobytes() and np.array_equal(valid, ref_valid)
    assert pad_polylines([], 3)[0].shape == (0, 1, 3)
