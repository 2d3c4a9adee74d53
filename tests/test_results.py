"""Per-scene results (`pih eval --per-scene`): one row per scene whose means are the pooled
metrics, failed scenes as rows with their error, and the on-disk cache (hit, invalidation)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pih import results
from pih.evaluate import evaluate
from pih.predictor import Predictor
from pih.results import COLUMNS, per_scene_results, read_rows, summary_from_rows, target_speed
from tests.conftest import SAMPLE_SCENES, read_quiet

PIH = [sys.executable, "-m", "pih.cli"]
FEW = ["synth_101_000000", "synth_102_000000", "synth_103_000000", "synth_113_000000"]


@pytest.fixture()
def few_scenes(tmp_path):
    root = tmp_path / "scenes"
    for name in FEW:
        shutil.copytree(SAMPLE_SCENES / name, root / name)
    return root


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from pih.checkpoint import bundled_checkpoint

    if bundled_checkpoint("full").is_file():
        return Predictor.from_checkpoint(None, "full")
    from tests.viewer.test_app import random_checkpoint

    return Predictor.from_checkpoint(random_checkpoint(tmp_path_factory.mktemp("ck") / "full.pt", "full"))


def test_pooled_metrics_are_the_means_of_the_rows(model, tmp_path):
    rows, hit = per_scene_results(SAMPLE_SCENES, model, cache=tmp_path)
    assert not hit and len(rows) == 16 and all(not r["error"] for r in rows)
    assert [c for c in rows[0]] == [c for c, _ in COLUMNS]
    pooled = evaluate(SAMPLE_SCENES, model, progress=False)
    # By hand: every pooled metric is the plain mean of its column.
    for block in ("K6", "K1"):
        for m in ("minADE", "minFDE", "MR", "brier_minFDE"):
            mean = sum(r[f"{m}_{block}"] for r in rows) / len(rows)
            assert mean == pytest.approx(pooled[block][m], rel=1e-9, abs=1e-9), (block, m)
    for s, (v, n) in pooled["lateral_DE"].items():
        vals = [r[f"lateral_DE_{s}"] for r in rows if not math.isnan(r[f"lateral_DE_{s}"])]
        assert len(vals) == n
        assert (v is None and n == 0) or np.mean(vals) == pytest.approx(v, rel=1e-9)
    assert summary_from_rows(rows)["K6"] == pytest.approx(pooled["K6"])
    r = rows[0]
    scene = read_quiet(SAMPLE_SCENES / FEW[0])
    assert r["scenario_id"] == scene.scenario_id and r["format"] == "av2" and r["behaviour"] == "lane_keep"
    assert r["target_type"] == scene.agents.object_type[scene.focal_index] and r["model"] == model.name
    assert 0 < r["top_score"] <= 1 and r["lanes_dropped"] == 0 and r["drop_rate"] == 0.0
    counted = [r[c] for c in results.LATERAL_COLUMNS if not math.isnan(r[c])]
    assert r["lateral_DE"] == pytest.approx(np.mean(counted))


def test_target_speed_over_the_last_half_second():
    s = read_quiet(SAMPLE_SCENES / FEW[0])
    i, t = s.focal_index, s.current_step
    by_hand = np.linalg.norm(s.agents.position_m[i, t] - s.agents.position_m[i, t - 5]) / 0.5
    assert target_speed(s) == pytest.approx(by_hand, rel=1e-3)


def test_drop_rate_counts_lanes_dropped(few_scenes, tmp_path):
    rows, _ = per_scene_results(few_scenes, "cv-k6", drop_rate=0.1, cache=tmp_path)
    assert all(r["drop_rate"] == 0.1 for r in rows) and sum(r["lanes_dropped"] for r in rows) > 0
    assert all(math.isnan(r["top_score"]) is False for r in rows)


def test_an_unreadable_scene_is_a_row_with_its_error(few_scenes, tmp_path):
    bad = few_scenes / "zz_bad"
    bad.mkdir()
    (bad / "scenario_zz.parquet").write_text("not parquet")
    (bad / "log_map_archive_zz.json").write_text("{}")
    rows, _ = per_scene_results(few_scenes, "cv", cache=False)
    assert len(rows) == 5 and rows[-1]["error"] and math.isnan(rows[-1]["minFDE_K6"])
    assert summary_from_rows(rows)["num_scenes"] == 4


def test_second_run_reads_the_cache_and_changes_invalidate_it(few_scenes, tmp_path, monkeypatch):
    from tests.viewer.test_app import random_checkpoint

    ck = random_checkpoint(tmp_path / "a.pt", "full")
    m = Predictor.from_checkpoint(ck)
    cache = tmp_path / "cache"
    first, hit = per_scene_results(few_scenes, m, cache=cache)
    assert not hit and len(list(cache.glob("*.parquet"))) == 1

    def boom(*a, **k):
        raise AssertionError("scored again although the cache holds the result")

    with monkeypatch.context() as mp:
        mp.setattr(results, "_score_paths", boom)
        again, hit = per_scene_results(few_scenes, Predictor.from_checkpoint(ck), cache=cache)
    assert hit and [r["minFDE_K6"] for r in again] == [r["minFDE_K6"] for r in first]
    # Other settings are another entry.
    with monkeypatch.context() as mp:
        mp.setattr(results, "_score_paths", boom)
        with pytest.raises(AssertionError):
            per_scene_results(few_scenes, m, seed=3, drop_rate=0.05, cache=cache)
    # A copy of the same file is the same model; a checkpoint with other bytes misses.
    shutil.copy(ck, tmp_path / "c.pt")
    assert results.model_fingerprint(Predictor.from_checkpoint(tmp_path / "c.pt")) == results.model_fingerprint(m)
    calls = []
    real = results._score_paths
    monkeypatch.setattr(results, "_score_paths", lambda *a, **k: calls.append(1) or real(*a, **k))
    other = _other_checkpoint(ck, tmp_path / "d.pt")
    _, hit = per_scene_results(few_scenes, Predictor.from_checkpoint(other), cache=cache)
    assert not hit and calls
    # A changed scene file misses.
    calls.clear()
    f = next((few_scenes / FEW[1]).glob("*.parquet"))
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    _, hit = per_scene_results(few_scenes, m, cache=cache)
    assert not hit and calls
    _, hit = per_scene_results(few_scenes, m, cache=cache)
    assert hit


def _other_checkpoint(src, dst):
    """``src`` with one weight nudged: other bytes, same kind."""
    import torch

    from pih.checkpoint import load_model, save_checkpoint

    model, cfg, _ = load_model(src)
    with torch.no_grad():
        next(iter(model.parameters())).add_(0.01)
    save_checkpoint(dst, model, cfg, 0, [])
    return dst


def test_cli_per_scene_file_and_one_line_errors(few_scenes, tmp_path):
    out = tmp_path / "rows.parquet"
    env = {**os.environ, "PIH_RESULTS_CACHE": str(tmp_path / "cache")}
    r = subprocess.run(
        PIH
        + [
            "eval",
            "--data",
            str(few_scenes),
            "--baseline",
            "cv-k6",
            "--per-scene",
            str(out),
            "--json",
            str(tmp_path / "m.json"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    rows = read_rows(out)
    import json

    pooled = json.loads((tmp_path / "m.json").read_text())
    assert len(rows) == 4 and pooled["num_scenes"] == 4
    assert np.mean([x["minFDE_K6"] for x in rows]) == pytest.approx(pooled["K6"]["minFDE"])
    for args in (
        ["--data", str(tmp_path / "missing"), "--per-scene", str(out)],
        ["--data", str(few_scenes), "--per-scene", str(tmp_path / "rows.csv")],
    ):
        r = subprocess.run(
            PIH + ["eval", "--baseline", "cv"] + args, capture_output=True, text=True, env=env, timeout=300
        )
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("pih: error: "), r.stderr


def _fill_one(row: dict, acc, k: int, top: float) -> None:
    """Sample ``k`` of ``acc`` into ``row`` the way rows were first filled (the reference)."""
    from pih.results import LATERAL_COLUMNS

    for prefix, block in (("k", "K6"), ("1", "K1")):
        row[f"minADE_{block}"] = float(acc.column(f"{prefix}_ade")[k])
        row[f"minFDE_{block}"] = float(acc.column(f"{prefix}_fde")[k])
        row[f"MR_{block}"] = float(acc.column(f"{prefix}_miss")[k])
        row[f"brier_minFDE_{block}"] = float(acc.column(f"{prefix}_brier")[k])
    de, counted = acc.column("lat_de")[k], acc.column("lat_counted")[k]
    for j, col in enumerate(LATERAL_COLUMNS):
        row[col] = float(de[j]) if counted[j] else float("nan")
    row["lateral_DE"] = float(de[counted].mean()) if counted.any() else float("nan")
    row["top_score"] = float(top)


def test_rows_filled_per_batch_equal_rows_filled_one_by_one():
    from pih.metrics import MetricAccumulator

    rng = np.random.default_rng(5)
    b, k, f = 40, 6, 30
    gt = np.cumsum(rng.normal(size=(b, f, 2)) + np.array([1.0, 0.0]) * rng.uniform(0, 3, size=(b, 1, 1)), 1)
    gt[:5] *= 0.01  # standing targets: no arc length is counted
    pred = gt[:, None] + rng.normal(size=(b, k, f, 2)) * rng.uniform(0.1, 3.0)
    scores = rng.dirichlet(np.ones(k), size=b)
    valid = rng.random((b, k)) < 0.8
    valid[:, 0] = True
    acc = MetricAccumulator(k=k)
    acc.add(pred, scores, valid, gt, np.ones((b, f), dtype=bool))
    top = np.where(valid, scores, -np.inf).max(-1)
    batch = [results.empty_row(f"p{i}", "") for i in range(b)]
    results._fill_rows(batch, acc, top)
    for i, row in enumerate(batch):
        ref = results.empty_row(f"p{i}", "")
        _fill_one(ref, acc, i, top[i])
        assert list(row) == list(ref)
        for c in ref:
            same = row[c] == ref[c] or (isinstance(ref[c], float) and math.isnan(ref[c]) and math.isnan(row[c]))
            assert same and type(row[c]) is type(ref[c]), (i, c, row[c], ref[c])
    assert any(math.isnan(r["lateral_DE"]) for r in batch) and not all(math.isnan(r["lateral_DE"]) for r in batch)


def test_forked_workers_score_the_same_rows_in_order(model, tmp_path):
    """Workers that read, featurise and run the network on their own batches give the rows of
    the in-process path, in the same order, with an unreadable scene in the middle as its row."""
    import torch

    root = tmp_path / "scenes"
    names = sorted(p.name for p in SAMPLE_SCENES.iterdir() if p.is_dir())
    for name in names:
        shutil.copytree(SAMPLE_SCENES / name, root / name)
    bad = root / f"{names[5]}_bad"  # sorts right after names[5]
    bad.mkdir()
    (bad / "scenario_bad.parquet").write_text("not parquet")
    (bad / "log_map_archive_bad.json").write_text("{}")
    from pih.data import find_scenes

    paths = [str(p) for p in find_scenes(root)]
    assert len(paths) == len(names) + 1

    class Bar:
        n = 0

        def update(self, k):
            self.n += k

    def run(workers):
        bar, seen = Bar(), []
        rows = results._score_paths(
            paths, model, 0.0, 0, results.SelectorSettings(), workers, bar, lambda d, n: seen.append((d, n)), 4
        )
        return rows, bar.n, seen

    threads = torch.get_num_threads()
    forked, n_bar, progress = run(2)
    assert torch.get_num_threads() == threads  # restored after the workers
    here, _, _ = run(0)
    assert [r["path"] for r in forked] == paths and n_bar == len(paths)
    assert progress[-1] == (len(paths), len(paths)) and len(progress) == 5  # one report per batch of 4
    assert forked[6]["error"] and not any(r["error"] for i, r in enumerate(forked) if i != 6)
    for a, b in zip(forked, here):
        assert a.keys() == b.keys() and a["model"] == model.name
        for c in results.METRIC_COLUMNS + ("top_score", "lateral_DE"):
            assert a[c] == pytest.approx(b[c], rel=1e-5, abs=1e-6, nan_ok=True), c


def test_a_worker_that_dies_is_a_one_line_error_not_a_hang(model, monkeypatch, tmp_path):
    """A worker killed mid-run (a native crash, the OOM killer) ends the run with an error."""
    real = results.read_and_prepare

    def dies_on_one_scene(path, *a, **k):
        if path.endswith(FEW[0]):
            os._exit(3)  # in the forked worker only: the parent never reads this path itself
        return real(path, *a, **k)

    root = tmp_path / "scenes"
    names = sorted(p.name for p in SAMPLE_SCENES.iterdir() if p.is_dir())
    for name in names:
        shutil.copytree(SAMPLE_SCENES / name, root / name)
    monkeypatch.setattr(results, "read_and_prepare", dies_on_one_scene)
    with pytest.raises(results.PiHError, match="worker process died"):
        results._score_paths(
            [str(root / n) for n in names], model, 0.0, 0, results.SelectorSettings(), 2, _NullBar(), None, 4
        )


class _NullBar:
    def update(self, k):
        pass


def test_forked_workers_leave_what_they_inherit_out_of_garbage_collection(monkeypatch):
    import gc

    monkeypatch.setattr(
        results, "_score_batch_of_paths", lambda job, paths: [{"frozen": gc.get_freeze_count()}] * len(paths)
    )

    class Bar:
        def update(self, k):
            pass

    before = gc.get_freeze_count()
    rows = results._score_paths(
        [f"p{i}" for i in range(12)], "cv", 0.0, 0, results.SelectorSettings(), 2, Bar(), None, 4
    )
    assert len(rows) == 12 and all(r["frozen"] > 10_000 for r in rows)  # the modules, torch, numpy...
    assert gc.get_freeze_count() == before  # this process is left as it was
