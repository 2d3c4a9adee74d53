"""The viewer's scenes table: the pure table model (sort, filter, paging, background fill,
failed rows) and, server side, the Dataset / Scenes panels of a tab (the table fills in the
background, a row's button opens its scene, the results cache makes a second start instant)."""

from __future__ import annotations

import math
import threading
import time

import pytest

from tests.viewer.test_app import SCENES, app, checkpoints, index_of, scenes_dir, tab, wait_for  # noqa: F401
from viewer.app import ViewerApp
from viewer.headless import HeadlessClient
from viewer.scenes_table import ScenesTable, TableQuery, histogram, merge_rows, page_markdown, pooled, query, sort_rows

NAN = math.nan


def _row(
    i,
    fde,
    mr=0.0,
    top=0.5,
    cmp_fde=NAN,
    behaviour="lane_keep",
    city="a",
    typ="vehicle",
    state="done",
    error="",
    sid=None,
):
    r = merge_rows(
        {
            "scenario_id": sid or f"scene_{i:02d}",
            "city": city,
            "behaviour": behaviour,
            "target_type": typ,
            "minFDE_K6": fde,
            "MR_K6": mr,
            "top_score": top,
            "minADE_K6": fde / 2,
            "error": error,
        },
        {"minFDE_K6": cmp_fde} if not math.isnan(cmp_fde) else None,
    )
    r.update(index=i, name=f"dir/{r['scenario_id']}", state=state)
    return r


ROWS = [
    _row(0, 3.0, 1.0, 0.9, 1.0),
    _row(1, 8.0, 1.0, 0.2, 9.0, behaviour="left_turn", city="b"),
    _row(2, 0.5, 0.0, 0.7, 4.0, typ="cyclist"),
    _row(3, NAN, error="bad parquet", state="failed"),
    _row(4, 1.5, 0.0, 0.1, 1.4, behaviour="left_turn"),
    _row(5, NAN, state="pending"),
]


def ids(rows):
    return [r["index"] for r in rows]


def test_sort_by_any_column_with_missing_rows_last():
    assert ids(sort_rows(ROWS, "minFDE K6 (worst first)")) == [1, 0, 4, 2, 3, 5]
    assert ids(sort_rows(ROWS, "minFDE K6 (worst first)", reverse=True)) == [2, 4, 0, 1, 3, 5]
    assert ids(sort_rows(ROWS, "misses first (MR K6, then minFDE)")) == [1, 0, 4, 2, 3, 5]
    assert ids(sort_rows(ROWS, "lowest confidence (top score)")) == [4, 1, 2, 0, 3, 5]
    # compare − main minFDE, largest first: scene 2 (4.0 − 0.5), 1 (9 − 8), 4, 0.
    assert ids(sort_rows(ROWS, "regression: compare − main minFDE")) == [2, 1, 4, 0, 3, 5]
    assert ids(sort_rows(ROWS, "scenario id"))[:5] == [0, 1, 2, 3, 4]
    assert ids(sort_rows(ROWS, "agent type"))[0] == 2
    assert ids(sort_rows(ROWS, "minADE_K6")) == [1, 0, 4, 2, 3, 5]  # a plain column name works too


def test_filters_and_threshold():
    q = TableQuery()
    assert query(ROWS, q.with_(text="SCENE_04")).num_matching == 1
    assert ids(query(ROWS, q.with_(behaviour="left_turn")).rows) == [1, 4]
    assert ids(query(ROWS, q.with_(city="b")).rows) == [1]
    assert ids(query(ROWS, q.with_(agent_type="cyclist")).rows) == [2]
    assert ids(query(ROWS, q.with_(threshold_on="minFDE K6", threshold=2.0)).rows) == [1, 0]
    assert ids(query(ROWS, q.with_(threshold_on="regression (compare − main minFDE)", threshold=0.5)).rows) == [1, 2]
    assert query(ROWS, q.with_(text="nothing")).rows == []


def test_paging_clamps_and_ranks():
    q = TableQuery(page_size=4)
    p0 = query(ROWS, q)
    assert p0.num_pages == 2 and p0.num_matching == 6 and ids(p0.rows) == [1, 0, 4, 2] and p0.first_rank == 1
    p1 = query(ROWS, q.with_(page=1))
    assert ids(p1.rows) == [3, 5] and p1.first_rank == 5
    assert query(ROWS, q.with_(page=99)).page == 1 and query(ROWS, q.with_(page=-3)).page == 0
    md = page_markdown(p1, compare=True)
    assert "bad parquet" in md and "⚠" in md and md.count("\n") == 3


