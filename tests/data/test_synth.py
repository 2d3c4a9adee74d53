"""Tests of the synthetic traffic world (pih/data/synth/): maps, kinematics, labels, files."""

from __future__ import annotations

import json
import math
import warnings
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from pih.data import synth
from pih.data.av2 import read_map, read_scenario, scenario_files, write_scenario
from pih.data.synth.geometry import _resample, _wrap
from pih.data.synth.maps import _generate_map
from pih.data.synth.routing import _MapInfo
from pih.data.synth.stats import _cv_endpoint_error, _real_scenes
from pih.errors import DataRepairWarning, PiHError
from pih.scene import CATEGORY_FOCAL, LaneGraph, Scene

REPO = Path(__file__).resolve().parents[2]
AV2 = REPO.parent / "shared" / "data" / "av2"
SAMPLES = REPO / "sample_scenes"
ARTIFACTS = REPO / "test-artifacts" / "sample_scenes"
DT = 0.1


# ----------------------------------------------------------------------------------- helpers


def _seg_dist(points: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """[Q, N] distance from points [Q, 2] to each polyline of [N, C, 2]."""
    a, b = lines[:, :-1], lines[:, 1:]
    ab = b - a
    p = points[:, None, None, :]
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1).min(-1)


def _dist_to_lanes(lanes: LaneGraph, points: np.ndarray) -> np.ndarray:
    return _seg_dist(np.asarray(points).reshape(-1, 2), lanes.centerline_m).min(-1)


def _nearest_lane(lanes: LaneGraph, p: np.ndarray, heading: float) -> int:
    """Index of the nearest lane whose direction near ``p`` agrees with ``heading`` (45 deg)."""
    d = _seg_dist(p[None], lanes.centerline_m)[0]
    cl = lanes.centerline_m
    k = np.linalg.norm(cl - p, axis=-1).argmin(-1).clip(0, cl.shape[1] - 2)
    seg = cl[np.arange(len(cl)), k + 1] - cl[np.arange(len(cl)), k]
    agree = np.cos(np.arctan2(seg[:, 1], seg[:, 0]) - heading) > math.cos(math.radians(45))
    return int(np.where(agree, d, np.inf).argmin())


def _reachable(lanes: LaneGraph, starts: set[int], depth: int = 8) -> set[int]:
    succ = lanes.successor_index
    seen, queue = set(starts), deque((s, 0) for s in starts)
    while queue:
        lane, k = queue.popleft()
        if k < depth:
            for nxt in succ[lane]:
                if nxt not in seen:
                    seen.add(nxt)
                    queue.append((nxt, k + 1))
    return seen


