"""Features: agent frame, masks, neighbours and road selection, ground-truth paths."""

from __future__ import annotations

import numpy as np
import pytest

from pih.features import AGENT_INDEX, ROAD_INDEX, FeatureConfig, collate, gt_path, lane_turn_direction, scene_features
from pih.scene import transform_scene, without_lanes
from tests.helpers import straight_scene


def test_agent_frame_and_shapes():
    s = straight_scene(speed_mps=10.0)
    f = scene_features(s)
    cfg = FeatureConfig()
    assert f.x_tar.shape == (cfg.obs_steps, 14) and f.x_obs.shape == (32, cfg.obs_steps, 14)
    assert f.x_road.shape == (128, 10, 11)
    # The current position is the origin, heading +x; history lies behind along -x.
    np.testing.assert_allclose(f.x_tar[-1, [AGENT_INDEX["x"], AGENT_INDEX["y"]]], [0, 0], atol=1e-6)
    np.testing.assert_allclose(f.x_tar[0, AGENT_INDEX["x"]], -19.0, atol=1e-5)  # 19 steps of 1 m
    np.testing.assert_allclose(f.x_tar[:, AGENT_INDEX["vx"]], 10.0, atol=1e-5)
    # Future 3 s at 10 m/s ends 30 m ahead.
    np.testing.assert_allclose(f.future_xy[-1], [30.0, 0.0], atol=1e-5)


def test_invariance_to_world_rotation_and_translation():
    s = straight_scene()
    a = scene_features(s)
    b = scene_features(transform_scene(s, 1.1, (300.0, -120.0)))
    for name in ("x_tar", "x_obs", "future_xy", "gt_path", "road_paths"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-3, err_msg=name)
    np.testing.assert_allclose(a.x_road[a.x_road_valid], b.x_road[b.x_road_valid], atol=1e-3)


def test_neighbour_padding_and_order():
    s = straight_scene(neighbours=3)
    f = scene_features(s)
    assert f.x_obs_valid.any(-1).sum() == 3 and not f.x_obs_valid[3:].any()
    assert (f.x_obs[3:] == 0).all()
    d = np.linalg.norm(f.x_obs[:3, -1, :2], axis=-1)
    assert np.all(np.diff(d) >= 0)  # nearest first
    assert list(f.obs_agent_index[:4]) == [1, 2, 3, -1]


def test_history_before_the_scene_start_is_masked():
    s = straight_scene(observed=5, steps=40)
    f = scene_features(s)
    assert f.x_tar_valid.sum() == 5 and not f.x_tar_valid[:-5].any()
    assert (f.x_tar[:-5] == 0).all()


def test_road_segments_are_split_and_selected_within_range():
    s = straight_scene()
    f = scene_features(s, FeatureConfig(road_radius_m=12.0))
    used = f.x_road_valid.any(-1)
    pts = f.x_road[used][..., [ROAD_INDEX["x"], ROAD_INDEX["y"]]]
    assert np.linalg.norm(pts, axis=-1).min(-1).max() <= 12.0
    # 25 m lanes are split into two pieces of 12.5 m; each piece is resampled to D points.
    seg = np.linalg.norm(pts[:, -1] - pts[:, 0], axis=-1)
    np.testing.assert_allclose(seg, 12.5, atol=1e-6)
    assert (f.x_road[used][..., ROAD_INDEX["turn_straight"]] == 1).all()


def test_no_lanes_gives_empty_road_and_a_fallback_path():
    s = straight_scene()
    bare = without_lanes(s, s.lanes.lane_id)
    f = scene_features(bare)
    assert not f.x_road_valid.any()
    assert f.road_fallback and f.road_paths_valid.sum() == 1
    np.testing.assert_allclose(f.road_paths[0, :, 1], 0.0)


def test_gt_path_moving_short_and_standing():
    cfg = FeatureConfig()
    fut = np.stack([np.arange(1, 31) * 1.0, np.zeros(30)], -1)  # 30 m straight
    path, real, standing = gt_path(fut, np.ones(30, bool), cfg)
    assert not standing and real.sum() == 15  # waypoints at 2..30 m are real
    np.testing.assert_allclose(path[:, 0], np.arange(1, 31) * 2.0, atol=1e-9)  # extended straight
    # Observation noise on a standing car must not make it "move".
    rng = np.random.default_rng(0)
    noisy = rng.normal(0, 0.1, (30, 2))
    _, real, standing = gt_path(noisy, np.ones(30, bool), cfg)
    assert standing and not real.any()