def test_pooled_and_histogram_ignore_failed_and_pending():
    p = pooled(ROWS)
    assert p["n"] == 4 and p["minFDE_K6"] == pytest.approx((3.0 + 8.0 + 0.5 + 1.5) / 4)
    assert pooled(ROWS, "cmp_")["minFDE_K6"] == pytest.approx((1.0 + 9.0 + 4.0 + 1.4) / 4)
    edges, (counts,) = histogram(ROWS, bins=4)
    assert counts.sum() == 4 and edges[0] == 0 and edges[-1] >= 8.0
    # A value that is not a number (a hand-edited cache, say) counts as missing, not as an error.
    odd = [dict(r) for r in ROWS]
    odd[0]["minADE_K6"], odd[1]["minADE_K6"] = "n/a", None
    assert pooled(odd)["minADE_K6"] == pytest.approx((0.25 + 0.75) / 2)
    odd[2]["minFDE_K6"] = "bad"  # its row drops out of the pool
    assert pooled(odd)["n"] == 3 and histogram(odd, bins=4)[1][0].sum() == 3


def test_background_fill_never_blocks_reading_and_lists_failures():
    gate = threading.Event()
    calls = []

    def scorer(indices):
        calls.append(list(indices))
        if 2 in indices:
            wait_for(lambda: progress)  # the listeners hear of the first chunk while the fill runs
            raise RuntimeError("reader exploded\nsecond line")
        gate.wait(10)
        return [{"scenario_id": f"s{i}", "minFDE_K6": float(i), "MR_K6": 0.0} for i in indices]

    progress = []
    saved = []
    t = ScenesTable(
        [(0, "a", ""), (1, "b", ""), (2, "c", ""), (3, "d", "unreadable: no map")], scorer, save=saved.append, chunk=2
    )
    t.listeners.append(lambda d, n: progress.append((d, n)))
    t.start()
    wait_for(lambda: calls)
    t0 = time.perf_counter()
    rows = t.rows()  # the scorer is blocked: reading answers at once
    assert time.perf_counter() - t0 < 0.5
    assert [r["state"] for r in rows] == ["pending", "pending", "pending", "failed"]
    assert rows[3]["error"] == "unreadable: no map" and not t.finished
    gate.set()
    assert t.wait(10)
    rows = {r["index"]: r for r in t.rows()}
    assert rows[0]["state"] == rows[1]["state"] == "done" and rows[1]["minFDE_K6"] == 1.0
    assert rows[2]["state"] == "failed" and rows[2]["error"] == "scoring failed: reader exploded"
    assert progress[0] == (3, 4) and progress[-1] == (4, 4)  # mid-fill news, then the end (after wait)
    assert len(saved) == 1 and len(saved[0]) == 3  # every entry it scored (not the failed-at-start one)
    # The failed rows sort last and show their error.
    assert ids(sort_rows(t.rows(), "minFDE K6 (worst first)"))[-2:] == [2, 3]


def test_a_cached_table_fills_without_scoring():
    def scorer(indices):
        raise AssertionError("scored although the cache had every row")

    t = ScenesTable(
        [(0, "a", ""), (1, "b", "")],
        scorer,
        load=lambda: [{"minFDE_K6": 2.0}, {"minFDE_K6": 1.0, "error": "no future"}],
    ).start()
    assert t.wait(5) and t.from_cache
    assert [r["state"] for r in t.rows()] == ["done", "failed"]


# ------------------------------------------------------------------------------ server side


