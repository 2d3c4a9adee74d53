"""Road-following candidates by lane-graph search; free-move anchors by K-means."""

from __future__ import annotations

import numpy as np
import pytest

from pih.anchors import AnchorConfig, fit_free_move_anchors, road_following_candidates
from pih.geometry import Frame2D
from pih.scene import LaneGraph
from tests.helpers import straight_scene


def fork_lanes() -> LaneGraph:
    """An approach lane that forks into a straight lane and a left turn (quarter circle r=15)."""

    def strip(center):
        d = np.gradient(center, axis=0)
        n = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=-1, keepdims=True)
        return center + 1.75 * n, center - 1.75 * n

    approach = np.stack([np.linspace(-10, 20, 8), np.zeros(8)], -1)
    straight = np.stack([np.linspace(20, 80, 8), np.zeros(8)], -1)
    t = np.linspace(0, np.pi / 2, 12)
    turn = np.stack([20 + 15 * np.sin(t), 15 * (1 - np.cos(t))], -1)
    north = np.stack([np.full(8, 35.0), np.linspace(15, 75, 8)], -1)
    lines = [approach, straight, turn, north]
    lb, rb = zip(*[strip(c) for c in lines])
    return LaneGraph.build(
        [1, 2, 3, 4],
        list(lb),
        list(rb),
        [False, False, True, False],
        ["VEHICLE"] * 4,
        [[2, 3], [], [4], []],
        [[], [1], [1], [3]],
        [None] * 4,
        [None] * 4,
    )


def test_fork_gives_a_straight_and_a_left_path():
    cfg = AnchorConfig()
    rf = road_following_candidates(fork_lanes(), Frame2D(np.zeros(2), 0.0), cfg)
    assert not rf.fallback and rf.valid.sum() == 2
    ends = rf.path_m[rf.valid][:, -1]
    # One path keeps going east, the other turns north; both are 60 m long paths from the agent.
    assert np.isclose(ends[:, 1].min(), 0.0, atol=0.5) and ends[:, 1].max() > 25
    steps = np.linalg.norm(np.diff(rf.path_m[rf.valid], axis=1), axis=-1)
    np.testing.assert_allclose(steps, 2.0, atol=0.3)
    np.testing.assert_allclose(np.linalg.norm(rf.path_m[rf.valid][:, 0], axis=-1), 2.0, atol=0.3)
    assert {tuple(x[x >= 0]) for x in rf.lane_ids[rf.valid]} == {(1, 2), (1, 3, 4)}


def test_dropping_the_turn_lane_removes_that_candidate():
    lanes = fork_lanes()
    keep = lanes.lane_id != 3
    rf = road_following_candidates(lanes.select(keep), Frame2D(np.zeros(2), 0.0), AnchorConfig())
    assert rf.valid.sum() == 1 and rf.path_m[0, -1, 1] == pytest.approx(0.0, abs=0.5)


def test_graph_end_is_extended_straight_and_marked_not_real():
    lanes = fork_lanes()
    rf = road_following_candidates(lanes.select(lanes.lane_id == 1), Frame2D(np.zeros(2), 0.0), AnchorConfig())
    assert rf.valid.sum() == 1
    real = rf.real[0]
    assert real[:10].all() and not real[-1]  # 20 m of lane ahead, then the straight extension
    np.testing.assert_allclose(rf.path_m[0, -1], [60.0, 0.0], atol=0.2)


def test_wrong_direction_lanes_do_not_start_paths():
    lanes = fork_lanes()
    rf = road_following_candidates(lanes, Frame2D(np.zeros(2), np.pi), AnchorConfig())
    assert rf.fallback


def test_neighbour_lane_paths_start_at_the_agent():
    s = straight_scene()
    rf = road_following_candidates(s.lanes, Frame2D(np.array([0.0, 0.0]), 0.0), AnchorConfig())
    assert rf.valid.sum() == 2  # own lane and the left neighbour 3.5 m away
    ys = rf.path_m[rf.valid][:, :, 1]
    assert np.abs(ys[:, 0]).max() < 0.5  # both start near the agent...
    assert sorted(np.round(ys[:, -1], 1)) == [0.0, 3.5]  # ...and end on their lanes


def test_free_move_kmeans_recovers_clusters():
    rng = np.random.default_rng(0)
    s = 2.0 * (np.arange(30) + 1)
    centres = [np.stack([s, k * 0.01 * s**1.5], -1) for k in (-1, 0, 1)]
    paths = np.concatenate([c[None] + rng.normal(0, 0.2, (50, 30, 2)) for c in centres])
    anchors = fit_free_move_anchors(paths, 3, seed=0)
    assert anchors.shape == (3, 30, 2)
    ends = np.sort(anchors[:, -1, 1])
    np.testing.assert_allclose(ends, sorted(c[-1, 1] for c in centres), atol=0.5)
    with pytest.raises(ValueError, match="at least 64 paths"):
        fit_free_move_anchors(paths[:10], 64)