def test_turn_direction_from_geometry():
    t = np.linspace(0, np.pi / 2, 20)
    left = np.stack([np.sin(t), 1 - np.cos(t)], -1) * 10
    right = left * np.array([1, -1])
    straight = np.stack([np.linspace(0, 10, 20), np.zeros(20)], -1)
    assert list(lane_turn_direction(np.stack([left, straight, right]))) == [0, 1, 2]


def test_collate_stacks_and_keeps_dtypes():
    s = straight_scene()
    b = collate([scene_features(s)] * 3)
    assert b.batch_size == 3 and b.x_road.dtype.is_floating_point and b.x_road_valid.dtype == __import__("torch").bool
    assert tuple(b.road_paths.shape) == (3, 16, 30, 2)


def test_real_scene_features(real_scene):
    f = scene_features(real_scene)
    s = real_scene
    present = int(s.agents.valid[:, s.current_step].sum()) - 1
    assert f.has_future and f.x_obs_valid.any(-1).sum() == min(32, present)
    assert f.x_road_valid.any(-1).sum() > 20
    assert f.road_paths_valid.sum() >= 1


def test_smoothed_kinematics_hand_worked():
    from pih.kinematics import smoothed_kinematics

    t = np.arange(6) * 0.1
    pos = np.stack([2.0 * t**2 * 5, np.zeros(6)], -1)[None]  # x = 10 t^2: v = 20 t, a = 20
    valid = np.ones((1, 6), dtype=bool)
    vel, acc = smoothed_kinematics(pos, valid, 0.1)
    # Step 4 (t = 0.4): k = 3, v = (x(0.4) - x(0.1)) / 0.3 = (1.6 - 0.1) / 0.3 = 5.0 (the 0.25 s mean).
    np.testing.assert_allclose(vel[0, 4, 0], 5.0)
    np.testing.assert_allclose(vel[0, 1, 0], 1.0)  # k = 1: (0.1 - 0) / 0.1
    np.testing.assert_allclose(vel[0, 0, 0], 1.0)  # run start: the next step's difference
    np.testing.assert_allclose(acc[0, 5, 0], 50.0 / 3.0)  # (v5 - v2) / 0.3 with v5 = 7, v2 = 0.4 / 0.2 = 2
    # A gap restarts the run; invalid steps are zero.
    valid[0, 2] = False
    vel, acc = smoothed_kinematics(pos, valid, 0.1)
    assert vel[0, 2].tolist() == [0.0, 0.0] and acc[0, 3].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(vel[0, 3, 0], (pos[0, 4, 0] - pos[0, 3, 0]) / 0.1)


def test_upgraded_cache_equals_a_fresh_build(tmp_path):
    from pih.cache import build_cache, load_cache, upgrade_kinematics
    from pih.data import synth
    from pih.data.av2 import write_scenario
    from pih.features import AGENT_INDEX

    for i in range(3):
        write_scenario(synth.generate_scene(i, 4), tmp_path / "data")
    build_cache(tmp_path / "data", tmp_path / "c", workers=1, progress=False)
    fresh = {n: np.array(load_cache(tmp_path / "c").arrays[n]) for n in ("x_tar", "x_obs")}
    # Spoil the kinematics channels the way an old cache holds them, then upgrade.
    for n in ("x_tar", "x_obs"):
        a = np.load(tmp_path / "c" / f"{n}.npy", mmap_mode="r+")
        a[..., AGENT_INDEX["vx"]] += 3.0
        a[..., AGENT_INDEX["ay"]] -= 1.0
        a.flush()
        del a
    assert upgrade_kinematics(tmp_path / "c") == 3
    up = load_cache(tmp_path / "c")
    for n in ("x_tar", "x_obs"):
        np.testing.assert_allclose(np.array(up.arrays[n]), fresh[n], atol=2e-3)


def _distance_gated_one_by_one(points: np.ndarray, min_step_m: float = 0.5) -> np.ndarray:
    """The point-by-point rule, as distance_gated first wrote it (the reference)."""
    kept = [points[0]]
    for p in points[1:]:
        if np.hypot(*(p - kept[-1])) >= min_step_m:
            kept.append(p)
    if len(kept) == 1 or np.hypot(*(points[-1] - kept[-1])) > 1e-9:
        kept.append(points[-1])
    return np.stack(kept)