def test_tab_shows_dataset_and_sorted_scenes_and_a_button_opens_one(app, tab):  # noqa: F811
    c, s = tab
    assert app.table is not None and app.table.wait(120)
    s.refresh_table(force=True)
    rows = app.table.rows()
    broken = [r for r in rows if r["name"].startswith("zz_")]
    assert broken and all(r["state"] == "failed" and r["error"] for r in broken)
    nofuture = next(r for r in rows if r["name"] == "nofuture_000")
    assert nofuture["state"] == "failed" and "future" in nofuture["error"]
    assert f"{len(rows)}/{len(rows)} scenes scored" in s.g_ds_md.content and "minFDE K6" in s.g_ds_md.content
    assert s.g_ds_plot is not None and len(s.g_ds_plot.data) == 3  # x, main, compare
    s.set_table_query(sort="minFDE K6 (worst first)")
    page = s.table_page
    scored = [r for r in page.rows if r["state"] == "done"]
    assert [r["minFDE_K6"] for r in scored] == sorted((r["minFDE_K6"] for r in scored), reverse=True)
    assert page.rows[-1]["state"] == "failed"  # failed rows are listed, at the end
    assert s.g_tbl_sort.value == "minFDE K6 (worst first)"
    worst = page.rows[0]
    assert s.g_tbl_open[0].visible and worst["scenario_id"] in s.g_tbl_open[0].label
    assert not s.g_tbl_open[len(page.rows)].visible if len(page.rows) < len(s.g_tbl_open) else True
    assert s.open_table_row(0)
    assert s.index == worst["index"] and s.base.scenario_id == worst["scenario_id"]
    # The viewer's own metrics of the opened scene equal the table's row.
    assert s.metrics["K6"]["minFDE"] == pytest.approx(worst["minFDE_K6"], rel=1e-4, abs=1e-4)
    assert "/pih/prediction/trajectories" in s.nodes
    # Filters from the GUI: the behaviour dropdown lists what the data holds.
    assert "left_turn" in s.g_tbl_behaviour.options
    s.g_tbl_behaviour.value = "left_turn"
    wait_for(lambda: s.table_query.behaviour == "left_turn")
    assert s.table_page.rows and all(r["behaviour"] == "left_turn" for r in s.table_page.rows)
    s.set_table_query(behaviour="all", text="113")
    assert [r["scenario_id"] for r in s.table_page.rows] == ["synth_113_000000"]
    s.set_table_query(text="", page_size=2, page=0)
    first = [r["index"] for r in s.table_page.rows]
    s.table_page_step(+1)
    assert s.table_page.page == 1 and [r["index"] for r in s.table_page.rows] != first
    assert "Page 2/" in s.g_tbl_info.content
    s.set_table_query(page_size=app.table_page_size, page=0)
    # Opening a failed row shows its error and keeps the scene.
    s.set_table_query(text="zz_broken")
    before = s.index
    assert not s.open_table_row(0) and s.index == before and "unreadable" in s.g_status.content


def _cached_app_kw(ckpts: dict, tmp_path) -> dict:
    """ViewerApp settings of the cache tests: both models, a results cache under ``tmp_path``."""
    return dict(
        checkpoint=ckpts["full"],
        compare_checkpoint=ckpts["road_only"],
        port=0,
        record_dir=tmp_path / "rec",
        session_recording=False,
        results_cache=tmp_path / "cache",
    )


def test_second_start_reads_the_results_cache(scenes_dir, checkpoints, tmp_path):  # noqa: F811
    cache = tmp_path / "cache"
    kw = _cached_app_kw(checkpoints, tmp_path)
    a = ViewerApp(scenes_dir, **kw).start()
    try:
        assert a.table.wait(120) and not a.table.from_cache
    finally:
        a.stop()
    assert len(list(cache.glob("*.parquet"))) == 2  # main and compare model
    b = ViewerApp(scenes_dir, **kw)
    b.table.scorer = lambda idx: (_ for _ in ()).throw(AssertionError("scored again"))
    b.start()
    try:
        assert b.table.wait(30) and b.table.from_cache
        rows_a = {r["index"]: r.get("minFDE_K6") for r in a.table.rows()}
        rows_b = {r["index"]: r.get("minFDE_K6") for r in b.table.rows()}
        assert rows_a.keys() == rows_b.keys()
        assert all((math.isnan(x) and math.isnan(rows_b[k])) or x == rows_b[k] for k, x in rows_a.items())
        c = HeadlessClient(b.url)
        s = b.wait_for_session(timeout=60)
        assert "from the results cache" in s.g_ds_md.content
        c.close()
    finally:
        b.stop()


