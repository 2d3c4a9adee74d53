"""The viewer's scenes table without viser: one row per scene with its metrics for the loaded
model (and the compare model), filled by a background thread; sort, filter and paging are pure
functions of a :class:`TableQuery`, so each browser tab keeps its own view of the shared table.

Rows are dicts: ``index`` (the catalog entry), ``name``, ``state`` ("pending", "done" or
"failed"), ``error``, the scene columns of :mod:`pih.results` (scenario_id, city, behaviour,
target_type, target_speed_mps), the main model's metric columns (``minFDE_K6`` ...) and the
compare model's with a ``cmp_`` prefix, and ``d_minFDE`` = compare minFDE − main minFDE (large:
the compare model is much worse on that scene).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from viewer.mdsafe import md_code, md_text

#: Metric columns taken from a pih.results row (main model; the compare model's get ``cmp_``).
METRICS = (
    "minADE_K6",
    "minFDE_K6",
    "MR_K6",
    "brier_minFDE_K6",
    "minADE_K1",
    "minFDE_K1",
    "MR_K1",
    "lateral_DE",
    "top_score",
    "lanes_dropped",
)
SCENE_COLUMNS = ("scenario_id", "city", "behaviour", "target_type", "target_speed_mps")

#: Sort choices: label -> (column, descending by default). NaN / pending / failed rows go last.
SORTS: dict[str, tuple[str, bool]] = {
    "minFDE K6 (worst first)": ("minFDE_K6", True),
    "misses first (MR K6, then minFDE)": ("MR_K6", True),
    "lowest confidence (top score)": ("top_score", False),
    "regression: compare − main minFDE": ("d_minFDE", True),
    "minADE K6": ("minADE_K6", True),
    "brier-minFDE K6": ("brier_minFDE_K6", True),
    "minFDE K1": ("minFDE_K1", True),
    "minADE K1": ("minADE_K1", True),
    "lateral DE": ("lateral_DE", True),
    "compare minFDE K6": ("cmp_minFDE_K6", True),
    "target speed": ("target_speed_mps", True),
    "scenario id": ("scenario_id", False),
    "behaviour": ("behaviour", False),
    "city": ("city", False),
    "agent type": ("target_type", False),
    "catalog order": ("index", False),
}
#: Threshold choices: label -> column; a row passes when its value >= the threshold.
THRESHOLDS: dict[str, str] = {
    "minFDE K6": "minFDE_K6",
    "minADE K6": "minADE_K6",
    "minFDE K1": "minFDE_K1",
    "lateral DE": "lateral_DE",
    "regression (compare − main minFDE)": "d_minFDE",
    "target speed": "target_speed_mps",
}
ALL = "all"


@dataclass(frozen=True)
class TableQuery:
    """One tab's view: sort, filters, page."""

    sort: str = "minFDE K6 (worst first)"
    reverse: bool = False
    text: str = ""  # substring of the scenario id or the folder name (case-insensitive)
    behaviour: str = ALL
    city: str = ALL
    agent_type: str = ALL
    threshold_on: str = "minFDE K6"
    threshold: float | None = None  # rows with value >= threshold; None = off
    page: int = 0
    page_size: int = 20

    def with_(self, **kw) -> TableQuery:
        return replace(self, **kw)


@dataclass
class TablePage:
    rows: list[dict]
    page: int  # clamped
    num_pages: int
    num_matching: int
    first_rank: int  # 1-based rank of rows[0] among the matching rows