def test_distance_gated_equals_the_point_by_point_rule():
    from pih.features import distance_gated

    rng = np.random.default_rng(3)
    cases = [np.zeros((1, 2)), np.zeros((5, 2)), np.array([[0.0, 0.0], [0.3, 0.0], [0.6, 0.0], [0.61, 0.0]])]
    for _ in range(300):
        n = int(rng.integers(2, 32))
        speed = rng.choice([0.0, 0.05, 0.4, 1.0, 3.0])
        steps = rng.normal(size=(n, 2)) * rng.uniform(0.1, 1.0) + speed * np.array([1.0, 0.0])
        steps[rng.random(n) < 0.2] = 0.0  # standing still for a step now and then
        cases.append(np.cumsum(steps, 0))
    for pts in cases:
        got, want = distance_gated(pts), _distance_gated_one_by_one(pts)
        assert got.shape == want.shape and np.array_equal(got, want)


def test_distance_gated_at_the_threshold_and_odd_steps():
    """Steps of exactly min_step_m, one ulp either side, tiny, huge, NaN and infinite steps, and
    thresholds of 0 and below 0: where the squared distance alone cannot decide, np.hypot does."""
    from pih.features import distance_gated

    half = 0.5
    near = [half, np.nextafter(half, 0.0), np.nextafter(half, 1.0), 0.5000000001, 0.4999999999]
    steps = [*near, 0.3, 0.2, 1e-200, 0.0, 0.7]
    for m in (0.5, 0.0, -1.0, 1e-3):
        for order in (steps, steps[::-1]):
            pts = np.zeros((len(order) + 1, 2))
            pts[1:, 0] = np.cumsum(order)
            for p in (pts, pts[:, ::-1].copy()):
                got, want = distance_gated(p, m), _distance_gated_one_by_one(p, m)
                assert got.shape == want.shape and np.array_equal(got, want), (m, p)
    # one step after a short one (so the point-by-point part decides it), in several directions
    for d in [*near, 1e-200, 1e200, 1e-3, 3.0]:
        for ang in (0.0, 0.3, 1.0, 2.5):
            p = np.array([[0.0, 0.0], [0.1, 0.0], [d * np.cos(ang), d * np.sin(ang)], [0.0, 0.0]])
            got, want = distance_gated(p), _distance_gated_one_by_one(p)
            assert got.shape == want.shape and np.array_equal(got, want), (d, ang)
    odd = np.array([[0.0, 0.0], [0.1, 0.0], [np.inf, np.nan], [1.0, 1.0], [np.nan, 0.0], [2.0, 2.0]])
    got, want = distance_gated(odd), _distance_gated_one_by_one(odd)
    assert got.shape == want.shape and np.array_equal(got, want, equal_nan=True)


# ---------------------------------------------------------------- the worker side needs no torch


def test_worker_side_modules_do_not_import_torch():
    import subprocess
    import sys

    code = (
        "import sys, pih.features, pih.scene, pih.anchors, pih.data.formats, pih.rows\n"
        "from pih.data.formats import read_or_reason\n"
        "from pih.data import packed\n"
        "import tempfile, os\n"
        "s = read_or_reason(sys.argv[1])\n"
        "assert not isinstance(s, str), s\n"
        "p = os.path.join(tempfile.mkdtemp(), 'a.pihscene')\n"
        "packed.write(s, p)\n"
        "for scene in (s, read_or_reason(p)):\n"
        "    pih.features.scene_features(scene)\n"
        "row, f = pih.rows.read_and_prepare(p, pih.features.FeatureConfig(), 'm', 0.1, 0)\n"
        "assert f is not None and not row['error'] and row['lanes_dropped'] > 0, row\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    from tests.conftest import SAMPLE_SCENES

    folder = next(p for p in sorted(SAMPLE_SCENES.iterdir()) if p.is_dir())
    subprocess.run([sys.executable, "-c", code, str(folder)], check=True)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_distance_gated_refuses_a_threshold_that_is_not_a_distance(bad):
    from pih.features import distance_gated

    with pytest.raises(ValueError, match="finite"):
        distance_gated(np.zeros((3, 2)), bad)
