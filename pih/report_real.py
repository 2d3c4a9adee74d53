"""`pih report` with ``kind = "real"``: the real-traffic study, end to end from one config.

Steps (each reused when its output already matches the config): synthetic pretraining data and
caches; synthetic pretraining of each variant with future-blind map-drop augmentation; the real
set (every real log under ``data`` cut into windows); leave-one-log-out for each fine-tuning
recipe; the bundle candidates (each variant fine-tuned on every real log with ``bundle_recipe``);
the synthetic test set and the map-drop robustness (near-future and off-route) of pretrained and
fine-tuned models. Writes report.md, results.json and figures.
"""

from __future__ import annotations

import dataclasses
import json
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pih.baselines import BASELINES
from pih.config import from_dict, to_dict
from pih.errors import PiHError
from pih.report import DataSpec, ReportConfig, _Log, ensure_cache, ensure_data, ensure_trained, machine_description

if TYPE_CHECKING:
    from pih.predictor import Predictor

#: Fine-tuning recipes the real study can compare (name -> FineTuneRecipe overrides).
RECIPES: dict[str, dict] = {
    "ft": {},  # real windows + synthetic scenes, half and half
    "ft_mirror": {"mirror_prob": 0.5},  # ... and half of all samples mirrored (the driving side flips)
    "ft_real_only": {"synthetic_share": 0.0},
    # ... with the pretraining's future-blind map-drop augmentation kept: half of the real samples
    # and half of the synthetic ones have lanes dropped (random lanes near the agent, never by the future)
    "ft_drop": {"map_drop_augment": 0.5},
    # ... with the holes placed around one road-following candidate drawn at random (the evaluation's
    # geometry, still blind to the future: pih.scene DROP_MODES "route"), at rates up to 20 %
    "ft_route": {"map_drop_augment": 0.5, "drop_modes": ("route",), "max_drop_rate": 0.2},
}


