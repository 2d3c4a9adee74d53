"""`pih eval` and the map-drop robustness sweep: read scenes, (optionally) break their maps with
the map-drop protocol, featurise once, and score the model, its variants or the baselines."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pih.baselines import BASELINES, predict_baseline
from pih.errors import DataFormatError, PiHError
from pih.features import FeatureConfig, SceneFeatures, scene_features
from pih.metrics import MetricAccumulator
from pih.predictor import Predictor, SelectorSettings
from pih.scene import ROBUSTNESS_RATES, Scene, drop_map


@dataclass
class SceneSet:
    """Scenes read from a folder, and the folders that could not be read (with the reason)."""

    scenes: list[Scene]
    skipped: list[str]


def load_scenes(root: Path | str, limit: int | None = None, workers: int = 2, progress: bool = True) -> SceneSet:
    """Every readable scenario folder under ``root`` (sorted); unreadable ones are listed."""
    from pih.data import find_scenes
    from pih.data.formats import read_or_reason

    dirs = [str(d) for d in find_scenes(root)][:limit]
    if not dirs:
        raise DataFormatError(root, "no scenario folders found")
    if workers > 1 and len(dirs) > 32:
        with mp.get_context("fork" if hasattr(os, "fork") else None).Pool(workers) as pool:
            results = list(
                tqdm(
                    pool.imap(read_or_reason, dirs, chunksize=16),
                    total=len(dirs),
                    desc="read",
                    unit="scene",
                    disable=not progress,
                )
            )
    else:
        results = [read_or_reason(d) for d in tqdm(dirs, desc="read", unit="scene", disable=not progress)]
    scenes = [r for r in results if isinstance(r, Scene)]
    skipped = [r for r in results if isinstance(r, str)]
    return SceneSet(scenes, skipped)


def featurise(
    scenes: list[Scene],
    cfg: FeatureConfig,
    drop_rate: float = 0.0,
    seed: int = 0,
    progress: bool = False,
    drop_mode: str = "near-future",
) -> list[SceneFeatures]:
    """Features of every scene after a map drop of ``drop_mode`` at ``drop_rate`` (0 = intact map)."""
    out = []
    for s in tqdm(scenes, desc=f"features@{drop_rate:.0%}", unit="scene", disable=not progress):
        if drop_rate > 0:
            s = drop_map(s, drop_rate, seed, future_len=cfg.future_steps, mode=drop_mode)
        f = scene_features(s, cfg)
        if not f.has_future:
            raise DataFormatError(s.scenario_id, f"scene has no {cfg.future_steps}-step future to score")
        out.append(f)
    return out


def score_rows(
    model: Predictor | str,
    features: list[SceneFeatures],
    sel: SelectorSettings = SelectorSettings(),
    batch_size: int = 64,
) -> MetricAccumulator:
    """Per-scene metrics of a Predictor (or a baseline name: cv, cv-k6) on featurised scenes."""
    acc = MetricAccumulator(k=sel.num_modes)
    for start in range(0, len(features), batch_size):
        chunk = features[start : start + batch_size]
        gt = np.stack([f.future_xy for f in chunk]).astype(np.float64)
        gt_valid = np.stack([f.future_valid for f in chunk])
        if isinstance(model, str):
            pred, scores, valid = predict_baseline(model, chunk, gt.shape[1])
        else:
            out = model.run(chunk, sel)
            pred, scores, valid = out.trajectories.numpy(), out.scores.numpy(), out.trajectory_valid.numpy()
        acc.add(pred, scores, valid, gt, gt_valid)
    return acc


def score(
    model: Predictor | str,
    features: list[SceneFeatures],
    sel: SelectorSettings = SelectorSettings(),
    batch_size: int = 64,
) -> dict:
    """Metrics summary of a Predictor (or a baseline name: cv, cv-k6) on featurised scenes."""
    return score_rows(model, features, sel, batch_size).summary()


def model_name(model: Predictor | str) -> str:
    return model if isinstance(model, str) else model.name


def resolve_model(checkpoint: Path | None, variant: str | None, baseline: str | None) -> Predictor | str:
    """The thing `pih eval` scores: a baseline, a checkpoint, or a bundled variant."""
    if baseline is not None:
        if baseline not in BASELINES:
            raise PiHError(f"unknown baseline {baseline!r}; choose one of {', '.join(BASELINES)}")
        return baseline
    if checkpoint is not None:
        pred = Predictor.from_checkpoint(checkpoint)
        if variant is not None and pred.train_cfg.variant != variant:
            raise PiHError(f"{checkpoint}: holds variant {pred.train_cfg.variant!r}, not {variant!r}")
        return pred
    return Predictor.from_checkpoint(None, variant or "full")


def evaluate(
    data: Path,
    model: Predictor | str,
    drop_rate: float = 0.0,
    seed: int = 0,
    limit: int | None = None,
    sel: SelectorSettings = SelectorSettings(),
    progress: bool = True,
    workers: int = 2,
) -> dict:
    """The `pih eval` JSON: metrics plus num_scenes, drop_rate, model, data, skipped (every scene
    that could not be read or scored, with its reason). Reading and features run in ``workers``
    processes while the network scores full batches (pih.results.per_scene_results)."""
    from pih.results import per_scene_results, summary_from_rows

    if not 0.0 <= drop_rate <= 1.0:
        raise PiHError(f"--drop-rate {drop_rate} is outside 0..1 (a fraction: 0.1 = 10 %)")
    rows, _ = per_scene_results(
        data, model, drop_rate, seed, limit, sel, cache=False, progress=progress, workers=workers
    )
    bad = [f"{r['path']}: {r['error']}" for r in rows if r["error"]]
    if len(bad) == len(rows):
        raise DataFormatError(data, f"no scene could be scored ({len(bad)} skipped; first: {bad[0]})")
    result = summary_from_rows(rows)
    result.update({"drop_rate": drop_rate, "model": model_name(model), "data": str(data), "skipped": bad})
    return result


def robustness_sweep(
    scenes: list[Scene],
    models: list[Predictor | str],
    rates=ROBUSTNESS_RATES,
    seed: int = 0,
    sel: SelectorSettings = SelectorSettings(),
    progress: bool = True,
    drop_mode: str = "near-future",
    workers: int = 0,
) -> dict:
    """{model: {rate: summary}} with features built once per rate and shared by all models; holes
    are placed by ``drop_mode`` (pih.scene.DROP_MODES). With ``workers`` > 1 the scenes are split
    into runs of :data:`SWEEP_CHUNK` that forked workers break, featurise and score at every rate
    (one torch thread each); the batches of 64 are the same as in one process, so are the metrics."""
    job: dict[str, Any] = {
        "scenes": scenes,
        "models": models,
        "cfgs": [m.feature_config if isinstance(m, Predictor) else FeatureConfig() for m in models],
        "rates": tuple(rates),
        "seed": seed,
        "sel": sel,
        "drop_mode": drop_mode,
    }
    from pih.workers import can_fork, forked_map

    chunks = [range(i, min(i + SWEEP_CHUNK, len(scenes))) for i in range(0, len(scenes), SWEEP_CHUNK)]
    if workers > 1 and len(chunks) > 1 and can_fork():
        accs: dict[tuple[int, float], MetricAccumulator] = {}
        bar = tqdm(total=len(scenes), desc="map-drop sweep", unit="scene", disable=not progress)
        try:
            for chunk, part in zip(chunks, forked_map(_sweep_chunk, chunks, job, workers, "sweep")):
                for key, acc in part.items():
                    into = accs.setdefault(key, MetricAccumulator(k=acc.k))
                    for name, arrays in acc.rows.items():
                        into.rows.setdefault(name, []).extend(arrays)
                bar.update(len(chunk))
        finally:
            bar.close()
    else:
        accs = _sweep_chunk(job, range(len(scenes)), progress=progress)
    return {
        model_name(m): {f"{rate:.2f}": accs[(j, rate)].summary() for rate in job["rates"]} for j, m in enumerate(models)
    }


#: Scenes per job of a forked sweep worker: a multiple of score_rows' batch of 64.
SWEEP_CHUNK = 128


def _sweep_chunk(job: dict, idx: range, progress: bool = False) -> dict[tuple[int, float], MetricAccumulator]:
    """Per-scene metrics of the scenes ``idx`` of a sweep (:func:`robustness_sweep`): one
    accumulator per (model index, rate)."""
    scenes = [job["scenes"][i] for i in idx]
    out: dict[tuple[int, float], MetricAccumulator] = {}
    for rate in job["rates"]:
        by_cfg: dict[FeatureConfig, list[SceneFeatures]] = {}
        for j, (m, cfg) in enumerate(zip(job["models"], job["cfgs"])):
            if cfg not in by_cfg:
                by_cfg[cfg] = featurise(scenes, cfg, rate, job["seed"], progress=progress, drop_mode=job["drop_mode"])
            out[(j, rate)] = score_rows(m, by_cfg[cfg], job["sel"])
    return out


def relative_increase(sweep: dict, metric: str = "minFDE", block: str = "K6") -> dict[str, dict[str, float]]:
    """{model: {rate: metric(rate) / metric(0) - 1}} of a robustness sweep."""
    rel = {}
    for name, by_rate in sweep.items():
        base = by_rate["0.00"][block][metric]
        rel[name] = {r: (v[block][metric] / base - 1.0) if base > 0 else float("nan") for r, v in by_rate.items()}
    return rel


def write_json(obj: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))
