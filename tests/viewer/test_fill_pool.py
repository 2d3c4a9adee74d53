"""The scenes table filled by worker processes (viewer.fill_pool): the same rows as the fill in
the viewer's process, failed reads and refused symlinks listed with their errors, a broken pool
falling back to the viewer's process, and the rule that picks how many workers run."""

from __future__ import annotations

import math
import os
import shutil
import signal
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest

from tests.viewer.test_app import checkpoints, scenes_dir  # noqa: F401 - fixtures
from viewer import app as app_module
from viewer.app import TABLE_POOL_MAX_WORKERS, TABLE_POOL_MIN_SCENES, TABLE_SELECTOR, ViewerApp
from viewer.fill_pool import TableFillPool

METRIC_KEYS = ("minFDE_K6", "minADE_K6", "MR_K6", "minFDE_K1", "top_score", "cmp_minFDE_K6", "target_speed_mps")


def _app(root, ckpts, tmp_path, workers):
    return ViewerApp(
        root,
        checkpoint=ckpts["full"],
        compare_checkpoint=ckpts["road_only"],
        port=0,
        record_dir=tmp_path / "rec",
        session_recording=False,
        results_cache=False,
        table_workers=workers,
    )


def _fill(a: ViewerApp) -> dict[str, dict]:
    """Fill ``a``'s table without starting the server; rows by entry name."""
    a.table.start()
    try:
        assert a.table.wait(180), "the table did not fill"
    finally:
        a.table.stop()
        a._close_table_pool()
    return {r["name"]: r for r in a.table.rows()}


def _same(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float):
        return (math.isnan(x) and math.isnan(y)) or math.isclose(x, y, rel_tol=1e-5, abs_tol=1e-6)
    return x == y


@pytest.fixture
def linked_root(scenes_dir, tmp_path):  # noqa: F811
    """The test scenes plus a folder whose scenario file is a symlink out of the root."""
    root = tmp_path / "scenes"
    shutil.copytree(scenes_dir, root, symlinks=True)
    outside = tmp_path / "outside.parquet"
    shutil.copy(next((root / "synth_101_000000").glob("scenario_*.parquet")), outside)
    linked = root / "zz_linked"
    linked.mkdir()
    os.symlink(outside, linked / "scenario_zz_linked.parquet")
    shutil.copy(next((root / "synth_101_000000").glob("log_map_archive_*.json")), linked / "log_map_archive_zz.json")
    return root


def test_workers_fill_the_same_rows_and_list_failures(linked_root, checkpoints, tmp_path):  # noqa: F811
    here = _fill(_app(linked_root, checkpoints, tmp_path, 0))
    pooled_app = _app(linked_root, checkpoints, tmp_path, 2)
    assert pooled_app.table_workers_used == 2
    pooled = _fill(pooled_app)
    assert pooled.keys() == here.keys()
    scored = [n for n, r in pooled.items() if r["state"] == "done"]
    assert len(scored) == 4  # the four sample scenes (the one without a future has no metrics)
    for name, r in here.items():
        p = pooled[name]
        assert p["state"] == r["state"], name
        assert p["error"] == r["error"], name
        for k in METRIC_KEYS + ("scenario_id", "behaviour", "city", "target_type"):
            assert _same(p.get(k), r.get(k)), (name, k, p.get(k), r.get(k))
    # The unreadable parquet fails in a worker; the symlink out of the root is refused before.
    assert pooled["zz_broken_parquet"]["state"] == "failed" and pooled["zz_broken_parquet"]["error"]
    assert "symlink" in pooled["zz_linked"]["error"]
    # ... and the catalog marks both, as a read in the viewer's process does.
    entries = {e.name: e for e in pooled_app.catalog.entries}
    assert entries["zz_broken_parquet"].error and "symlink" in (entries["zz_linked"].error or "")
    assert pooled_app.table_workers_note == ""


def test_a_broken_pool_falls_back_to_this_process(scenes_dir, checkpoints, tmp_path, monkeypatch):  # noqa: F811
    class Broken:
        workers = 2

        def __init__(self, *a, **k) -> None:
            pass

        def score(self, items):
            raise BrokenProcessPool("a worker died")

        def close(self) -> None:
            pass

    monkeypatch.setattr(app_module, "TableFillPool", Broken)
    a = _app(scenes_dir, checkpoints, tmp_path, 2)
    rows = _fill(a)
    assert sum(r["state"] == "done" for r in rows.values()) == 4  # the four sample scenes
    assert "table workers stopped" in a.table_workers_note and "a worker died" in a.table_workers_note


