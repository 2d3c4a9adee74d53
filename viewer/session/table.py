"""The Dataset and Scenes folders of one tab: pooled metrics, the minFDE histogram and the
paged, sortable, filterable table of every scene, drawn from the app's shared ScenesTable
(TableMixin). Each tab has its own query and page. "Record these" writes a Rerun recording of
the scenes its filters match, in a background thread.
"""

from __future__ import annotations

import threading
import time
from datetime import datetime
from functools import partial
from pathlib import Path

import numpy as np

from pih.errors import PiHError
from pih.paths import inside
from viewer.catalog import one_line
from viewer.mdsafe import md_code, md_text
from viewer.scenes_table import (
    ALL,
    SORTS,
    THRESHOLDS,
    eta_text,
    histogram,
    page_markdown,
    pooled,
    step_series,
    summary_markdown,
)
from viewer.session.common import TABLE_REFRESH_S, SessionState, has_full_future

#: "Record these" records at most this many of the matching scenes (in the table's order): a
#: recording of every scene of a 25,000-scene folder would take an hour and gigabytes.
RECORD_THESE_MAX = 500


class TableMixin(SessionState):
    """The scenes-table panel: its widgets, its query and its redraw on the fill's progress."""

    def _build_table_gui(self, gui) -> None:
        """The dataset summary (pooled metrics, minFDE histogram) and the paged scenes table."""
        q = self.table_query
        with gui.add_folder("Dataset", order=0.7):
            self.g_ds_progress = gui.add_progress_bar(0.0, animated=True)
            self.g_ds_md = gui.add_markdown("Scoring every scene in the background…")
            self.g_ds_plot_folder = gui.add_folder("minFDE histogram (K=6)")
            self.g_ds_plot = None
        with gui.add_folder("Scenes", order=0.8):
            self.g_tbl_sort = gui.add_dropdown("Sort by", tuple(SORTS), initial_value=q.sort)
            self.g_tbl_reverse = gui.add_checkbox("Reverse order", False)
            self.g_tbl_text = gui.add_text("Find id", "", hint="Part of a scenario id or folder name.")
            self.g_tbl_behaviour = gui.add_dropdown("Behaviour", (ALL,), initial_value=ALL)
            self.g_tbl_city = gui.add_dropdown("City", (ALL,), initial_value=ALL)
            self.g_tbl_type = gui.add_dropdown("Agent type", (ALL,), initial_value=ALL)
            self.g_tbl_thr_on = gui.add_dropdown("Threshold on", tuple(THRESHOLDS), initial_value=q.threshold_on)
            self.g_tbl_thr = gui.add_number("At least (0 = off)", 0.0, min=0.0, step=0.5)
            self.g_tbl_record = gui.add_button(
                "Record these (.rrd)",
                hint=f"A Rerun recording of the scenes the filters match, in this order (at most {RECORD_THESE_MAX}).",
            )
            self.g_tbl_record.on_click(lambda e: self.record_filtered())
            self.g_tbl_record_md = gui.add_markdown("")
            self.g_tbl_pages = gui.add_button_group("Page", ["◀ Prev page", "Next page ▶"])
            self.g_tbl_info = gui.add_markdown("")
            self.g_tbl_md = gui.add_markdown("")
            self.g_tbl_open = []
            for k in range(self.table_query.page_size):
                b = gui.add_button(f"open #{k + 1}", visible=False)
                b.on_click(lambda e, k=k: self.open_table_row(k))
                self.g_tbl_open.append(b)
        for h in (
            self.g_tbl_sort,
            self.g_tbl_reverse,
            self.g_tbl_text,
            self.g_tbl_behaviour,
            self.g_tbl_city,
            self.g_tbl_type,
            self.g_tbl_thr_on,
            self.g_tbl_thr,
        ):
            h.on_update(lambda e: self._on_table_controls())
        self.g_tbl_pages.on_click(
            lambda e: self.table_page_step(-1 if str(self.g_tbl_pages.value).startswith("◀") else 1)
        )

    def _on_table_controls(self) -> None:
        if self._suspend:
            return
        try:
            thr = float(self.g_tbl_thr.value)
        except (TypeError, ValueError):
            thr = 0.0
        self.set_table_query(
            sort=str(self.g_tbl_sort.value),
            reverse=bool(self.g_tbl_reverse.value),
            text=str(self.g_tbl_text.value),
            behaviour=str(self.g_tbl_behaviour.value),
            city=str(self.g_tbl_city.value),
            agent_type=str(self.g_tbl_type.value),
            threshold_on=str(self.g_tbl_thr_on.value),
            threshold=thr if thr > 0 else None,
            page=0,
        )

    def set_table_query(self, **changes) -> None:
        """Change this tab's sort / filters / page (keys of TableQuery) and redraw the table; the
        GUI controls follow (tests call this directly)."""
        if "sort" in changes and changes["sort"] not in SORTS:
            self._refuse(f"unknown sort {changes['sort']!r}")
            return
        with self._table_lock:
            self.table_query = self.table_query.with_(**changes)
            q = self.table_query
        with self._suspended():
            for h, v in (
                (self.g_tbl_sort, q.sort),
                (self.g_tbl_reverse, q.reverse),
                (self.g_tbl_text, q.text),
                (self.g_tbl_thr_on, q.threshold_on),
                (self.g_tbl_thr, q.threshold or 0.0),
            ):
                if h.value != v:
                    h.value = v
            for h, v in (
                (self.g_tbl_behaviour, q.behaviour),
                (self.g_tbl_city, q.city),
                (self.g_tbl_type, q.agent_type),
            ):
                if v not in h.options:
                    h.options = tuple(h.options) + (v,)
                if h.value != v:
                    h.value = v
        self.refresh_table(force=True)

    def table_page_step(self, direction: int) -> None:
        with self._table_lock:
            page = self.table_page.page if self.table_page is not None else self.table_query.page
        self.set_table_query(page=max(0, page + int(direction)))

    def open_table_row(self, k: int, t0: float | None = None) -> bool:
        """Open the scene of row ``k`` of the page shown (the row's button)."""
        t0 = time.perf_counter() if t0 is None else t0
        with self._table_lock:
            page = self.table_page
        if page is None or not 0 <= k < len(page.rows):
            return False
        row = page.rows[k]
        return self.select(int(row["index"]), t0=t0, reason=f"open #{page.first_rank + k} from the table")

    def record_filtered(self, max_scenes: int = RECORD_THESE_MAX) -> threading.Thread | None:
        """Start a Rerun recording of the scenes this tab's filters match (as ``pih record`` lays
        it out, the main model at the table's selector sizes), in the table's order, skipping rows
        that failed, at most ``max_scenes``. Runs in a thread; the panel shows its progress and
        then the path. Returns the thread, or None when there is nothing to record."""
        table = self.app.table
        if table is None:
            return None
        from viewer.scenes_table import query

        with self._table_lock:
            running = self._record_these is not None and self._record_these.is_alive()
            q = self.table_query
        if running:
            self.g_tbl_record_md.content = "⚠ a recording of the filtered scenes is already being written."
            return None
        hits = query(table.rows(), q.with_(page=0, page_size=max(1, table.total))).rows
        rows = [r for r in hits if r["state"] != "failed"]
        if not rows:
            self.g_tbl_record_md.content = "⚠ no readable scene matches the filters: nothing to record."
            return None
        chosen = rows[: max(1, int(max_scenes))]
        note = f", the first {len(chosen)} of {len(rows)} that match" if len(rows) > len(chosen) else ""
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")[:-3]
        rec_dir = self.app.record_dir
        path = inside(rec_dir, rec_dir / f"scenes_{stamp}.rrd")
        thread = threading.Thread(
            target=self._record_filtered_run, args=(chosen, path, note), name="pih-record-these", daemon=True
        )
        with self._table_lock:
            self._record_these = thread
        self.g_tbl_record.disabled = True
        self.g_tbl_record_md.content = f"Recording 0/{len(chosen)} scenes{note}…"
        thread.start()
        return thread

    def _read_for_recording(self, index: int):
        """The scene of catalog entry ``index``, refused (skipped) without a full future."""
        scene = self.app.catalog.scene(index)
        if not has_full_future(scene, self.app.future_steps):
            raise PiHError(f"{scene.scenario_id}: no full ground-truth future to score")
        return scene

    def _record_filtered_run(self, rows: list[dict], path: Path, note: str) -> None:
        from pih.record import write_recording

        n = len(rows)
        shown = [0.0]

        def progress(done: int) -> None:
            now = time.monotonic()
            if done < n and now - shown[0] < TABLE_REFRESH_S:
                return
            shown[0] = now
            self.g_tbl_record_md.content = f"Recording {done}/{n} scenes{note}…"

        sources = [(str(r["name"]), partial(self._read_for_recording, int(r["index"]))) for r in rows]
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            res = write_recording(
                sources,
                path,
                self.app.predictor,
                self.app.model_desc,
                on_scene=progress,
                should_stop=lambda: self.closed,
                lock=self.app.model_lock,
            )
        except Exception as e:  # noqa: BLE001 - a failed recording must not take the tab down
            if not self.closed:
                self.g_tbl_record_md.content = f"⚠ recording failed: {md_text(one_line(e))}"
            return
        finally:
            self.g_tbl_record.disabled = False
        skipped = f"; {len(res.skipped)} skipped (unreadable)" if res.skipped else ""
        self.last_record = res.path
        self.g_tbl_record_md.content = (
            f"Wrote {md_code(res.path.resolve())} ({res.recorded} scenes{note}{skipped}); open it with `rerun`."
        )
        try:
            self.client.add_notification("Recording written", str(res.path.resolve()), auto_close_seconds=8.0)
        except Exception:  # noqa: BLE001
            pass

    def _on_table_progress(self, done: int, total: int) -> None:
        if self.closed:
            return
        self.refresh_table(force=done >= total)

    def refresh_table(self, force: bool = False) -> None:
        """Redraw the dataset summary and this tab's page from the shared table (cheap: a sort of
        the rows in memory). While the fill runs, at most every TABLE_REFRESH_S."""
        table = self.app.table
        if table is None or self.closed:
            return
        now = time.monotonic()
        with self._table_lock:
            if not force and now - self._table_shown_at < self._table_gap_s:
                return
            self._table_shown_at = now
            q = self.table_query
        from viewer.scenes_table import options, query

        rows = table.rows()
        done, total = sum(r["state"] != "pending" for r in rows), len(rows)
        page = query(rows, q)
        cmp = self.app.compare_predictor
        failed = sum(r["state"] == "failed" for r in rows)
        head = (
            f"**{done}/{total} scenes scored**"
            + (" (from the results cache)" if table.from_cache else "")
            + (f" · {failed} failed" if failed else "")
            + (f" · ⚠ {md_text(table.error)}" if table.error else "")
            + (f" · ⚠ {md_text(self.app.table_workers_note)}" if self.app.table_workers_note else "")
            + (
                f" · {self.app.table_pool_workers} worker processes"
                if self.app.table_pool_workers and not table.finished
                else ""
            )
            + (f" · {eta_text(eta)} left" if (eta := table.eta_s()) is not None else "")
        )
        summary = summary_markdown(
            pooled(rows), pooled(rows, "cmp_") if cmp else None, self.app.predictor.name, cmp.name if cmp else None
        )
        info = (
            f"Page {page.page + 1}/{page.num_pages} · {page.num_matching} of {total} scenes match · "
            "a button opens its scene"
        )
        with self.client.atomic():
            self.g_ds_progress.value = 100.0 * done / max(total, 1)
            self.g_ds_progress.animated = not table.finished
            self.g_ds_md.content = head + "\n\n" + summary
            with self._suspended():
                for h, key in (
                    (self.g_tbl_behaviour, "behaviour"),
                    (self.g_tbl_city, "city"),
                    (self.g_tbl_type, "target_type"),
                ):
                    opts = tuple(options(rows, key))
                    if h.value not in opts:
                        opts += (str(h.value),)
                    if tuple(h.options) != opts:
                        h.options = opts
            self.g_tbl_info.content = info
            self.g_tbl_md.content = page_markdown(page, compare=cmp is not None)
            for k, b in enumerate(self.g_tbl_open):
                if k < len(page.rows):
                    r = page.rows[k]
                    sid = str(r.get("scenario_id") or r.get("name"))
                    if r["state"] == "pending":
                        tail = "…"
                    elif r.get("error"):
                        tail = "⚠ failed"
                    else:
                        tail = f"minFDE {r['minFDE_K6']:.2f} m"
                    b.label = f"#{page.first_rank + k} {sid} · {tail}"
                    b.visible = True
                else:
                    b.visible = False
        with self._table_lock:
            self.table_page = page
        # Decide and draw under one lock: a concurrent refresh must not see the histogram as drawn
        # while another thread is still drawing it.
        with self._hist_lock:
            if done != self._table_hist_done and (table.finished or done - self._table_hist_done >= 16):
                self._draw_histogram(rows)
                self._table_hist_done = done
        self.client.flush()
        # A large table costs ~0.1 s a redraw (25,000 rows): while it fills, redraw at most a
        # quarter of the time, so the tab's clicks keep the interpreter.
        self._table_gap_s = max(TABLE_REFRESH_S, 4.0 * (time.monotonic() - now))

    def _draw_histogram(self, rows: list[dict]) -> None:
        cmp = self.app.compare_predictor
        prefixes = ("", "cmp_") if cmp else ("",)
        edges, counts = histogram(rows, "minFDE_K6", prefixes=prefixes)
        if sum(int(c.sum()) for c in counts) == 0:
            return
        data: list[np.ndarray] = []
        series: list[dict] = [{"label": "minFDE m"}]
        for _p, c, name, color in zip(
            prefixes, counts, (self.app.predictor.name, cmp.name if cmp else ""), ("#16a048", "#ff820e")
        ):
            x, y = step_series(edges, c)
            if not data:
                data.append(x)
            data.append(y)
            series.append({"label": f"{name} scenes", "stroke": color, "width": 2})
        with self._table_lock:
            if self.g_ds_plot is not None:
                self.g_ds_plot.data = tuple(np.asarray(d, np.float64) for d in data)
                return
            with self.g_ds_plot_folder:
                self.g_ds_plot = self.client.gui.add_uplot(
                    tuple(np.asarray(d, np.float64) for d in data),
                    tuple(series),
                    title="scenes per minFDE bin (K=6)",
                    aspect=1.6,
                    scales={"x": {"time": False}},
                    axes=({"label": "minFDE m"}, {"label": "scenes"}),
                )
