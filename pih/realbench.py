"""The real-data benchmark: every real log the project can read, cut into forecasting windows
grouped by log, and leave-one-log-out (LOLO) training and scoring.

Why LOLO: the project is judged on logs of other cities and maps than the ones it has, so a
held-out log (its map, its traffic) is the closest estimate. Windows of one log never straddle
train and test; overlapping publications of one log (the nuScenes Boston clips cut from
scene-0103) are one log.

Layout of a real set (``pih real build``): ``OUT/<log>/<scenario folders>`` (AV2 format, so every
command reads it) and ``OUT/real_set.json`` (logs, sources, window counts, skipped inputs).
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from pih.baselines import BASELINES
from pih.errors import PiHError
from pih.paths import safe_name
from pih.scene import Scene

if TYPE_CHECKING:
    from pih.predictor import Predictor

SET_FILE = "real_set.json"
_NUSC_SCENE = re.compile(r"scene-\d{4}")


@dataclass(frozen=True)
class RealLog:
    """One log of real driving: its fold name, source kind and the files that hold it."""

    name: str
    source: str  # av2-sensor | av2-scenario | scenarionet
    paths: tuple[str, ...]


def _log_name_of_pkl(path: Path) -> str:
    m = _NUSC_SCENE.search(path.name)
    if m:  # nuScenes: whole scenes and clips cut from them are one log
        return f"nuscenes-{m.group(0)}"
    stem = path.stem
    for prefix in ("sd_", "wa_sd_"):
        if stem.startswith(prefix):
            stem = stem[len(prefix) :]
    return "waymo-" + stem.split("_")[-1] if "waymo" in str(path).lower() or "tfrecord" in stem else stem


def discover_real_logs(root: Path | str) -> list[RealLog]:
    """The real logs under a data root holding ``av2/`` and/or ``scenarionet/`` (or any folder of
    AV2 sensor logs, AV2 scenarios and ScenarioNet files)."""
    from pih.data import detect_format, find_scenes

    root = Path(root)
    if not root.exists():
        raise PiHError(f"{root}: no such data folder")
    logs: dict[str, list[str]] = {}
    source: dict[str, str] = {}
    for ann in sorted(root.rglob("annotations.feather")):
        log = ann.parent
        name = f"av2-sensor-{log.name[:8]}"
        logs.setdefault(name, []).append(str(log))
        source[name] = "av2-sensor"
    for p in find_scenes(root):
        fmt = detect_format(p)
        if fmt == "av2":
            name = f"av2-scenario-{p.name[:8]}"
            source[name] = "av2-scenario"
        elif fmt == "scenarionet":
            name = _log_name_of_pkl(p)
            source[name] = "scenarionet"
        else:
            continue
        logs.setdefault(name, []).append(str(p))
    # Log names come from file and folder names and become folders of the real set: made safe.
    return [RealLog(safe_name(n), source[n], tuple(sorted(v))) for n, v in sorted(logs.items())]


def _dedupe_key(s: Scene) -> tuple:
    """The focal track, its motion over the last 1 s and the next 3 s, and where its nearest
    neighbour stands relative to it (0.5 m / 1 m cells). Clips of one log restart their clocks
    and move their origin, so neither time nor absolute position is used."""
    f, cur = s.focal_index, s.current_step
    ag = s.agents
    pts = ag.position_m[f, [max(0, cur - 10), cur, s.num_timesteps - 1]]
    others = np.flatnonzero(ag.valid[:, cur] & (np.arange(ag.num_agents) != f))
    rel = (0, 0)
    if len(others):
        d = ag.position_m[others, cur] - ag.position_m[f, cur]
        rel = tuple(np.round(d[np.argmin(np.linalg.norm(d, axis=-1))]).astype(int).tolist())
    return (s.focal_track_id, *np.round(np.diff(pts, axis=0) / 0.5).astype(int).ravel().tolist(), *rel)


def windows_of(log: RealLog, cfg) -> tuple[list[Scene], list[str]]:
    """(windows, skipped reasons) of one log; duplicates across overlapping files are dropped."""
    from pih.data import read_scene
    from pih.data.av2 import cut_windows, read_sensor_log
    from pih.data.scenarionet import scenarionet_windows
    from pih.data.windows import cut_track_windows

    unique: list[Scene] = []
    skipped: list[str] = []
    seen: set[tuple] = set()  # keys of windows of earlier files: one file never repeats a window
    for p in log.paths:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if log.source == "av2-sensor":
                    scenes = cut_windows(read_sensor_log(p), cfg)
                elif log.source == "av2-scenario":
                    s = read_scene(p)
                    scenes = cut_track_windows(
                        s.scenario_id,
                        s.city,
                        s.timestamps_ns,
                        s.agents,
                        s.lanes,
                        s.areas,
                        cfg,
                        description=f"AV2 scenario {s.scenario_id}",
                    )
                else:
                    scenes = scenarionet_windows(p, cfg)
        except PiHError as e:
            skipped.append(str(e))
            continue
        keys = [_dedupe_key(s) for s in scenes]
        unique += [s for s, k in zip(scenes, keys) if k not in seen]
        seen.update(keys)
    return unique, skipped


def focal_speed_mps(s: Scene) -> float:
    """The focal agent's speed over its last 0.5 s of history (positions only)."""
    p = s.agents.position_m[s.focal_index]
    return float(np.linalg.norm(p[s.current_step] - p[max(0, s.current_step - 5)]) / 0.5)


