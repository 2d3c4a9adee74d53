"""The real-data benchmark: logs found and grouped, windows of one log never straddle folds,
leave-one-log-out end to end on a tiny set, pooled metrics equal the window-weighted fold means."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from pih.realbench import (
    SET_FILE,
    FineTuneRecipe,
    discover_real_logs,
    lolo_table,
    pooled,
    read_real_set,
    run_lolo,
    windows_of,
)
from tests.conftest import ROOT

SHARED = ROOT.parent / "shared" / "data"
pytestmark = pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")


@pytest.mark.skipif(not (SHARED / "scenarionet").is_dir(), reason="shared real data not found")
def test_real_logs_are_grouped_by_log():
    logs = {l.name: l for l in discover_real_logs(SHARED)}
    # The 43 Boston clips were cut from scene-0103: one log with the whole scene.
    assert len(logs["nuscenes-scene-0103"].paths) == 44
    assert {"nuscenes-scene-0061", "nuscenes-scene-0553", "nuscenes-scene-0655", "nuscenes-scene-0757"} <= set(logs)
    assert sum(l.source == "av2-sensor" for l in logs.values()) == 2
    assert sum(n.startswith("waymo-") for n in logs) == 3
    assert sum(l.source == "av2-scenario" for l in logs.values()) == 1
    every = [p for l in logs.values() for p in l.paths]
    assert len(every) == len(set(every))  # no file in two folds


@pytest.mark.skipif(not (SHARED / "scenarionet").is_dir(), reason="shared real data not found")
def test_overlapping_clips_give_each_window_once():
    from pih.data.av2 import WindowConfig

    log = next(l for l in discover_real_logs(SHARED) if l.name == "nuscenes-scene-0103")
    clips = [p for p in log.paths if "mini_val" in p][:6]
    cfg = WindowConfig()
    single = [len(windows_of(dataclasses.replace(log, paths=(c,)), cfg)[0]) for c in clips]
    twice, _ = windows_of(dataclasses.replace(log, paths=(clips[0], clips[0])), cfg)
    assert len(twice) == single[0] > 0  # the same file twice: each window once
    together, skipped = windows_of(dataclasses.replace(log, paths=tuple(clips)), cfg)
    assert not skipped and 0 < len(together) < sum(single)  # clips of one log overlap in time


def _tiny_real_set(root: Path) -> Path:
    from pih.data import synth
    from pih.data.av2 import write_scenario

    real = root / "real"
    logs = []
    for k, name in enumerate(("log-a", "log-b", "log-c")):
        for i in range(4):
            s = synth.generate_scene(i, 10 + k, behaviour="lane_keep").replace(scenario_id=f"{name}_{i}")
            write_scenario(s, real / name)
        logs.append(
            {
                "name": name,
                "source": "test",
                "paths": [],
                "windows": 4,
                "skipped": [],
                "city": "x",
                "median_speed_mps": 0.0,
            }
        )
    (real / SET_FILE).write_text(json.dumps({"root": "", "logs": logs}))
    return real


def test_lolo_end_to_end_on_a_tiny_set(tmp_path):
    from pih.cache import build_cache
    from pih.checkpoint import TrainConfig, variant_config
    from pih.train import train

    real = _tiny_real_set(tmp_path)
    assert [e["name"] for e in read_real_set(real)["logs"]] == ["log-a", "log-b", "log-c"]
    syn = tmp_path / "syn_cache"
    build_cache(real / "log-a", syn, workers=1, progress=False)
    model = dataclasses.replace(variant_config("full"), num_free_move=3)
    base = train(
        TrainConfig(model=model, steps=2, batch_size=2, val_every=10**6),
        syn,
        tmp_path / "base",
        progress=False,
        threads=1,
    ).checkpoint
    recipe = FineTuneRecipe(name="ft", steps=2, batch_size=2, synthetic_share=0.5, mirror_prob=0.5, threads=1)
    folds = run_lolo(real, base, [syn], tmp_path / "work", recipe, progress=False)
    assert [f.log for f in folds] == ["log-a", "log-b", "log-c"]
    for f in folds:
        assert f.num_windows == 4 and set(f.metrics) == {"ft", "synthetic-only", "cv", "cv-k6"}
        # Each fold's run trained on the two other logs only.
        meta = json.loads((tmp_path / "work" / "caches" / f.log / "meta.json").read_text())
        assert all(sid.startswith(f.log) for sid in meta["scenario_ids"])
    p = pooled(folds, "cv")
    expect = np.mean([f.metrics["cv"]["K6"]["minFDE"] for f in folds])  # equal fold sizes
    assert p["num_scenes"] == 12 and p["K6"]["minFDE"] == pytest.approx(expect)
    table = lolo_table(folds, ["ft", "cv"])
    assert table.count("| log-b |") == 2 and "**pooled**" in table


def test_log_names_from_file_names_are_safe_folder_names(tmp_path):
    (tmp_path / "sd_odd name;rm -rf.pkl").write_bytes(b"")  # a name, never opened here
    names = [l.name for l in discover_real_logs(tmp_path)]
    assert names and all(n and "/" not in n and " " not in n and ";" not in n and ".." not in n for n in names)


def test_fine_tune_with_map_drop_reads_dropped_real_windows_and_reruns_on_a_new_base(tmp_path):
    from pih.cache import build_cache, load_cache
    from pih.checkpoint import TrainConfig, read_checkpoint, variant_config
    from pih.errors import PiHError
    from pih.realbench import fine_tune, log_caches
    from pih.train import train

    real = _tiny_real_set(tmp_path)
    syn = tmp_path / "syn_cache"
    build_cache(real / "log-a", syn, workers=1, progress=False)
    model = dataclasses.replace(variant_config("full"), num_free_move=3)
    cfg = TrainConfig(model=model, steps=2, batch_size=2, val_every=10**6)
    base = train(cfg, syn, tmp_path / "base", progress=False, threads=1).checkpoint
    plain = log_caches(real, tmp_path / "caches", model.features, progress=False)
    dropped = log_caches(real, tmp_path / "caches", model.features, progress=False, max_drop_rate=0.3, drop_seed=1)
    assert set(plain) == set(dropped) and all(plain[n] != dropped[n] for n in plain)
    a, b = load_cache(plain["log-a"]), load_cache(dropped["log-a"])
    assert a.scenario_ids == b.scenario_ids  # the same windows ...
    assert not np.array_equal(np.asarray(a.arrays["x_road_valid"]), np.asarray(b.arrays["x_road_valid"]))  # ... holed
    recipe = FineTuneRecipe(name="ft_drop", steps=2, batch_size=2, synthetic_share=0.5, map_drop_augment=0.5, threads=1)
    with pytest.raises(PiHError, match="one augmentation cache per training cache"):
        fine_tune(base, [plain["log-a"], plain["log-b"]], [syn], tmp_path / "ft", recipe, progress=False)
    ck = fine_tune(
        base,
        [plain["log-a"], plain["log-b"]],
        [syn],
        tmp_path / "ft",
        recipe,
        progress=False,
        augment_caches=[dropped["log-a"], dropped["log-b"]],
    )
    assert read_checkpoint(ck)["train_config"]["map_drop_augment"] == 0.5
    first = ck.stat().st_mtime_ns

    def plain_tune():
        """The same fine-tune (log-a only, no map drop) each time: reused or trained again."""
        return fine_tune(
            base,
            [plain["log-a"]],
            [syn],
            tmp_path / "ft",
            dataclasses.replace(recipe, map_drop_augment=0.0),
            progress=False,
        )

    assert plain_tune() == ck and ck.stat().st_mtime_ns != first  # another recipe: trained again
    second = ck.stat().st_mtime_ns
    plain_tune()
    assert ck.stat().st_mtime_ns == second  # same base and recipe: reused
    # The same base path retrained in place (other weights): the fine-tune is stale and runs again.
    train(dataclasses.replace(cfg, seed=5), syn, tmp_path / "base", progress=False, threads=1)
    plain_tune()
    assert ck.stat().st_mtime_ns != second
    # Route-mode holes get caches of their own, beside the random-mode ones.
    routed = log_caches(
        real,
        tmp_path / "caches",
        model.features,
        progress=False,
        max_drop_rate=0.3,
        drop_seed=1,
        drop_modes=("random", "route"),
    )
    assert all(routed[n] != dropped[n] for n in routed)
    assert json.loads((routed["log-a"] / "meta.json").read_text())["drop_mode"] == "random+route"