@dataclass(frozen=True)
class RealReportConfig:
    """What the real study runs (configs/report_real.toml)."""

    kind: str = "real"
    name: str = "real"
    description: str = ""
    work_dir: str = "runs/report_real"
    data: str = ""  # root of the real logs: AV2 sensor logs / scenarios, ScenarioNet files
    train: DataSpec = field(default_factory=lambda: DataSpec(name="train", synth_n=20000, seed=1))
    val: DataSpec = field(default_factory=lambda: DataSpec(name="val", synth_n=500, seed=2))
    test: DataSpec = field(default_factory=lambda: DataSpec(name="test", synth_n=2000, seed=3))
    variants: tuple[str, ...] = ("full", "road_only")
    steps: int = 3000
    batch_size: int = 64
    lr: float = 5e-4
    seed: int = 0
    threads: int = 2
    val_every: int = 1000
    workers: int = 2
    map_drop_augment: float = 0.5
    augment_max_drop_rate: float = 0.1
    augment_drop_seed: int = 1
    # Second pretraining phase (0 steps: none): synthetic scenes only, a map_drop_augment share of them
    # holed by the future-blind refine_drop_modes at rates up to refine_max_drop_rate.
    refine_steps: int = 0
    refine_lr: float = 2e-4
    refine_drop_modes: tuple[str, ...] = ("route",)
    refine_max_drop_rate: float = 0.2
    recipes: tuple[str, ...] = ("ft", "ft_mirror")
    lolo_variant: str = "full"
    bundle_recipe: str = "ft"
    ft_steps: int = 400
    ft_lr: float = 2e-4
    ft_synthetic_share: float = 0.5
    drop_seed: int = 0
    eval_limit: int = 0

    def __post_init__(self) -> None:
        bad = [r for r in (*self.recipes, self.bundle_recipe) if r not in RECIPES]
        if bad:
            raise PiHError(f"recipes: unknown recipe {bad[0]!r}; choose from {', '.join(RECIPES)}")
        from pih.cache import TRAIN_DROP_MODES

        if self.refine_steps > 0 and not (
            self.refine_drop_modes and all(m in TRAIN_DROP_MODES for m in self.refine_drop_modes)
        ):
            raise PiHError(f"refine_drop_modes must be future-blind modes: {', '.join(TRAIN_DROP_MODES)}")
        if self.refine_steps > 0 and not (0.0 < self.refine_max_drop_rate <= 1.0):
            raise PiHError(f"refine_max_drop_rate = {self.refine_max_drop_rate} is outside (0, 1]")
        if self.lolo_variant not in self.variants:
            raise PiHError(f"lolo_variant {self.lolo_variant!r} is not one of variants {list(self.variants)}")
        if not self.data:
            raise PiHError("data: name the folder of real logs to study")

    def base_report_config(self) -> ReportConfig:
        """The pretraining settings in the form the synthetic report's steps take."""
        return ReportConfig(
            name=self.name,
            work_dir=self.work_dir,
            variants=self.variants,
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            seed=self.seed,
            threads=self.threads,
            val_every=self.val_every,
            workers=self.workers,
            augment_variants=self.variants,
            map_drop_augment=self.map_drop_augment,
            augment_max_drop_rate=self.augment_max_drop_rate,
            augment_drop_seed=self.augment_drop_seed,
        )

    def refine_recipe(self):
        """The second pretraining phase as a fine-tune of the pretrained model on synthetic scenes."""
        from pih.realbench import FineTuneRecipe

        return FineTuneRecipe(
            name="refine",
            steps=self.refine_steps,
            batch_size=self.batch_size,
            lr=self.refine_lr,
            synthetic_share=0.0,
            map_drop_augment=self.map_drop_augment,
            drop_modes=tuple(self.refine_drop_modes),
            max_drop_rate=self.refine_max_drop_rate,
            seed=self.seed,
            threads=self.threads,
        )

    def recipe(self, name: str):
        from pih.realbench import FineTuneRecipe

        return FineTuneRecipe(
            name=name,
            steps=self.ft_steps,
            batch_size=self.batch_size,
            lr=self.ft_lr,
            synthetic_share=self.ft_synthetic_share,
            seed=self.seed,
            threads=self.threads,
            **RECIPES[name],
        )


def load_real_config(raw: dict, path: Path) -> RealReportConfig:
    try:
        return from_dict(RealReportConfig, raw)
    except (TypeError, PiHError) as e:
        raise PiHError(f"{path}: {e}") from None


def is_real_config(path: Path) -> bool:
    try:
        return tomllib.loads(path.read_text()).get("kind") == "real"
    except (OSError, tomllib.TOMLDecodeError):
        return False


def _speed_bins(real_dir: Path, folds: list, models: dict[str, dict[str, Predictor | str]]) -> dict:
    """K=1 minFDE by the target's speed over its last 0.5 s, pooled over held-out folds."""
    from pih.evaluate import featurise, load_scenes, score_rows
    from pih.features import FeatureConfig
    from pih.metrics import MetricAccumulator
    from pih.realbench import focal_speed_mps

    edges = (0.0, 2.0, 5.0, 10.0, float("inf"))
    rows: dict[str, list] = {}
    speeds: list[float] = []
    for f in folds:
        ss = load_scenes(real_dir / f.log, progress=False)
        cfg = next((m.feature_config for m in models[f.log].values() if not isinstance(m, str)), FeatureConfig())
        feats = featurise(ss.scenes, cfg)
        speeds += [focal_speed_mps(s) for s in ss.scenes]
        for name, m in models[f.log].items():
            acc: MetricAccumulator = score_rows(m, feats)
            rows.setdefault(name, []).append(acc.column("1_fde"))
    sp = np.asarray(speeds)
    out: dict[str, Any] = {"edges": list(edges), "count": [], "K1_minFDE": {}}
    for lo, hi in zip(edges[:-1], edges[1:]):
        out["count"].append(int(((sp >= lo) & (sp < hi)).sum()))
    for name, parts in rows.items():
        v = np.concatenate(parts)
        out["K1_minFDE"][name] = [
            float(v[(sp >= lo) & (sp < hi)].mean()) if ((sp >= lo) & (sp < hi)).any() else None
            for lo, hi in zip(edges[:-1], edges[1:])
        ]
    return out