def build_real_set(root: Path | str, out: Path | str, cfg=None, progress: bool = True) -> dict:
    """Write every real log's windows under ``out/<log>/`` and a summary ``out/real_set.json``."""
    from pih.data.av2 import WindowConfig, write_scenario

    cfg = cfg or WindowConfig()
    out = Path(out)
    logs = discover_real_logs(root)
    if not logs:
        raise PiHError(f"{root}: no real logs found (AV2 sensor logs, AV2 scenarios or ScenarioNet files)")
    summary: dict = {"root": str(root), "window_config": asdict(cfg), "logs": []}
    for log in tqdm(logs, desc="real logs", unit="log", disable=not progress):
        scenes, skipped = windows_of(log, cfg)
        folder = out / log.name
        folder.mkdir(parents=True, exist_ok=True)
        for s in scenes:
            write_scenario(s, folder)
        speeds = [focal_speed_mps(s) for s in scenes]
        summary["logs"].append(
            {
                **asdict(log),
                "windows": len(scenes),
                "skipped": skipped,
                "city": scenes[0].city if scenes else "",
                "median_speed_mps": float(np.median(speeds)) if speeds else None,
            }
        )
    (out / SET_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def read_real_set(path: Path | str) -> dict:
    p = Path(path) / SET_FILE
    if not p.is_file():
        raise PiHError(f"{path}: not a real set (no {SET_FILE}); build one with `pih real build`")
    return json.loads(p.read_text())


# --------------------------------------------------------------------------------- LOLO


@dataclass(frozen=True)
class FineTuneRecipe:
    """How a synthetic-pretrained model is adapted to real windows (one LOLO fold or the bundle)."""

    name: str = "real-ft"
    steps: int = 400
    batch_size: int = 64
    lr: float = 2e-4
    min_lr: float = 1e-5
    synthetic_share: float = 0.5  # share of each batch drawn from synthetic scenes (keeps them known)
    mirror_prob: float = 0.0
    map_drop_augment: float = 0.0
    # Future-blind drop modes of the map-drop caches read for map_drop_augment (pih.cache.TRAIN_DROP_MODES).
    drop_modes: tuple[str, ...] = ("random",)
    # Top drop rate of those caches; None: the study's augment_max_drop_rate.
    max_drop_rate: float | None = None
    seed: int = 0
    threads: int = 2

    def drop_rate(self, default: float) -> float:
        """Top drop rate of this recipe's map-drop caches: its own, else ``default`` (the study's)."""
        return default if self.max_drop_rate is None else self.max_drop_rate


@dataclass
class FoldResult:
    log: str
    num_windows: int
    metrics: dict = field(default_factory=dict)  # model name -> pih eval summary


def log_caches(
    real_dir: Path,
    cache_root: Path,
    cfg,
    progress: bool = True,
    max_drop_rate: float = 0.0,
    drop_seed: int = 0,
    drop_modes: tuple[str, ...] = ("random",),
) -> dict[str, Path]:
    """One feature cache per log of a real set (built once, reused by every fold); with
    ``max_drop_rate`` > 0, the future-blind map-drop augmentation caches of the same windows."""
    from pih.cache import build_cache

    out = {}
    suffix = f"_mapdrop{max_drop_rate:g}_seed{drop_seed}" if max_drop_rate > 0 else ""
    if suffix and tuple(drop_modes) != ("random",):
        suffix += "_" + "+".join(drop_modes)
    for entry in read_real_set(real_dir)["logs"]:
        if entry["windows"] == 0:
            continue
        c = cache_root / (entry["name"] + suffix)
        if not (c / "meta.json").is_file():
            build_cache(
                real_dir / entry["name"],
                c,
                cfg,
                workers=2,
                progress=progress,
                max_drop_rate=max_drop_rate,
                drop_seed=drop_seed,
                drop_modes=tuple(drop_modes),
            )
        out[entry["name"]] = c
    return out


def _file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fine_tune(
    base_checkpoint: Path,
    train_caches: list[Path],
    synthetic_caches: list[Path],
    out_dir: Path,
    recipe: FineTuneRecipe,
    progress: bool = True,
    augment_caches: list[Path] | None = None,
) -> Path:
    """Fine-tune ``base_checkpoint`` on real caches mixed with synthetic ones; returns model.pt.

    With ``recipe.map_drop_augment`` > 0, that share of the real samples is read from
    ``augment_caches`` (future-blind map-drop caches of the same windows, one per train cache)."""
    import dataclasses

    from pih.checkpoint import load_model
    from pih.train import train

    if recipe.map_drop_augment > 0 and (augment_caches is None or len(augment_caches) != len(train_caches)):
        raise PiHError(f"recipe {recipe.name}: map_drop_augment needs one augmentation cache per training cache")
    _, base_cfg, _ = load_model(base_checkpoint)
    cfg = dataclasses.replace(
        base_cfg,
        steps=recipe.steps,
        batch_size=recipe.batch_size,
        lr=recipe.lr,
        min_lr=recipe.min_lr,
        seed=recipe.seed,
        mix_share=recipe.synthetic_share,
        mirror_prob=recipe.mirror_prob,
        map_drop_augment=recipe.map_drop_augment,
        init_checkpoint=str(base_checkpoint),
        val_every=10**9,
        checkpoint_every=10**9,
    )
    # The base's content, not only its path: a base retrained in place must not reuse old fine-tunes.
    stamp = json.loads(
        json.dumps(
            {"base": str(base_checkpoint), "base_sha256": _file_sha256(base_checkpoint), "recipe": asdict(recipe)}
        )
    )
    info = out_dir / "run.json"
    if (out_dir / "model.pt").is_file() and info.is_file():
        done = json.loads(info.read_text())
        if {k: done.get(k) for k in stamp} == stamp:
            return out_dir / "model.pt"
    import time

    t = time.perf_counter()
    res = train(
        cfg,
        list(train_caches),
        out_dir,
        progress=progress,
        threads=recipe.threads,
        mix_cache_path=list(synthetic_caches) if recipe.synthetic_share > 0 else None,
        augment_cache_path=list(augment_caches) if recipe.map_drop_augment > 0 and augment_caches else None,
    )
    (out_dir / "last.pt").unlink(missing_ok=True)
    info.write_text(json.dumps({"wall_s": time.perf_counter() - t, **stamp}))
    assert res.checkpoint is not None
    return res.checkpoint


def score_folder(folder: Path, models: dict[str, Predictor | str]) -> dict:
    """pih eval summaries of several models (Predictors or baseline names) on one folder."""
    from pih.evaluate import featurise, load_scenes, score
    from pih.features import FeatureConfig

    ss = load_scenes(folder, progress=False)
    cfgs = {m.feature_config for m in models.values() if not isinstance(m, str)} or {FeatureConfig()}
    if len(cfgs) > 1:
        raise PiHError("the models to compare were trained on different feature configs")
    feats = featurise(ss.scenes, cfgs.pop())
    return {name: score(m, feats) for name, m in models.items()}


def pooled(folds: list[FoldResult], model: str) -> dict:
    """Window-weighted means over folds (exact: every metric is a mean over windows)."""
    n = sum(f.num_windows for f in folds if model in f.metrics)
    out: dict = {"num_scenes": n}
    for block in ("K6", "K1"):
        out[block] = {
            k: sum(f.metrics[model][block][k] * f.num_windows for f in folds if model in f.metrics) / n
            for k in ("minADE", "minFDE", "MR", "brier_minFDE")
        }
    return out


def run_lolo(
    real_dir: Path,
    base_checkpoint: Path,
    synthetic_caches: list[Path],
    work: Path,
    recipe: FineTuneRecipe,
    folds: list[str] | None = None,
    progress: bool = True,
    with_base: bool = True,
    max_drop_rate: float = 0.1,
    drop_seed: int = 1,
) -> list[FoldResult]:
    """Leave-one-log-out: per log, fine-tune on the others (plus synthetic) and score the held-out
    log; the synthetic-only base model and the constant-velocity baselines are scored beside it.
    A recipe with map-drop augmentation reads future-blind map-drop caches of the real windows
    (``max_drop_rate``, ``drop_seed``); ``synthetic_caches`` should then hold dropped ones too."""
    from pih.checkpoint import load_model
    from pih.predictor import Predictor

    _, base_cfg, _ = load_model(base_checkpoint)
    caches = log_caches(real_dir, work / "caches", base_cfg.model.features, progress=progress)
    aug = (
        log_caches(
            real_dir,
            work / "caches",
            base_cfg.model.features,
            progress,
            recipe.drop_rate(max_drop_rate),
            drop_seed,
            recipe.drop_modes,
        )
        if recipe.map_drop_augment > 0
        else None
    )
    names = [n for n in caches if folds is None or n in folds]
    base = Predictor.from_checkpoint(base_checkpoint)
    results = []
    for held in names:
        others = [caches[n] for n in caches if n != held]
        ckpt = fine_tune(
            base_checkpoint,
            others,
            synthetic_caches,
            work / recipe.name / held,
            recipe,
            progress,
            augment_caches=[aug[n] for n in caches if n != held] if aug else None,
        )
        tuned = Predictor.from_checkpoint(ckpt)
        models: dict[str, Predictor | str] = {recipe.name: tuned}
        if with_base:
            models.update({"synthetic-only": base, **{b: b for b in BASELINES}})
        metrics = score_folder(real_dir / held, models)
        n = next(iter(metrics.values()))["num_scenes"]
        results.append(FoldResult(held, n, metrics))
        if progress:
            m = metrics[recipe.name]
            tqdm.write(
                f"fold {held}: {n} windows, {recipe.name} K6 minFDE {m['K6']['minFDE']:.2f} "
                f"K1 minFDE {m['K1']['minFDE']:.2f}"
            )
    return results


def lolo_table(folds: list[FoldResult], models: list[str]) -> str:
    """Markdown: K=6 and K=1 minADE/minFDE/MR per fold and pooled, one row per (fold, model)."""
    head = (
        "| fold | windows | model | K6 minADE | K6 minFDE | K6 MR | K1 minADE | K1 minFDE | K1 MR |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []

    def row(fold: str, n: int, name: str, m: dict) -> str:
        k6, k1 = m["K6"], m["K1"]
        return (
            f"| {fold} | {n} | {name} | {k6['minADE']:.2f} | {k6['minFDE']:.2f} | {k6['MR']:.2f} | "
            f"{k1['minADE']:.2f} | {k1['minFDE']:.2f} | {k1['MR']:.2f} |"
        )

    for f in folds:
        rows += [row(f.log, f.num_windows, name, f.metrics[name]) for name in models if name in f.metrics]
    for name in models:
        p = pooled(folds, name)
        if p["num_scenes"]:
            rows.append(row("**pooled**", p["num_scenes"], f"**{name}**", p))
    return head + "\n".join(rows) + "\n"
