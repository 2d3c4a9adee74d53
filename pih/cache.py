"""Feature cache: scenario folders -> one .npy per batch field, read memory-mapped by training.

``pih cache --data DIR --out CACHE`` fills it in parallel over processes with a progress bar.
The cache records the FeatureConfig it was built with; training refuses a cache whose config
differs from the model's.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pih.config import from_dict, to_dict
from pih.errors import DataFormatError, PiHError
from pih.features import BATCH_FIELDS, FeatureConfig, scene_features
from pih.scene import drop_map

#: Training holes are placed blind to the future (docs/design.md): never the evaluation's rule.
TRAIN_DROP_MODE = "random"
#: The drop modes a training cache may draw from (each scene draws one); all future-blind.
TRAIN_DROP_MODES: tuple[str, ...] = ("random", "route")

META_FILE = "meta.json"


def _features_of(args: tuple[str, FeatureConfig, float, int, str]):
    """Worker: (path, cfg, drop rate, drop seed, drop mode) -> (path, {field: array}, scenario id,
    behaviour) or (path, error, None, None). A positive drop rate applies the map drop first."""
    import warnings

    from pih.data import read_scene

    path, cfg, drop_rate, drop_seed, drop_mode = args
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = read_scene(path)
        if drop_rate > 0:
            scene = drop_map(scene, drop_rate, drop_seed, future_len=cfg.future_steps, mode=drop_mode)
        f = scene_features(scene, cfg)
        if not f.has_future:
            raise DataFormatError(path, f"scene has no {cfg.future_steps}-step future after its current step")
        arrays = {name: np.asarray(getattr(f, name)) for name in BATCH_FIELDS}
        return path, arrays, scene.scenario_id, str(scene.extras.get("behaviour", ""))
    except PiHError as e:
        return path, str(e), None, None


def build_cache(
    data_dir: Path,
    out: Path,
    cfg: FeatureConfig = FeatureConfig(),
    workers: int = 2,
    progress: bool = True,
    limit: int | None = None,
    max_drop_rate: float = 0.0,
    drop_seed: int = 0,
    drop_modes: tuple[str, ...] = (TRAIN_DROP_MODE,),
) -> int:
    """Featurise every scenario folder under ``data_dir`` into ``out``; returns the scene count.

    Unreadable scenes are skipped and listed in meta.json under "skipped" (never silently).
    ``max_drop_rate`` > 0 builds a map-drop augmentation cache: scene i loses lanes at a rate drawn
    uniformly from [0.02, max_drop_rate] by rng(drop_seed, i), chosen blind to the future
    (TRAIN_DROP_MODE: near the agent or along any of its candidate routes, never by the ground truth).
    With several ``drop_modes`` (TRAIN_DROP_MODES), scene i draws its mode by rng(drop_seed, i, 1).
    """
    if not 0.0 <= max_drop_rate <= 1.0:
        raise PiHError(f"--max-drop-rate {max_drop_rate} is outside 0..1")
    bad = [m for m in drop_modes if m not in TRAIN_DROP_MODES]
    if bad or not drop_modes:
        raise PiHError(
            f"training drop modes must be future-blind: {', '.join(TRAIN_DROP_MODES)} (got {', '.join(drop_modes)})"
        )
    from pih.data import find_scenes

    dirs = [str(d) for d in find_scenes(data_dir)]
    if limit is not None:
        dirs = dirs[:limit]
    if not dirs:
        raise DataFormatError(data_dir, "no scenario folders found")
    tmp = Path(str(out) + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    rates = [
        float(np.random.default_rng([drop_seed, i]).uniform(min(0.02, max_drop_rate), max_drop_rate))
        if max_drop_rate > 0
        else 0.0
        for i in range(len(dirs))
    ]
    modes = [
        drop_modes[int(np.random.default_rng([drop_seed, i, 1]).integers(len(drop_modes)))]
        if len(drop_modes) > 1
        else drop_modes[0]
        for i in range(len(dirs))
    ]
    jobs = [(d, cfg, r, drop_seed, m) for d, r, m in zip(dirs, rates, modes)]
    results: dict[str, np.memmap] = {}
    ids, behaviours, skipped = [], [], []
    n_ok = 0
    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context()
    pool = ctx.Pool(workers) if workers > 1 else None
    it = pool.imap(_features_of, jobs, chunksize=16) if pool else map(_features_of, jobs)
    try:
        for _path, arrays, sid, beh in tqdm(it, total=len(jobs), desc="features", unit="scene", disable=not progress):
            if sid is None:
                skipped.append(arrays)
                continue
            if not results:
                for name, a in arrays.items():
                    results[name] = np.lib.format.open_memmap(
                        tmp / f"{name}.npy", mode="w+", dtype=a.dtype, shape=(len(jobs),) + a.shape
                    )
            for name, a in arrays.items():
                results[name][n_ok] = a
            ids.append(sid)
            behaviours.append(beh)
            n_ok += 1
    finally:
        if pool:
            pool.close()
            pool.join()
    if n_ok == 0:
        shutil.rmtree(tmp)
        raise DataFormatError(data_dir, f"no usable scenes ({len(skipped)} skipped; first: {skipped[:1]})")
    # Truncate to the scenes that made it (rewrite headers with the true length).
    for name, arr in results.items():
        arr.flush()
        full = np.load(tmp / f"{name}.npy", mmap_mode="r")
        np.save(tmp / f"{name}.tmp.npy", np.ascontiguousarray(full[:n_ok]))
        del full
        os.replace(tmp / f"{name}.tmp.npy", tmp / f"{name}.npy")
    meta = {
        "feature_config": to_dict(cfg),
        "num_scenes": n_ok,
        "scenario_ids": ids,
        "behaviours": behaviours,
        "skipped": skipped,
        "source": str(data_dir),
        "max_drop_rate": max_drop_rate,
        "drop_seed": drop_seed,
        "drop_mode": "+".join(drop_modes) if max_drop_rate > 0 else None,
    }
    (tmp / META_FILE).write_text(json.dumps(meta))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return n_ok


@dataclass
class FeatureCache:
    """A built cache: arrays[field] is [S, ...] (memory-mapped), plus its meta data."""

    path: Path
    arrays: dict[str, np.ndarray]
    feature_config: FeatureConfig
    scenario_ids: list[str]
    behaviours: list[str]

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)


def free_move_paths(cache: FeatureCache) -> np.ndarray:
    """Ground-truth paths [S, M, 2] of the moving focal agents in a cache: the data the
    free-move anchors are fitted to (K-means, pih.anchors.fit_free_move_anchors)."""
    moving = ~np.asarray(cache.arrays["standing"])
    return np.asarray(cache.arrays["gt_path"])[moving].astype(np.float64)


def load_cache(path: Path | str, in_memory: bool = False) -> FeatureCache:
    """Open a cache folder (memory-mapped unless ``in_memory``)."""
    path = Path(path)
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise DataFormatError(path, "not a feature cache (no meta.json); build one with `pih cache`")
    meta = json.loads(meta_path.read_text())
    arrays = {}
    for name in BATCH_FIELDS:
        f = path / f"{name}.npy"
        if not f.is_file():
            raise DataFormatError(f, "cache field is missing; rebuild the cache")
        arrays[name] = np.load(f, mmap_mode=None if in_memory else "r")
    return FeatureCache(
        path=path,
        arrays=arrays,
        feature_config=from_dict(FeatureConfig, meta["feature_config"]),
        scenario_ids=meta["scenario_ids"],
        behaviours=meta["behaviours"],
    )


def upgrade_kinematics(path: Path | str) -> int:
    """Rebuild the velocity and acceleration channels of a cache's agent features from its stored
    positions by the current rule (pih.features.recompute_kinematics), in place; returns the scene
    count. Equal, up to float32 rounding, to building the cache again from the scenes."""
    from pih.features import recompute_kinematics

    path = Path(path)
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise DataFormatError(path, "not a feature cache (no meta.json)")
    n = 0
    for name, valid_name in (("x_tar", "x_tar_valid"), ("x_obs", "x_obs_valid")):
        arr = np.load(path / f"{name}.npy", mmap_mode="r+")
        valid = np.load(path / f"{valid_name}.npy", mmap_mode="r")
        n = len(arr)
        for start in range(0, n, 2048):
            sl = slice(start, min(n, start + 2048))
            arr[sl] = recompute_kinematics(np.asarray(arr[sl]), np.asarray(valid[sl]))
        arr.flush()
        del arr
    meta = json.loads(meta_path.read_text())
    meta["kinematics"] = "smoothed-0.3s"
    meta_path.write_text(json.dumps(meta))
    return n