def test_record_these_writes_the_filtered_scenes_in_the_background(app, tab):  # noqa: F811
    pytest.importorskip("rerun")
    from tests.test_record import Readback

    c, s = tab
    assert app.table is not None and app.table.wait(120)
    done = sorted((r for r in app.table.rows() if r["state"] == "done"), key=lambda r: -r["minFDE_K6"])
    assert len(done) > 3
    # The scenes whose minFDE is at least the third worst's: three of them (or a tie more).
    s.set_table_query(sort="minFDE K6 (worst first)", threshold_on="minFDE K6", threshold=done[2]["minFDE_K6"])
    wanted = s.table_page.rows
    assert 3 <= len(wanted) < len(done) and all(r["state"] == "done" for r in wanted)
    thread = s.record_filtered()
    assert thread is not None
    assert s.record_filtered() is None and "already" in s.g_tbl_record_md.content  # one at a time
    thread.join(120)
    assert not thread.is_alive() and not s.g_tbl_record.disabled
    assert s.g_tbl_record_md.content.startswith("Wrote") and f"({len(wanted)} scenes)" in s.g_tbl_record_md.content
    path = s.last_record
    assert path is not None and path.parent == app.record_dir and path.suffix == ".rrd"
    rb = Readback(path)
    roots = {k.split("/")[2] for k in rb.rows if k.startswith("/scenes/")}
    assert roots == {r["scenario_id"] for r in wanted}
    # The cap keeps the first rows in the table's order and says so.
    thread = s.record_filtered(max_scenes=1)
    assert thread is not None
    thread.join(120)
    assert f"the first 1 of {len(wanted)} that match" in s.g_tbl_record_md.content
    one = Readback(s.last_record)
    assert {k.split("/")[2] for k in one.rows if k.startswith("/scenes/")} == {wanted[0]["scenario_id"]}
    # Only failed rows match: nothing to record, no thread, no file.
    before = sorted(app.record_dir.iterdir())
    s.set_table_query(threshold=None, text="zz_broken")
    assert s.record_filtered() is None and "nothing to record" in s.g_tbl_record_md.content
    assert sorted(app.record_dir.iterdir()) == before
    s.set_table_query(text="")


def test_a_table_scored_by_pih_eval_opens_from_the_cache(checkpoints, tmp_path, monkeypatch):  # noqa: F811
    """`pih eval --per-scene` with both models fills the cache the viewer's table reads, whatever
    form the folder was named in (here a relative path from its parent)."""
    import shutil

    from pih.predictor import Predictor
    from pih.results import per_scene_results
    from tests.conftest import SAMPLE_SCENES
    from viewer.app import TABLE_SELECTOR

    root = tmp_path / "three"
    for name in SCENES[:3]:
        shutil.copytree(SAMPLE_SCENES / name, root / name)
    cache = tmp_path / "cache"
    monkeypatch.chdir(tmp_path)
    for variant in ("full", "road_only"):
        rows, hit = per_scene_results(
            "three", Predictor.from_checkpoint(checkpoints[variant]), sel=TABLE_SELECTOR, cache=cache
        )
        assert not hit and len(rows) == 3
    monkeypatch.chdir(SAMPLE_SCENES.parent)
    b = ViewerApp(root, **_cached_app_kw(checkpoints, tmp_path))
    b.table.scorer = lambda idx: (_ for _ in ()).throw(AssertionError("scored again"))
    b.start()
    try:
        assert b.table.wait(30) and b.table.from_cache
        assert all(r["state"] == "done" and r["minFDE_K6"] == r["minFDE_K6"] for r in b.table.rows())
    finally:
        b.stop()


def test_time_left_follows_the_rate_after_the_first_chunk():
    from viewer.scenes_table import eta_text

    gate = threading.Event()
    seen = []

    def scorer(indices):
        seen.append(indices[0])
        if indices[0] >= 4:  # the third chunk waits: the table is caught mid-fill
            gate.wait(10)
        return [{"scenario_id": f"s{i}", "minFDE_K6": 1.0} for i in indices]

    t = ScenesTable([(i, f"d/{i}", "") for i in range(10)], scorer, chunk=2).start()
    try:
        wait_for(lambda: len(seen) >= 3)
        assert t.done_count == 4
        t1, n1 = t._rate_from
        assert n1 == 2  # counted from the first chunk on
        # 2 rows in 1 s since then: 6 rows left take 3 s.
        assert t.eta_s(now=t1 + 1.0) == pytest.approx(3.0)
        assert t.eta_s(now=t1) is None  # no time has passed: no rate yet
    finally:
        gate.set()
    assert t.wait(10) and t.eta_s() is None  # finished: nothing left
    assert [eta_text(x) for x in (0.2, 42, 150, 5400 * 2)] == ["~1 s", "~42 s", "~2 min", "~3 h"]