def _focal(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = scene.focal_index
    ag = scene.agents
    return ag.position_m[f], np.unwrap(ag.heading_rad[f]), np.linalg.norm(ag.velocity_mps[f], axis=-1)


def _assert_scenes_equal(a: Scene, b: Scene) -> None:
    assert a.scenario_id == b.scenario_id and a.description == b.description and a.extras == b.extras
    for name in (
        "track_id",
        "object_type",
        "object_category",
        "valid",
        "position_m",
        "heading_rad",
        "velocity_mps",
        "size_m",
    ):
        np.testing.assert_array_equal(getattr(a.agents, name), getattr(b.agents, name), err_msg=name)
    np.testing.assert_array_equal(a.lanes.lane_id, b.lanes.lane_id)
    np.testing.assert_array_equal(a.lanes.centerline_m, b.lanes.centerline_m)


def _read_table(folder: Path):
    import pyarrow.parquet as pq

    parquet, _ = scenario_files(folder)
    return pq.read_table(parquet)


def _assert_tables_close(a, b) -> None:
    assert a.column_names == b.column_names
    assert a.num_rows == b.num_rows
    assert a.schema.metadata == b.schema.metadata
    for name in a.column_names:
        x = a.column(name).to_numpy(zero_copy_only=False)
        y = b.column(name).to_numpy(zero_copy_only=False)
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def _assert_json_close(a, b, where: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _assert_json_close(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_json_close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert math.isclose(a, b, rel_tol=0, abs_tol=1e-6), f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


@pytest.fixture(scope="module")
def mixed_scenes() -> list[Scene]:
    """Noise-free scenes, one per behaviour (for kinematic checks)."""
    scenes = []
    for k, b in enumerate(synth.BEHAVIOURS):
        rng = np.random.default_rng([77, k])
        kind = synth.BEHAVIOUR_MAPS[b][k % len(synth.BEHAVIOUR_MAPS[b])]
        map_data = _generate_map(rng, kind, min_lanes=2 if b == "lane_change" else 1)
        scenes.append(synth.simulate_scene(rng, map_data, f"kin_{k}", b, observation_noise=False))
    return scenes


# -------------------------------------------------------------------------------- determinism


def test_scene_depends_only_on_seed_and_index() -> None:
    a = synth.generate_scene(7, 3)
    b = synth.generate_scene(7, 3)
    _assert_scenes_equal(a, b)
    assert a.scenario_id == "synth_7_000003"
    c = synth.generate_scene(7, 4)
    d = synth.generate_scene(8, 3)
    for other in (c, d):
        assert other.scenario_id != a.scenario_id
        same_shape = other.agents.position_m.shape == a.agents.position_m.shape
        assert not (same_shape and np.allclose(other.agents.position_m, a.agents.position_m))


def test_parallel_generation_equals_serial(tmp_path: Path) -> None:
    serial = synth.generate_dataset(5, seed=11, out=tmp_path / "serial", workers=1, progress=False)
    parallel = synth.generate_dataset(5, seed=11, out=tmp_path / "parallel", workers=2, progress=False)
    assert [p.name for p in serial] == [p.name for p in parallel] == [f"synth_11_{i:06d}" for i in range(5)]
    for s, p in zip(serial, parallel):
        _assert_tables_close(_read_table(s), _read_table(p))
        _, map_s = scenario_files(s)
        _, map_p = scenario_files(p)
        assert json.loads(map_s.read_text()) == json.loads(map_p.read_text())


# ---------------------------------------------------------------------------------------- maps


@pytest.mark.parametrize("kind", synth.MAP_KINDS)
def test_generated_lane_graph_is_consistent(kind: str) -> None:
    for seed in range(3):
        md = synth.generate_map(np.random.default_rng([seed, 1]), kind)
        lanes = md.lanes
        cl = lanes.centerline_m
        assert lanes.num_lanes >= 8 and len(set(lanes.lane_id.tolist())) == lanes.num_lanes
        # Successors continue where their predecessor ends.
        for i, succ in enumerate(lanes.successor_index):
            for j in succ:
                assert np.linalg.norm(cl[i, -1] - cl[j, 0]) < 0.5, (kind, seed, i, j)
        # Boundaries one lane width apart; lanes 10-60 m long (connectors and ramps may be shorter).
        lb = np.stack(
            [_resample(b[v][:, :2], 1.0)[[0, -1]] for b, v in zip(lanes.left_boundary_m, lanes.left_boundary_valid)]
        )
        rb = np.stack(
            [_resample(b[v][:, :2], 1.0)[[0, -1]] for b, v in zip(lanes.right_boundary_m, lanes.right_boundary_valid)]
        )
        width = np.linalg.norm(lb - rb, axis=-1)
        plain = ~lanes.is_intersection
        assert np.all((width[plain] > 3.2) & (width[plain] < 3.9)), kind
        length = lanes.lane_length_m[plain]
        assert length.max() <= 60.5 and np.median(length) >= 20.0, kind
        # Neighbours are parallel, travel the same way and lie one lane width apart.
        idx = lanes.index_by_id
        pairs = [(i, idx[int(n)]) for i, n in enumerate(lanes.left_neighbor_id) if n >= 0]
        pairs += [(i, idx[int(n)]) for i, n in enumerate(lanes.right_neighbor_id) if n >= 0]
        for i, j in pairs:
            d = _seg_dist(cl[i, [2, 10, 17]], cl[j : j + 1])[:, 0]
            assert np.all((d > 3.0) & (d < 4.0)), (kind, i, j, d)
            di, dj = cl[i, -1] - cl[i, 0], cl[j, -1] - cl[j, 0]
            assert np.dot(di, dj) / (np.linalg.norm(di) * np.linalg.norm(dj)) > 0.98
        # Both travel directions exist: some lane runs against another one alongside it.
        d0 = cl[:, -1] - cl[:, 0]
        d0 = d0 / np.linalg.norm(d0, axis=-1, keepdims=True)
        assert (d0 @ d0.T < -0.9).any(), kind
        assert md.areas.drivable_area_id.size >= 1


def test_map_kinds_have_their_features() -> None:
    for seed in range(3):
        for kind in ("four_way", "t_junction"):
            lanes = synth.generate_map(np.random.default_rng([seed, 2]), kind).lanes
            info = _MapInfo(lanes)
            turns = np.degrees(info.turn[lanes.is_intersection])
            assert (turns > 45).any() and (turns < -45).any() and (np.abs(turns) < 20).any(), kind
        lanes = synth.generate_map(np.random.default_rng([seed, 2]), "merge").lanes
        two_into_one = [
            j for j, n in enumerate(lanes.predecessors_valid.sum(1)) if n >= 2 and not lanes.is_intersection[j]
        ]
        assert two_into_one, "a merge map needs two lanes joining into one"
        lanes = synth.generate_map(np.random.default_rng([seed, 2]), "curved").lanes
        h = np.unwrap(np.arctan2(*np.diff(lanes.centerline_m, axis=1)[..., ::-1].transpose(2, 0, 1)), axis=1)
        assert np.abs(h[:, -1] - h[:, 0]).max() > math.radians(15)
    with pytest.raises(PiHError, match="unknown map kind"):
        synth.generate_map(np.random.default_rng(0), "roundabout")


# ---------------------------------------------------------------------------------- kinematics


def test_noise_free_kinematics_are_plausible(mixed_scenes: list[Scene]) -> None:
    for scene in mixed_scenes:
        ag = scene.agents
        assert ag.valid[scene.focal_index].all() and ag.object_category[scene.focal_index] == CATEGORY_FOCAL
        assert 6 <= ag.num_agents <= 21
        assert np.all(np.diff(scene.timestamps_ns) == 100_000_000) and scene.num_timesteps == 110
        for i in range(ag.num_agents):
            v = ag.valid[i]
            both = v[1:] & v[:-1]
            speed = np.linalg.norm(ag.velocity_mps[i], axis=-1)
            assert speed[v].max() <= 35.0
            step = np.linalg.norm(np.diff(ag.position_m[i], axis=0), axis=-1)
            # No teleports: a step is at most the distance the speeds allow.
            allowed = 0.5 * (speed[1:] + speed[:-1]) * DT + 0.05
            assert np.all(step[both] <= allowed[both]), (scene.scenario_id, i)
            acc = np.diff(speed) / DT
            assert np.all((acc[both] >= -6.05) & (acc[both] <= 3.05)), (scene.scenario_id, i)
            # Bounded jerk, except where a vehicle comes to rest (its deceleration ends at once).
            jerk = np.abs(np.diff(acc) / DT)[both[1:] & both[:-1] & (speed[1:-1] > 0.5)]
            if len(jerk):
                assert (jerk <= 8.0 + 1e-6).mean() >= 0.98
            if ag.object_type[i] in ("vehicle", "bus"):
                yaw_rate = np.diff(np.unwrap(ag.heading_rad[i])) / DT
                assert np.abs(yaw_rate[both]).max(initial=0) <= 1.0 + 1e-6, (scene.scenario_id, i)
            # Heading is the direction of motion.
            moving = v & (speed > 0.5)
            vel_dir = np.arctan2(ag.velocity_mps[i, :, 1], ag.velocity_mps[i, :, 0])
            assert np.all(np.abs(_wrap(vel_dir - ag.heading_rad[i])[moving]) < 1e-6)


def test_written_tracks_carry_observation_noise_consistent_with_motion() -> None:
    scene = synth.generate_scene(21, 0, behaviour="lane_keep")
    ag = scene.agents
    f = scene.focal_index
    p = ag.position_m[f]
    central = (p[2:] - p[:-2]) / (2 * DT)
    err = np.linalg.norm(central - ag.velocity_mps[f, 1:-1], axis=-1)
    assert 0.05 < np.median(err) < 1.5  # noisy positions, yet velocities agree with them
    second_diff = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=-1)
    assert np.median(second_diff) > 0.03  # Gaussian noise of ~0.05-0.1 m is present
    assert np.all(ag.position_m[~ag.valid] == 0) and np.isfinite(ag.position_m).all()


# -------------------------------------------------------------------------------------- labels


def _check_behaviour(scene: Scene, b: str) -> None:
    pos, head, speed = _focal(scene)
    c = scene.current_step
    lanes = scene.lanes
    d_future = math.degrees(head[-1] - head[c])
    assert scene.extras["behaviour"] == b
    assert scene.description.startswith("Synthetic") and synth.DESCRIPTIONS[b] in scene.description
    if b == "left_turn":
        assert d_future >= 60 and abs(math.degrees(head[c] - head[0])) < 35
    elif b == "right_turn":
        assert d_future <= -60 and abs(math.degrees(head[c] - head[0])) < 35
    elif b == "u_turn":
        assert 150 <= d_future <= 215
    elif b == "stop":
        assert speed[c] > 1.0 and speed[c + 1 :].min() < 0.5
    elif b == "curved_road":
        assert abs(d_future) >= 25
    elif b == "lane_keep":
        assert abs(d_future) < 25 and speed[c + 1 :].min() > 0.5
    elif b in ("no_successor", "pull_off"):
        assert _dist_to_lanes(lanes, pos[-1:])[0] > synth.OFF_MAP_MIN_DIST_M
        assert _dist_to_lanes(lanes, pos[c : c + 1])[0] < 2.0
    elif b == "lane_change":
        start = _nearest_lane(lanes, pos[c], head[c])
        end = _nearest_lane(lanes, pos[-1], head[-1])
        own = _reachable(lanes, {start})
        idx = lanes.index_by_id
        nbs = {idx[int(x)] for l in own for x in (lanes.left_neighbor_id[l], lanes.right_neighbor_id[l]) if x >= 0}
        assert end not in own and end in _reachable(lanes, nbs), (start, end)
        assert _dist_to_lanes(lanes, pos[-1:])[0] < 1.5
    elif b == "merge":
        start = _nearest_lane(lanes, pos[c], head[c])
        merged = [j for j in _reachable(lanes, {start}, 3) if lanes.predecessors_valid[j].sum() >= 2]
        assert merged, "the focal's lane must run into a lane with two predecessors"
        event = scene.extras["event_step"]
        assert scene.num_observed <= event < scene.num_timesteps
    if b not in ("no_successor", "pull_off", "u_turn"):
        assert _dist_to_lanes(lanes, pos[::5]).max() < 2.0


@pytest.mark.parametrize("behaviour", synth.BEHAVIOURS)
def test_behaviour_label_is_realised_in_the_future(behaviour: str) -> None:
    for index in range(3):
        scene = synth.generate_scene(31, index, behaviour=behaviour)
        assert scene.agents.valid[scene.focal_index].all()
        _check_behaviour(scene, behaviour)


def test_default_mix_covers_every_kind_of_behaviour() -> None:
    labels = [synth.generate_scene(41, i).extras["behaviour"] for i in range(120)]
    share = {b: labels.count(b) / len(labels) for b in synth.BEHAVIOURS}
    assert max(share.values()) <= 0.30
    assert share["left_turn"] + share["right_turn"] >= 0.08
    assert share["lane_change"] >= 0.08 and share["stop"] >= 0.08
    assert sum(share[b] for b in synth.FREE_MOVES) >= 0.08
    assert set(labels) == set(synth.BEHAVIOURS)


def test_unrealisable_behaviour_raises_a_clear_error() -> None:
    rng = np.random.default_rng(3)
    straight = synth.generate_map(rng, "straight")
    with pytest.raises(PiHError, match="left_turn.*cannot be staged"):
        synth.simulate_scene(rng, straight, "x", "left_turn")
    with pytest.raises(PiHError, match="unknown behaviour"):
        synth.simulate_scene(rng, straight, "x", "drift")


# ------------------------------------------------------------------------------------ real map


@pytest.mark.skipif(not AV2.is_dir(), reason="shared AV2 samples are not present")
def test_simulates_traffic_on_a_real_av2_map(tmp_path: Path) -> None:
    map_path = sorted(AV2.glob("sensor/*/map/log_map_archive_*.json"))[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataRepairWarning)
        md = read_map(map_path)
        for index, b in enumerate((None, "lane_keep", "left_turn", "lane_change")):
            scene = synth.simulate_scene(np.random.default_rng([51, index]), md, f"real_{index}", b)
            assert scene.lanes is md.lanes
            assert scene.agents.valid[scene.focal_index].all() and scene.agents.num_agents >= 3
            pos, head, _ = _focal(scene)
            assert _dist_to_lanes(md.lanes, pos[: scene.num_observed : 5]).max() < 2.0
            if b == "left_turn":
                assert math.degrees(head[-1] - head[scene.current_step]) >= 60
        with pytest.raises(PiHError, match="merge"):
            synth.simulate_scene(np.random.default_rng(1), md, "real_merge", "merge")
        scene = synth.generate_scene(5, 0, map_path=map_path)
        assert scene.extras["map_kind"] == "av2" and scene.extras["behaviour"] in synth.BEHAVIOURS
        back = read_scenario(write_scenario(scene, tmp_path))
    assert back.extras["behaviour"] == scene.extras["behaviour"] and back.description == scene.description


# -------------------------------------------------------------------------------------- stats


@pytest.mark.skipif(not AV2.is_dir(), reason="shared AV2 samples are not present")
def test_dataset_stats_reports_mix_and_cv_error_against_real(tmp_path: Path) -> None:
    synth.generate_dataset(12, seed=61, out=tmp_path, workers=1, progress=False)
    stats = synth.dataset_stats(tmp_path, [AV2 / "forecasting", AV2 / "sensor"])
    assert stats["num_scenes"] == 12
    assert math.isclose(sum(stats["behaviour_fraction"].values()), 1.0)
    assert sum(stats["behaviour_count"].values()) == 12
    assert stats["cv_error"]["count"] == 12 and stats["cv_error"]["median_m"] > 0
    real = stats["real"]
    assert real["num_windows"] > 200 and real["cv_error"]["count"] == real["num_windows"]
    text = synth.format_stats(stats)
    assert "real AV2" in text and "12 scenes" in text


@pytest.mark.skipif(not AV2.is_dir(), reason="shared AV2 samples are not present")
def test_synthetic_world_is_not_easier_than_real_for_constant_velocity() -> None:
    scenes = [synth.generate_scene(71, i) for i in range(80)]
    syn = [_cv_endpoint_error(s, 30) for s in scenes]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataRepairWarning)
        real = [_cv_endpoint_error(s, 30) for s in _real_scenes([AV2 / "forecasting", AV2 / "sensor"])]
    assert np.median(syn) >= np.median([e for e in real if e is not None])


# ------------------------------------------------------------------------------- sample scenes


def test_sample_scenes_regenerate_identically(tmp_path: Path) -> None:
    assert SAMPLES.is_dir(), "run pih.data.synth.write_sample_scenes(Path('sample_scenes'))"
    assert 12 <= len(synth.SAMPLE_SCENES) <= 24
    assert {b for b, _, _ in synth.SAMPLE_SCENES} == set(synth.BEHAVIOURS)
    fresh = synth.write_sample_scenes(tmp_path / "samples")
    committed = json.loads((SAMPLES / "index.json").read_text())
    assert json.loads((fresh / "index.json").read_text()) == committed
    assert sorted(p.name for p in SAMPLES.iterdir() if p.is_dir()) == sorted(e["scenario_id"] for e in committed)
    for entry in committed:
        new, old = fresh / entry["scenario_id"], SAMPLES / entry["scenario_id"]
        _assert_tables_close(_read_table(new), _read_table(old))
        _assert_json_close(
            json.loads(scenario_files(new)[1].read_text()), json.loads(scenario_files(old)[1].read_text())
        )
    size = sum(p.stat().st_size for p in SAMPLES.rglob("*") if p.is_file())
    assert size < 5 * 1024 * 1024


def _draw(scene: Scene, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    ar = scene.areas
    for poly, v in zip(ar.drivable_area_m, ar.drivable_area_valid):
        ax.fill(poly[v][:, 0], poly[v][:, 1], color="0.92", zorder=0)
    for e1, v1, e2, v2 in zip(
        ar.crosswalk_edge1_m, ar.crosswalk_edge1_valid, ar.crosswalk_edge2_m, ar.crosswalk_edge2_valid
    ):
        ax.plot(e1[v1][:, 0], e1[v1][:, 1], color="tab:olive", lw=1)
        ax.plot(e2[v2][:, 0], e2[v2][:, 1], color="tab:olive", lw=1)
    lanes = scene.lanes
    for i in range(lanes.num_lanes):
        c = lanes.centerline_m[i]
        ax.plot(c[:, 0], c[:, 1], color="tab:red" if lanes.is_intersection[i] else "tab:blue", lw=0.6, alpha=0.5)
        ax.annotate("", xy=c[-1], xytext=c[-3], arrowprops={"arrowstyle": "->", "color": "tab:blue", "lw": 0.6})
        for b, v in (
            (lanes.left_boundary_m[i], lanes.left_boundary_valid[i]),
            (lanes.right_boundary_m[i], lanes.right_boundary_valid[i]),
        ):
            ax.plot(b[v][:, 0], b[v][:, 1], color="0.6", lw=0.4)
    ag, c = scene.agents, scene.current_step
    colours = {"pedestrian": "tab:green", "cyclist": "tab:purple", "bus": "tab:brown"}
    for i in range(ag.num_agents):
        v, p = ag.valid[i], ag.position_m[i]
        focal = i == scene.focal_index
        col = "tab:orange" if focal else colours.get(str(ag.object_type[i]), "k")
        hist, fut = v & (np.arange(len(v)) <= c), v & (np.arange(len(v)) >= c)
        ax.plot(p[hist][:, 0], p[hist][:, 1], color=col, lw=2.2 if focal else 1.0)
        ax.plot(p[fut][:, 0], p[fut][:, 1], color=col, lw=2.2 if focal else 1.0, ls="--")
        if v[c]:
            ax.plot(*p[c], "o", color=col, ms=7 if focal else 3)
    f = ag.position_m[scene.focal_index]
    lo, hi = f.min(0) - 35, f.max(0) + 35
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_title(f"{title}\n{scene.description}", fontsize=8)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def test_sample_scenes_draw_and_lane_followers_sit_on_lanes() -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for stale in ARTIFACTS.glob("*.png"):  # this test's own drawings from earlier runs
        stale.unlink()
    index = json.loads((SAMPLES / "index.json").read_text())
    for entry in index:
        scene = read_scenario(SAMPLES / entry["scenario_id"])
        out = ARTIFACTS / f"{entry['scenario_id']}_{entry['behaviour']}.png"
        _draw(scene, entry["title"], out)
        assert out.stat().st_size > 10_000
        obs = slice(0, scene.num_observed)
        ag = scene.agents
        if entry["behaviour"] not in synth.FREE_MOVES:
            f = scene.focal_index
            assert _dist_to_lanes(scene.lanes, ag.position_m[f, obs]).max() < 2.0, entry["scenario_id"]
        # Other vehicles follow lanes too (a lane change passes 1.75 m from either lane), except
        # where they drive in from or out past the edge of the mapped area.
        lanes = scene.lanes
        ends = [lanes.centerline_m[i, -1] for i in range(lanes.num_lanes) if not lanes.successors_valid[i].any()]
        ends += [lanes.centerline_m[i, 0] for i in range(lanes.num_lanes) if not lanes.predecessors_valid[i].any()]
        ends = np.array(ends).reshape(-1, 2)
        for i in np.flatnonzero(np.isin(ag.object_type, ("vehicle", "bus"))):
            pts = ag.position_m[i, obs][ag.valid[i, obs]]
            if len(pts) == 0 or i == scene.focal_index:
                continue
            d = _dist_to_lanes(lanes, pts)
            d_end = (
                np.linalg.norm(pts[:, None] - ends[None], axis=-1).min(-1) if len(ends) else np.full(len(pts), np.inf)
            )
            on_map = d_end > d + 0.5
            if on_map.any():
                assert (d[on_map] < 2.0).mean() > 0.9, (entry["scenario_id"], i)
