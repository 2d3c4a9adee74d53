"""Training: data order, exact resume, distributed data parallel (2 CPU processes), checkpoints."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pih.cache import build_cache, load_cache
from pih.checkpoint import TrainConfig, load_model, read_checkpoint, variant_config
from pih.data.av2 import write_scenario
from pih.errors import CheckpointError, PiHError
from pih.train import step_indices, train
from tests.helpers import straight_scene

# The tiny set has duplicate paths: K-means finds fewer distinct clusters than asked, by design here.
pytestmark = pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    for i, v in enumerate((0.0, 3.0, 6.0, 9.0, 12.0, 15.0, 4.0, 8.0)):
        s = straight_scene(speed_mps=v).replace(scenario_id=f"s{i}")
        write_scenario(s, root / "data")
    build_cache(root / "data", root / "cache", workers=1, progress=False)
    return root / "cache"


def cfg(steps: int = 6, variant: str = "full") -> TrainConfig:
    # 4 free-move anchors: the tiny set has only 7 moving paths to cluster.
    model = dataclasses.replace(variant_config(variant), num_free_move=4)
    return TrainConfig(
        variant=variant,
        model=model,
        steps=steps,
        batch_size=2,
        lr=1e-3,
        seed=0,
        val_every=3,
        val_scenes=4,
        checkpoint_every=2,
    )


def test_cache_contents(tiny_cache):
    c = load_cache(tiny_cache)
    assert c.num_scenes == 8 and c.arrays["x_road"].shape[0] == 8
    assert c.arrays["standing"].sum() == 1  # the 0 m/s scene


def test_step_indices_cover_each_epoch_once_and_split_ranks():
    seen = np.concatenate([step_indices(10, s, 2, 2, r, seed=0) for s in range(2) for r in range(2)])
    assert sorted(seen.tolist()) == sorted(set(seen.tolist())) and len(seen) == 8  # drop-last: 8 of 10
    a = step_indices(10, 0, 2, 2, 0, seed=0)
    b = step_indices(10, 0, 2, 2, 1, seed=0)
    assert not set(a) & set(b)
    assert not np.array_equal(step_indices(10, 2, 2, 2, 0, seed=0), step_indices(10, 2, 2, 2, 0, seed=1))


def test_resume_continues_exactly(tiny_cache, tmp_path):
    full = train(cfg(), tiny_cache, tmp_path / "a", val_cache_path=tiny_cache, progress=False, threads=1)
    part = train(cfg(), tiny_cache, tmp_path / "b", val_cache_path=tiny_cache, progress=False, threads=1, stop_at=3)
    assert part.checkpoint is None and part.step == 3
    assert read_checkpoint(tmp_path / "b" / "last.pt")["step"] == 3
    resumed = train(
        cfg(), tiny_cache, tmp_path / "b", val_cache_path=tiny_cache, resume=True, progress=False, threads=1
    )
    assert resumed.step == 6
    a, b = full.model.state_dict(), resumed.model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    ha = read_checkpoint(full.checkpoint)["history"]
    hb = read_checkpoint(resumed.checkpoint)["history"]
    assert [h["step"] for h in ha] == [3, 6] == [h["step"] for h in hb]
    assert ha[-1]["val"] == hb[-1]["val"]


def test_resume_refuses_another_config(tiny_cache, tmp_path):
    train(cfg(), tiny_cache, tmp_path, progress=False, threads=1, stop_at=2)
    with pytest.raises(PiHError, match="another config"):
        train(cfg(steps=8), tiny_cache, tmp_path, resume=True, progress=False, threads=1)


def test_checkpoint_holds_config_and_anchors(tiny_cache, tmp_path):
    r = train(cfg(steps=2), tiny_cache, tmp_path, progress=False, threads=1)
    model, tc, payload = load_model(r.checkpoint)
    assert tc == cfg(steps=2) and "optimizer" not in payload
    assert model.free_move_anchors.shape == (4, 30, 2) and torch.isfinite(model.free_move_anchors).all()
    # Anchors are K-means centres of the moving GT paths: all lie on the straight line y = 0.
    assert model.free_move_anchors[..., 1].abs().max() < 1e-3
    assert "optimizer" in read_checkpoint(tmp_path / "last.pt")


def test_bad_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="missing"):
        load_model(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_model(tmp_path / "junk.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a PiH checkpoint"):
        load_model(tmp_path / "other.pt")


@pytest.mark.slow
def test_distributed_two_processes_end_with_identical_weights(tiny_cache, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun) if torchrun.exists() else sys.executable] + (
        [] if torchrun.exists() else ["-m", "torch.distributed.run"]
    )
    cmd += [
        "--nproc-per-node",
        "2",
        "--master-port",
        "29533",
        str(Path(__file__).with_name("ddp_worker.py")),
        str(tiny_cache),
        str(tmp_path),
    ]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    a = torch.load(tmp_path / "rank0.pt")
    b = torch.load(tmp_path / "rank1.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    init = load_model(tmp_path / "model.pt")[0].state_dict()
    assert all(torch.equal(init[k], a[k]) for k in a)  # rank 0 saved what both ranks hold


def test_map_drop_augmentation_cache_and_mixing(tiny_cache, tmp_path):
    from pih.train import mixed_batch

    data = tiny_cache.parent / "data"
    build_cache(data, tmp_path / "aug", workers=1, progress=False, max_drop_rate=1.0, drop_seed=1)
    intact, aug = load_cache(tiny_cache), load_cache(tmp_path / "aug")
    assert aug.scenario_ids == intact.scenario_ids
    # Rates drawn up to 100 %: lanes near the future are gone, so fewer road segments (a rate
    # below 1/16 rounds to no lane at all for these 8-lane maps).
    n_aug = aug.arrays["x_road_valid"].any(-1).sum(-1)
    n_intact = intact.arrays["x_road_valid"].any(-1).sum(-1)
    assert (n_aug <= n_intact).all() and (n_aug < n_intact).sum() >= 6
    idx = np.arange(8)
    plain = mixed_batch(intact, aug, 0.0, idx, step=0, seed=0)
    torch.testing.assert_close(plain.x_road, torch.from_numpy(np.array(intact.arrays["x_road"])))
    mixed = mixed_batch(intact, aug, 0.5, idx, step=0, seed=0)
    took = (mixed.x_road != plain.x_road).flatten(1).any(-1)
    assert 0 < took.sum() < 8
    torch.testing.assert_close(mixed.x_road[took], torch.from_numpy(np.array(aug.arrays["x_road"]))[took])
    torch.testing.assert_close(mixed.future_xy, plain.future_xy)  # ground truth is the same scene
    again = mixed_batch(intact, aug, 0.5, idx, step=0, seed=0)
    torch.testing.assert_close(again.x_road, mixed.x_road)
    with pytest.raises(PiHError, match="augmentation cache"):
        train(dataclasses.replace(cfg(), map_drop_augment=0.5), tiny_cache, tmp_path / "r", progress=False)
    with pytest.raises(PiHError, match="outside 0..1"):
        train(
            dataclasses.replace(cfg(), map_drop_augment=1.5),
            tiny_cache,
            tmp_path / "r",
            progress=False,
            augment_cache_path=tmp_path / "aug",
        )


# ------------------------------------------------------------- fine-tuning, mixing, mirroring


def _mirror_scene(scene):
    """The scene reflected about the world x axis (y -> -y): left and right boundaries swap."""
    from pih.scene import LaneGraph

    ag = scene.agents
    flip = np.array([1.0, -1.0])
    agents = dataclasses.replace(
        ag, position_m=ag.position_m * flip, velocity_mps=ag.velocity_mps * flip, heading_rad=-ag.heading_rad
    )
    ln = scene.lanes
    f3 = np.array([1.0, -1.0, 1.0])
    lanes = LaneGraph.build(
        ln.lane_id.tolist(),
        [b[v] * f3 for b, v in zip(ln.right_boundary_m, ln.right_boundary_valid)],
        [b[v] * f3 for b, v in zip(ln.left_boundary_m, ln.left_boundary_valid)],
        ln.is_intersection.tolist(),
        ln.lane_type.tolist(),
        [r[m].tolist() for r, m in zip(ln.successors, ln.successors_valid)],
        [r[m].tolist() for r, m in zip(ln.predecessors, ln.predecessors_valid)],
        [None if x < 0 else int(x) for x in ln.right_neighbor_id],
        [None if x < 0 else int(x) for x in ln.left_neighbor_id],
    )
    return scene.replace(agents=agents, lanes=lanes)


def test_mirror_batch_equals_features_of_the_mirrored_scene():
    from pih.data import synth
    from pih.features import collate, scene_features
    from pih.train import mirror_batch

    scene = synth.generate_scene(3, 0, behaviour="left_turn")
    batch = collate([scene_features(scene)])
    mirrored = collate([scene_features(_mirror_scene(scene))])
    mirror_batch(batch, torch.tensor([True]))
    for name in ("x_tar", "x_obs", "x_road", "road_paths", "future_xy", "gt_path"):
        torch.testing.assert_close(getattr(batch, name), getattr(mirrored, name), atol=2e-3, rtol=0, msg=name)
    # Twice is the identity; an unflipped sample is untouched.
    b2 = collate([scene_features(scene)] * 2)
    orig = collate([scene_features(scene)] * 2)
    mirror_batch(b2, torch.tensor([True, False]))
    mirror_batch(b2, torch.tensor([True, False]))
    torch.testing.assert_close(b2.x_road, orig.x_road)
    torch.testing.assert_close(b2.gt_path, orig.gt_path)


def test_concat_caches_read_rows_of_each(tiny_cache):
    from pih.train import load_caches

    one = load_cache(tiny_cache)
    both = load_caches([tiny_cache, tiny_cache])
    assert both.num_scenes == 16 and both.arrays["x_road"].shape[0] == 16
    idx = np.array([1, 7, 8, 15])
    np.testing.assert_array_equal(both.arrays["x_tar"][idx], one.arrays["x_tar"][np.array([1, 7, 0, 7])])


def test_fine_tune_starts_from_the_checkpoint_and_keeps_its_anchors(tiny_cache, tmp_path):
    base = train(cfg(steps=2), tiny_cache, tmp_path / "base", progress=False, threads=1)
    base_model, _, _ = load_model(base.checkpoint)
    tuned_cfg = dataclasses.replace(
        cfg(steps=2), init_checkpoint=str(base.checkpoint), lr=1e-9, min_lr=1e-9, mix_share=0.5, mirror_prob=0.5
    )
    tuned = train(tuned_cfg, tiny_cache, tmp_path / "tuned", mix_cache_path=tiny_cache, progress=False, threads=1)
    torch.testing.assert_close(tuned.model.free_move_anchors, base_model.free_move_anchors)
    for (n, a), (_, b) in zip(tuned.model.state_dict().items(), base_model.state_dict().items()):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0, msg=n)  # lr ~ 0: the weights are the start's
    with pytest.raises(PiHError, match="mix cache"):
        train(dataclasses.replace(cfg(steps=2), mix_share=0.5), tiny_cache, tmp_path / "x", progress=False, threads=1)
    with pytest.raises(PiHError, match="another model config"):
        train(
            dataclasses.replace(cfg(steps=2, variant="road_only"), init_checkpoint=str(base.checkpoint)),
            tiny_cache,
            tmp_path / "y",
            progress=False,
            threads=1,
        )