def run_real_report(cfg: RealReportConfig, out: Path, progress: bool = True) -> dict:
    from pih.evaluate import featurise, load_scenes, relative_increase, robustness_sweep, score, write_json
    from pih.predictor import Predictor
    from pih.realbench import SET_FILE, build_real_set, fine_tune, log_caches, pooled, run_lolo
    from pih.robustness import route_pull

    work = Path(cfg.work_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = _Log(out / "report.log")
    t_start = time.perf_counter()
    base_cfg = cfg.base_report_config()
    train_dir = ensure_data(cfg.train, work, cfg.workers, log)
    val_dir = ensure_data(cfg.val, work, cfg.workers, log)
    test_dir = ensure_data(cfg.test, work, cfg.workers, log)
    train_cache = ensure_cache(train_dir, work, cfg.workers, log)
    val_cache = ensure_cache(val_dir, work, cfg.workers, log)
    aug_cache = ensure_cache(train_dir, work, cfg.workers, log, cfg.augment_max_drop_rate, cfg.augment_drop_seed)
    pre = {
        v: ensure_trained(base_cfg, v, train_cache, val_cache, work, log, augment_cache=aug_cache) for v in cfg.variants
    }
    if cfg.refine_steps > 0:
        refine_cache = ensure_cache(
            train_dir,
            work,
            cfg.workers,
            log,
            cfg.refine_max_drop_rate,
            cfg.augment_drop_seed,
            tuple(cfg.refine_drop_modes),
        )
        for v in cfg.variants:
            t = time.perf_counter()
            ck = fine_tune(
                Path(pre[v]["checkpoint"]),
                [train_cache],
                [],
                work / "refine" / v,
                cfg.refine_recipe(),
                progress=progress,
                augment_caches=[refine_cache],
            )
            info = ck.parent / "run.json"
            wall = json.loads(info.read_text())["wall_s"] if info.is_file() else time.perf_counter() - t
            log(f"{v}: second pretraining phase ({cfg.refine_steps} steps, {'+'.join(cfg.refine_drop_modes)} holes)")
            pre[v] = {**pre[v], "checkpoint": str(ck), "refine_wall_s": wall, "refine_steps": cfg.refine_steps}

    real_dir = work / "real_set"
    if not (real_dir / SET_FILE).is_file():
        t = time.perf_counter()
        build_real_set(Path(cfg.data), real_dir, progress=progress)
        log(f"real set built in {time.perf_counter() - t:.0f} s -> {real_dir}")
    real_set = json.loads((real_dir / SET_FILE).read_text())
    lolo_work = work / "lolo"
    feature_cfg = Predictor.from_checkpoint(pre[cfg.lolo_variant]["checkpoint"]).feature_config
    caches = log_caches(real_dir, lolo_work / "caches", feature_cfg, progress=progress)
    bundle_recipe = cfg.recipe(cfg.bundle_recipe)
    # Future-blind map-drop caches of the real windows, only for a recipe that reads them.
    aug_caches = (
        log_caches(
            real_dir,
            lolo_work / "caches",
            feature_cfg,
            progress=progress,
            max_drop_rate=bundle_recipe.drop_rate(cfg.augment_max_drop_rate),
            drop_seed=cfg.augment_drop_seed,
            drop_modes=bundle_recipe.drop_modes,
        )
        if bundle_recipe.map_drop_augment > 0
        else None
    )

    def synthetic_mix(recipe) -> list[Path]:
        """Synthetic scenes a fine-tune mixes in: with map-drop augmentation, plain and dropped alike
        (holes of the recipe's drop modes)."""
        if recipe.map_drop_augment <= 0:
            return [train_cache]
        dropped = ensure_cache(
            train_dir,
            work,
            cfg.workers,
            log,
            recipe.drop_rate(cfg.augment_max_drop_rate),
            cfg.augment_drop_seed,
            recipe.drop_modes,
        )
        return [train_cache, dropped]

    # The bundle candidates first: the product needs them whether or not the study runs to its end.
    log(f"bundle candidates: every variant fine-tuned on all real logs with {cfg.bundle_recipe}")
    bundle: dict[str, dict[str, Any]] = {}
    for v in cfg.variants:
        t = time.perf_counter()
        ck = fine_tune(
            Path(pre[v]["checkpoint"]),
            list(caches.values()),
            synthetic_mix(bundle_recipe),
            work / "bundle" / v,
            bundle_recipe,
            progress=progress,
            augment_caches=[aug_caches[n] for n in caches] if aug_caches else None,
        )
        info = ck.parent / "run.json"
        wall = json.loads(info.read_text())["wall_s"] if info.is_file() else time.perf_counter() - t
        bundle[v] = {"checkpoint": str(ck), "wall_s": wall}

    log("synthetic test set and map-drop robustness")
    ss = load_scenes(test_dir, cfg.eval_limit or None, progress=progress)
    models = {}
    for v in cfg.variants:
        models[f"{v} (synthetic)"] = Predictor.from_checkpoint(pre[v]["checkpoint"])
        models[f"{v} (+real {cfg.bundle_recipe})"] = Predictor.from_checkpoint(bundle[v]["checkpoint"])
    for n, m in models.items():
        m.name = n
    feats = featurise(ss.scenes, next(iter(models.values())).feature_config)
    synthetic = {n: score(m, feats) for n, m in models.items()}
    for b in BASELINES:
        synthetic[b] = score(b, feats)
    sweeps = {
        mode: robustness_sweep(
            ss.scenes, list(models.values()), seed=cfg.drop_seed, progress=False, drop_mode=mode, workers=cfg.workers
        )
        for mode in ("near-future", "off-route")
    }
    rel = {mode: relative_increase(sw) for mode, sw in sweeps.items()}
    pull = {n: route_pull(ss.scenes[:500], m, seed=cfg.drop_seed) for n, m in models.items()}

    lolo: dict[str, list] = {}
    walls: dict[str, float] = {}
    for name in cfg.recipes:
        t = time.perf_counter()
        log(f"leave-one-log-out with recipe {name}")
        recipe = cfg.recipe(name)
        lolo[name] = run_lolo(
            real_dir,
            Path(pre[cfg.lolo_variant]["checkpoint"]),
            synthetic_mix(recipe),
            lolo_work,
            recipe,
            progress=progress,
            with_base=True,
            max_drop_rate=cfg.augment_max_drop_rate,
            drop_seed=cfg.augment_drop_seed,
        )
        walls[name] = time.perf_counter() - t
    first = cfg.recipes[0]
    folds = lolo[first]
    merged = []
    for i, f in enumerate(folds):
        metrics = dict(f.metrics)
        for name in cfg.recipes[1:]:
            metrics[name] = lolo[name][i].metrics[name]
        merged.append(dataclasses.replace(f, metrics=metrics))
    model_names = ["synthetic-only", *cfg.recipes, *BASELINES]
    pooled_all = {m: pooled(merged, m) for m in model_names}

    log("speed bins of K=1 minFDE")
    per_fold_models: dict[str, dict[str, Predictor | str]] = {}
    for f in merged:
        per_fold_models[f.log] = {
            "synthetic-only": Predictor.from_checkpoint(pre[cfg.lolo_variant]["checkpoint"]),
            **{r: Predictor.from_checkpoint(lolo_work / r / f.log / "model.pt") for r in cfg.recipes},
            "cv": "cv",
        }
    bins = _speed_bins(real_dir, merged, per_fold_models)

    raw = {
        "config": to_dict(cfg),
        "machine": machine_description(),
        "real_set": real_set,
        "lolo": {"folds": [asdict(f) for f in merged], "pooled": pooled_all, "wall_s": walls},
        "speed_bins": bins,
        "bundle": bundle,
        "synthetic": synthetic,
        "num_test_scenes": len(ss.scenes),
        "robustness": sweeps,
        "robustness_relative": rel,
        "route_pull": pull,
        "pretraining": {
            v: {
                k: r[k]
                for k in ("wall_s", "steps", "batch_size", "checkpoint", "refine_steps", "refine_wall_s")
                if k in r
            }
            for v, r in pre.items()
        },
        "wall_s": time.perf_counter() - t_start,
    }
    write_json(raw, out / "results.json")
    (out / "report.md").write_text(render_real_markdown(cfg, raw))
    log(f"wrote {out / 'report.md'}")
    return raw


def _row(name: str, m: dict) -> str:
    k6, k1 = m["K6"], m["K1"]
    return (
        f"| {name} | {k6['minADE']:.2f} | {k6['minFDE']:.2f} | {k6['MR']:.2f} | {k1['minADE']:.2f} | "
        f"{k1['minFDE']:.2f} | {k1['MR']:.2f} |"
    )


def render_real_markdown(cfg: RealReportConfig, raw: dict) -> str:
    from pih.realbench import FoldResult, lolo_table

    L = [
        f"# PiH on real traffic: leave-one-log-out ({cfg.name})",
        "",
        cfg.description,
        "",
        f"Machine: {raw['machine']}. Whole study: {raw['wall_s'] / 60:.0f} min. "
        f"Command: `pih report --config configs/report_{cfg.name}.toml --out reports/{cfg.name}`.",
        "",
        "## The real set",
        "",
        "Every real log under the data root, cut into 2 s + 3 s windows (stride 1 s; every vehicle that is tracked "
        "over the whole window and travels at least 5 m is the target of one window). One log is one fold.",
        "",
        "| log | source | city | windows | median target speed (m/s) |",
        "|---|---|---|---|---|",
    ]
    for e in raw["real_set"]["logs"]:
        sp = "–" if e["median_speed_mps"] is None else f"{e['median_speed_mps']:.1f}"
        L.append(f"| {e['name']} | {e['source']} | {e['city']} | {e['windows']} | {sp} |")
    p = raw["lolo"]["pooled"]
    cv, cvk = p["cv"], p["cv-k6"]
    L += [
        "",
        "## Pooled over held-out logs",
        "",
        f"Each fold fine-tunes the synthetic-pretrained `{cfg.lolo_variant}` model on the other logs' windows "
        f"({cfg.ft_steps} steps x {cfg.batch_size}, lr {cfg.ft_lr}, a {cfg.ft_synthetic_share:.0%} share of each batch "
        "from the synthetic training set) and scores the held-out log. `synthetic-only` is the pretrained model "
        "itself (it has seen no real data)"
        + (
            f"; its pretraining ended with {cfg.refine_steps} steps on synthetic scenes, a {cfg.map_drop_augment:.0%} "
            f"share of them holed by `{'+'.join(cfg.refine_drop_modes)}` drops at rates up to "
            f"{cfg.refine_max_drop_rate:.0%}"
            if cfg.refine_steps > 0
            else ""
        )
        + ". Recipes: "
        + "; ".join(
            f"`{r}` " + (", ".join(f"{k}={v}" for k, v in RECIPES[r].items()) or "as described") for r in cfg.recipes
        )
        + ".",
        "",
        "| model | K6 minADE | K6 minFDE | K6 MR | K1 minADE | K1 minFDE | K1 MR |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in p.items():
        L.append(_row(name, m))
    L += [
        "",
        "### What each step bought (pooled)",
        "",
        "| model | K1 minFDE / cv | K6 minFDE / cv-k6 | K6 MR |",
        "|---|---|---|---|",
    ]
    for name, m in p.items():
        if name in BASELINES:
            continue
        L.append(
            f"| {name} | {m['K1']['minFDE'] / cv['K1']['minFDE']:.2f} | "
            f"{m['K6']['minFDE'] / cvk['K6']['minFDE']:.2f} | {m['K6']['MR']:.2f} |"
        )
    b = raw["speed_bins"]
    L += [
        "",
        "### K=1 minFDE by target speed (pooled held-out windows)",
        "",
        "| model | "
        + " | ".join(f"{lo:g}–{hi:g} m/s ({n})" for lo, hi, n in zip(b["edges"][:-1], b["edges"][1:], b["count"]))
        + " |",
        "|---|" + "---|" * len(b["count"]),
    ]
    for name, vals in b["K1_minFDE"].items():
        L.append(f"| {name} | " + " | ".join("–" if v is None else f"{v:.2f}" for v in vals) + " |")
    folds = [FoldResult(**f) for f in raw["lolo"]["folds"]]
    L += [
        "",
        "## Per fold",
        "",
        lolo_table(folds, ["synthetic-only", *cfg.recipes, *BASELINES]),
        "",
        "## Synthetic test set and map-drop robustness",
        "",
        f"{raw['num_test_scenes']} held-out synthetic scenes (seed {cfg.test.seed}).",
        "",
        "| model | K6 minADE | K6 minFDE | K6 MR | K1 minADE | K1 minFDE | K1 MR |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in raw["synthetic"].items():
        L.append(_row(name, m))
    L += [
        "",
        "Relative increase of K6 minFDE at each drop rate. `near-future` is the evaluation protocol (lanes "
        "near the ground-truth future); `off-route` drops lanes along a road-following route the agent does not "
        "take. Training holes were placed blind to the future (pretraining: `random` mode"
        + (f", then `{'+'.join(cfg.refine_drop_modes)}` in its second phase" if cfg.refine_steps > 0 else "")
        + (
            f"; fine-tuning: `{'+'.join(cfg.recipe(cfg.bundle_recipe).drop_modes)}`"
            if cfg.recipe(cfg.bundle_recipe).map_drop_augment > 0
            else ""
        )
        + ").",
        "",
        "| model | mode | "
        + " | ".join(f"{float(r):.0%}" for r in next(iter(raw["robustness_relative"]["near-future"].values())))
        + " |",
        "|---|---|" + "---|" * 6,
    ]
    for mode, rel in raw["robustness_relative"].items():
        for name, by_rate in rel.items():
            L.append(f"| {name} | {mode} | " + " | ".join(f"{v:+.2f}x" for v in by_rate.values()) + " |")
    L += [
        "",
        "Off-route probe: probability mass of the final modes ending within 3 m of the dropped route, intact map "
        "vs dropped (10 %, first 500 test scenes that have such a route). A positive pull would mean the model "
        "steers toward holes.",
        "",
        "| model | scenes | intact | dropped | mean pull |",
        "|---|---|---|---|---|",
    ]
    for name, r in raw["route_pull"].items():
        L.append(
            f"| {name} | {r['num_scenes']} | {r['mass_near_route_intact']:.3f} | "
            f"{r['mass_near_route_dropped']:.3f} | {r['mean_pull']:+.3f} |"
        )
    L += ["", "## Cost", ""]
    for v, r in raw["pretraining"].items():
        L.append(f"- pretraining `{v}`: {r['steps']} steps x {r['batch_size']}, {r['wall_s'] / 60:.1f} min")
        if r.get("refine_steps"):
            L.append(
                f"- second pretraining phase `{v}`: {r['refine_steps']} steps x {r['batch_size']}, "
                f"{r['refine_wall_s'] / 60:.1f} min"
            )
    for name, w in raw["lolo"]["wall_s"].items():
        L.append(f"- leave-one-log-out `{name}` ({len(folds)} folds, scoring included): {w / 60:.1f} min")
    for v, r in raw["bundle"].items():
        L.append(f"- bundle candidate `{v}` fine-tuning: {r['wall_s'] / 60:.1f} min")
    return "\n".join(L) + "\n"