def test_a_killed_worker_breaks_the_pool_with_an_error(checkpoints, scenes_dir):  # noqa: F811
    files = [("main", str(checkpoints["full"]))]
    pool = TableFillPool(files, scenes_dir, 1, TABLE_SELECTOR)
    try:
        path = str(scenes_dir / "synth_101_000000")
        rows, errors = pool.score([(path, "synth_101_000000", "")])
        assert len(rows["main"]) == 1 and errors == [""] and not rows["main"][0].get("error")
        for pid in pool.pids():
            os.kill(pid, signal.SIGKILL)
        with pytest.raises(BrokenProcessPool):
            pool.score([(path, "synth_101_000000", "")])
    finally:
        pool.close()
    pool.close()  # closing twice, after a break, is fine
    from multiprocessing import forkserver

    assert forkserver._forkserver._forkserver_pid is None  # its memory went back too


def test_how_many_workers(scenes_dir, checkpoints, tmp_path, monkeypatch):  # noqa: F811
    a = _app(scenes_dir, checkpoints, tmp_path, None)
    assert a.table_workers_used == 0  # a few scenes: in this process
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert a._table_workers_for(TABLE_POOL_MIN_SCENES - 1) == 0
    assert a._table_workers_for(TABLE_POOL_MIN_SCENES) == 2
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    assert a._table_workers_for(TABLE_POOL_MIN_SCENES) == TABLE_POOL_MAX_WORKERS  # not 64 copies of torch
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert a._table_workers_for(10 * TABLE_POOL_MIN_SCENES) == 0  # one core: nothing to gain
    a.table_workers = 3
    assert a._table_workers_for(1) == 3
    a.table_workers = 0
    assert a._table_workers_for(10 * TABLE_POOL_MIN_SCENES) == 0
    with pytest.raises(ValueError):
        TableFillPool([], scenes_dir, 0, TABLE_SELECTOR)


def test_a_script_without_a_main_guard_runs_once(checkpoints, scenes_dir, tmp_path):  # noqa: F811
    """multiprocessing runs the parent's __main__ again in each worker unless told otherwise: a
    user's script that opens the viewer without an ``if __name__ == "__main__"`` guard must not
    run again (and open a second viewer) in the table's workers."""
    import subprocess
    import sys

    marks = tmp_path / "marks.txt"
    script = tmp_path / "no_guard.py"
    script.write_text(
        "import os\n"
        f"open({str(marks)!r}, 'a').write(f'{{os.getpid()}}\\n')\n"
        "from viewer.app import TABLE_SELECTOR\n"
        "from pathlib import Path\n"
        "from viewer.fill_pool import TableFillPool\n"
        f"files = [('main', {str(checkpoints['full'])!r})]\n"
        f"pool = TableFillPool(files, Path({str(scenes_dir)!r}), 2, TABLE_SELECTOR)\n"
        f"rows, errors = pool.score([({str(scenes_dir / 'synth_101_000000')!r}, 'synth_101_000000', '')] * 3)\n"
        "pool.close()\n"
        "print(len(rows['main']), errors, bool(rows['main'][0].get('error')))\n"
    )
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=repo, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("\n")[0] == "3 ['', '', ''] False"
    assert len(marks.read_text().split()) == 1  # the script's top level ran in its own process only


def test_rows_from_the_workers_fill_the_results_cache(scenes_dir, checkpoints, tmp_path):  # noqa: F811
    from tests.viewer.test_scenes_table import _cached_app_kw

    kw = {**_cached_app_kw(checkpoints, tmp_path), "table_workers": 2}
    first = ViewerApp(scenes_dir, **kw)
    rows = _fill(first)
    assert not first.table.from_cache and len(list((tmp_path / "cache").glob("*.parquet"))) == 2
    second = ViewerApp(scenes_dir, **kw)
    second.table.scorer = lambda idx: pytest.fail("scored again")
    again = _fill(second)
    assert second.table.from_cache
    for name, r in rows.items():
        assert all(_same(again[name].get(k), r.get(k)) for k in METRIC_KEYS + ("error", "state")), name