def _num(v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def _column(rows: Sequence[dict], key: str) -> np.ndarray:
    """[N] float64 column ``key`` of ``rows`` (NaN where missing or not a number): one numpy
    conversion of the usual all-float column, the checked per-value path only where it fails."""
    vals = [r.get(key, math.nan) for r in rows]
    try:
        return np.asarray(vals, dtype=np.float64)
    except (TypeError, ValueError):
        return np.asarray([_num(v) for v in vals], dtype=np.float64)


def merge_rows(main: dict, compare: dict | None) -> dict:
    """A table row from a pih.results row of the main model (and one of the compare model)."""
    row = {c: main.get(c, "") for c in SCENE_COLUMNS}
    row.update({m: _num(main.get(m)) for m in METRICS})
    row["error"] = str(main.get("error") or "")
    if compare is not None:
        row.update({f"cmp_{m}": _num(compare.get(m)) for m in METRICS})
        if not row["error"] and compare.get("error"):
            row["error"] = f"compare model: {compare['error']}"
    row["d_minFDE"] = row.get("cmp_minFDE_K6", math.nan) - row["minFDE_K6"]
    return row


def matches(row: dict, q: TableQuery) -> bool:
    if q.text:
        t = q.text.strip().lower()
        if t and t not in str(row.get("scenario_id", "")).lower() and t not in str(row.get("name", "")).lower():
            return False
    for key, want in (("behaviour", q.behaviour), ("city", q.city), ("target_type", q.agent_type)):
        if want and want != ALL and str(row.get(key, "")) != want:
            return False
    if q.threshold is not None and math.isfinite(q.threshold):
        v = _num(row.get(THRESHOLDS.get(q.threshold_on, "minFDE_K6")))
        if not (math.isfinite(v) and v >= q.threshold):
            return False
    return True


def sort_rows(rows: Sequence[dict], sort: str, reverse: bool = False) -> list[dict]:
    """Rows ordered by ``sort`` (a key of SORTS or a column name), its natural direction flipped
    by ``reverse``; rows without a value (pending, failed, NaN) always come last, by index."""
    col, desc = SORTS.get(sort, (sort, True))
    desc = desc != reverse
    text = col in ("scenario_id", "behaviour", "city", "target_type", "name")
    have: list[dict] = []
    missing: list[dict] = []
    for r in rows:
        v = r.get(col)
        if r.get("state", "done") != "done" or r.get("error"):
            if not text:  # a failed or pending row has no metrics to sort by
                missing.append(r)
                continue
        if text:
            (have if v not in (None, "") else missing).append(r)
        else:
            (have if math.isfinite(_num(v)) else missing).append(r)
    key: Callable[[dict], Any]
    if text:
        key = lambda r: (str(r.get(col)).lower(), r["index"])  # noqa: E731
    elif col == "MR_K6":  # misses first, the worst of them first
        key = lambda r: (_num(r[col]), _num(r.get("minFDE_K6")) if math.isfinite(_num(r.get("minFDE_K6"))) else 0.0)  # noqa: E731
    else:
        key = lambda r: _num(r[col])  # noqa: E731
    # Stable: equal keys keep catalog order whatever the direction.
    have = sorted(sorted(have, key=lambda r: r["index"]), key=key, reverse=desc)
    return have + sorted(missing, key=lambda r: (r.get("state") == "pending", r["index"]))


def query(rows: Sequence[dict], q: TableQuery) -> TablePage:
    """Filter, sort and cut one page (the page number is clamped to the pages there are)."""
    hits = sort_rows([r for r in rows if matches(r, q)], q.sort, q.reverse)
    size = max(1, int(q.page_size))
    pages = max(1, math.ceil(len(hits) / size))
    page = int(min(max(q.page, 0), pages - 1))
    return TablePage(hits[page * size : (page + 1) * size], page, pages, len(hits), page * size + 1)


def options(rows: Sequence[dict], key: str) -> list[str]:
    """``all`` plus the distinct non-empty values of ``key`` (sorted)."""
    return [ALL] + sorted({str(r.get(key)) for r in rows if r.get(key) not in (None, "")})


# ------------------------------------------------------------------------------ summary


def pooled(rows: Sequence[dict], prefix: str = "") -> dict | None:
    """Means over the scored rows of one model (``prefix`` "" or "cmp_"): n, minADE/minFDE/MR
    at K6 and K1, brier-minFDE K6 and lateral DE (mean of the rows that have one)."""
    scored = [r for r in rows if r.get("state") == "done" and not r.get("error")]
    keep = np.isfinite(_column(scored, f"{prefix}minFDE_K6"))
    good = [r for r, k in zip(scored, keep) if k]
    if not good:
        return None
    out: dict[str, float] = {"n": len(good)}
    for m in ("minADE_K6", "minFDE_K6", "MR_K6", "brier_minFDE_K6", "minADE_K1", "minFDE_K1", "MR_K1", "lateral_DE"):
        v = _column(good, f"{prefix}{m}")
        v = v[np.isfinite(v)]
        out[m] = float(v.mean()) if len(v) else math.nan
    return out


def histogram(
    rows: Sequence[dict], column: str = "minFDE_K6", bins: int = 12, prefixes: Sequence[str] = ("",)
) -> tuple[np.ndarray, list[np.ndarray]]:
    """(bin edges, counts per prefix) of ``column`` over the done rows, shared edges."""
    done = [r for r in rows if r.get("state") == "done"]
    vals = {p: _column(done, f"{p}{column}") for p in prefixes}
    vals = {p: v[np.isfinite(v)] for p, v in vals.items()}
    allv = np.concatenate([v for v in vals.values()]) if vals else np.zeros(0)
    hi = float(allv.max()) if len(allv) else 1.0
    edges = np.linspace(0.0, max(hi, 1e-6) * 1.0001, bins + 1)
    return edges, [np.histogram(vals[p], bins=edges)[0] for p in prefixes]


def step_series(edges: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A histogram as a step line (x non-decreasing), for a line plot."""
    x = np.repeat(edges, 2)
    y = np.concatenate([[0.0], np.repeat(counts.astype(np.float64), 2), [0.0]])
    return x, y


# ------------------------------------------------------------------------------ markdown


def eta_text(seconds: float) -> str:
    """A rough time left: "~40 s", "~3 min", "~2 h"."""
    if seconds < 90:
        return f"~{max(1, round(seconds))} s"
    if seconds < 90 * 60:
        return f"~{round(seconds / 60)} min"
    return f"~{round(seconds / 3600)} h"


def _f(v, nd: int = 2) -> str:
    v = _num(v)
    return f"{v:.{nd}f}" if math.isfinite(v) else "–"


def page_markdown(page: TablePage, compare: bool) -> str:
    """The page as a markdown table (ids and errors from the data are plain text): rank, scene,
    behaviour, minFDE (K=6), miss, top mode score p, and Δcmp = compare − main minFDE."""
    if not page.rows:
        return "_No scene matches._"
    head = "| # | scene | behaviour | minFDE | MR | p |"
    sep = "|---:|---|---|---:|---:|---:|"
    if compare:
        head += " Δcmp |"
        sep += "---:|"
    lines = [head, sep]
    for k, r in enumerate(page.rows):
        rank = page.first_rank + k
        sid = md_code(str(r.get("scenario_id") or r.get("name", "")).replace("|", "¦"))
        if r.get("state") == "pending":
            cells = [f"{rank}", sid, "…", "…", "…", "…"] + (["…"] if compare else [])
        elif r.get("error"):
            err = md_text(str(r["error"])[:90])
            cells = [f"{rank}", f"{sid} ⚠ {err}", md_text(r.get("behaviour", "")), "–", "–", "–"] + (
                ["–"] if compare else []
            )
        else:
            cells = [
                f"{rank}",
                sid,
                md_text(r.get("behaviour", "") or "–"),
                _f(r.get("minFDE_K6")),
                "miss" if _num(r.get("MR_K6")) >= 0.5 else "",
                _f(r.get("top_score")),
            ]
            if compare:
                cells.append(_f(r.get("d_minFDE"), 1))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_markdown(main: dict | None, cmp: dict | None, main_name: str, cmp_name: str | None) -> str:
    cols = [(main_name, main)] + ([(cmp_name, cmp)] if cmp_name else [])
    if all(c is None for _, c in cols):
        return "_No scene scored yet._"
    head = "| pooled | " + " | ".join(md_text(n) for n, _ in cols) + " |\n|---|" + "---:|" * len(cols)
    rows = [head, "| scenes | " + " | ".join(str(c["n"]) if c else "–" for _, c in cols) + " |"]
    for label, key in (
        ("minADE K6", "minADE_K6"),
        ("minFDE K6", "minFDE_K6"),
        ("MR K6", "MR_K6"),
        ("brier-minFDE K6", "brier_minFDE_K6"),
        ("minFDE K1", "minFDE_K1"),
        ("MR K1", "MR_K1"),
        ("lateral DE", "lateral_DE"),
    ):
        rows.append(f"| {label} | " + " | ".join(_f(c.get(key)) if c else "–" for _, c in cols) + " |")
    return "\n".join(rows)


# ------------------------------------------------------------------------------ the shared table


class ScenesTable:
    """Rows of every catalog entry, filled in a background thread.

    ``entries``: (index, name, error or "") per catalog entry. ``scorer(indices) -> rows``
    returns one merged row (see :func:`merge_rows`) per index; it may raise, then those rows
    fail with the message. ``load() -> rows | None`` gives every row at once (the disk cache) and
    ``save(rows)`` stores them after a full fill. ``on_change(done, total)`` is called after each
    chunk (from the fill thread). Reading (``rows()``, ``progress``) never waits for scoring.
    """

    def __init__(
        self,
        entries: Sequence[tuple[int, str, str]],
        scorer: Callable[[list[int]], list[dict]],
        load: Callable[[], list[dict] | None] | None = None,
        save: Callable[[list[dict]], None] | None = None,
        chunk: int = 4,
        pause_s: float = 0.0,
    ) -> None:
        self._rows: list[dict] = []
        for index, name, err in entries:
            r = {
                "index": int(index),
                "name": name,
                "scenario_id": "",
                "city": "",
                "behaviour": "",
                "target_type": "",
                "target_speed_mps": math.nan,
                "error": err or "",
                "state": "failed" if err else "pending",
            }
            r.update({m: math.nan for m in METRICS})
            r["d_minFDE"] = math.nan
            self._rows.append(r)
        # Row of each entry index, and the count of rows no longer pending: a fill of 25,000 rows
        # must not scan them all for every row it sets (the fill slowed down as it went).
        self._pos = {r["index"]: k for k, r in enumerate(self._rows)}
        self._settled = sum(r["state"] != "pending" for r in self._rows)
        self.scorer, self.load, self.save = scorer, load, save
        self.chunk, self.pause_s = max(1, int(chunk)), float(pause_s)
        self.listeners: list[Callable[[int, int], None]] = []
        self.from_cache = False
        self.error = ""
        self.elapsed_s = 0.0
        self._rate_from: tuple[float, int] | None = None  # (time, rows done) when the first chunk came in
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        # Listeners run in a thread of their own: a tab's redraw (a sort of every row) must not
        # hold up the fill, and a slow redraw coalesces the progress calls that came meanwhile.
        self._news = threading.Event()
        self._delivered = threading.Event()  # the listeners have heard that the fill finished
        self._notifier: threading.Thread | None = None

    # ------------------------------------------------------------------ reading

    def rows(self) -> list[dict]:
        """A snapshot (copies) of every row."""
        with self._lock:
            return [dict(r) for r in self._rows]

    @property
    def total(self) -> int:
        return len(self._rows)

    @property
    def done_count(self) -> int:
        with self._lock:
            return self._settled

    def eta_s(self, now: float | None = None) -> float | None:
        """Seconds left at the fill's rate since its first chunk (start-up, such as the table's
        worker processes starting, left out), or None before a second chunk or once finished."""
        if self._rate_from is None or self.finished:
            return None
        t1, n1 = self._rate_from
        now = time.perf_counter() if now is None else now
        done = self.done_count
        if done <= n1 or now <= t1:
            return None
        return (self.total - done) * (now - t1) / (done - n1)

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float = 60.0) -> bool:
        """Wait until the fill has finished and (once started) the listeners have heard so."""
        if not self._done.wait(timeout):
            return False
        return self._notifier is None or self._delivered.wait(timeout)

    def row_of(self, index: int) -> dict | None:
        with self._lock:
            k = self._pos.get(index)
            return None if k is None else dict(self._rows[k])

    # ------------------------------------------------------------------ filling

    def start(self) -> ScenesTable:
        if self._thread is None:
            self._notifier = threading.Thread(target=self._deliver, name="pih-scenes-table-news", daemon=True)
            self._notifier.start()
            self._thread = threading.Thread(target=self._run, name="pih-scenes-table", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _notify(self) -> None:
        """From the fill thread: the listeners will hear of the progress (soon, in their thread)."""
        self._news.set()

    def _deliver(self) -> None:
        """The listeners' thread: calls them with the latest (done, total) after each piece of
        news, until the news that the fill has finished has been delivered."""
        while True:
            self._news.wait()
            self._news.clear()
            finished = self._done.is_set()
            done, total = self.done_count, self.total
            for fn in list(self.listeners):
                try:
                    fn(done, total)
                except Exception:  # noqa: BLE001 - a closed tab must not stop the others
                    pass
            if finished:
                self._delivered.set()
                return

    def _set(self, index: int, row: dict) -> None:
        with self._lock:
            k = self._pos.get(index)
            if k is None:
                return
            r = self._rows[k]
            keep = {"index": r["index"], "name": r["name"]}
            self._settled += r["state"] == "pending"
            r.update(row)
            r.update(keep)
            r["state"] = "failed" if r.get("error") else "done"

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            cached = None
            if self.load is not None:
                try:
                    cached = self.load()
                except Exception:  # noqa: BLE001 - a bad cache only costs time
                    cached = None
            pending = [r["index"] for r in self.rows() if r["state"] == "pending"]
            if cached is not None and len(cached) == len(pending):
                for i, row in zip(pending, cached):
                    self._set(i, row)
                self.from_cache = True
                self._notify()
                return
            for start in range(0, len(pending), self.chunk):
                if self._stop.is_set():
                    return
                part = pending[start : start + self.chunk]
                try:
                    out = self.scorer(part)
                    if len(out) != len(part):
                        raise RuntimeError(f"scorer returned {len(out)} rows for {len(part)} scenes")
                except Exception as e:  # noqa: BLE001
                    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                    out = [{"error": f"scoring failed: {msg}"} for _ in part]
                for i, row in zip(part, out):
                    self._set(i, row)
                if self._rate_from is None:
                    self._rate_from = (time.perf_counter(), self.done_count)
                self._notify()
                if self.pause_s:
                    time.sleep(self.pause_s)
            if self.save is not None and not self._stop.is_set():
                try:
                    by_index = {r["index"]: r for r in self.rows()}
                    self.save([by_index[i] for i in pending])
                except Exception:  # noqa: BLE001
                    pass
        except Exception as e:  # noqa: BLE001
            self.error = str(e)
        finally:
            self.elapsed_s = time.perf_counter() - t0
            self._done.set()
            self._notify()
