"""Per-scene results: one row of metrics per scene (``pih eval --per-scene FILE.parquet``, the
viewer's scenes table), cached on disk so a second run over the same data is instant.

A row holds the scene's identity (scenario_id, path, format, city, behaviour), its target
(type, speed over the last 0.5 s from positions), the K and K=1 metrics, lateral DE (mean over
the counted arc lengths, and one column per arc length, NaN where not counted), the top mode
score, lanes dropped, model name and drop rate. A scene that cannot be read or scored is a row
too, with its one-line ``error`` and NaN metrics; pooled metrics leave such rows out.

The cache key is a hash of the scene sources (path, size and mtime of every file), the
checkpoint's bytes (or the baseline's name) and the settings; the rows are one Parquet file
under ``~/.cache/pih/results/`` (or ``--cache-dir``).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from pih.errors import DataFormatError, PiHError
from pih.metrics import LATERAL_ARC_LENGTHS_M, MetricAccumulator
from pih.paths import atomic_write
from pih.predictor import Predictor, SelectorSettings
from pih.rows import (  # noqa: F401 - the row layout and helpers are part of this module's API
    COLUMNS,
    LATERAL_COLUMNS,
    METRIC_COLUMNS,
    NUMERIC,
    _one_line,
    empty_row,
    prepare,
    read_and_prepare,
    target_speed,
)
from pih.scene import Scene
from pih.workers import can_fork, forked_map

if TYPE_CHECKING:
    from pih.features import SceneFeatures

#: Bump when the row layout or a metric's definition changes: old cache files are then ignored.
RESULTS_VERSION = 1
DEFAULT_CACHE_DIR = Path("~/.cache/pih/results")


# ------------------------------------------------------------------------------ one row per scene


def _predict(model: Predictor | str, feats: list, sel: SelectorSettings, lock) -> tuple[np.ndarray, ...]:
    """(pred [B, K, F, 2], scores [B, K], valid [B, K]) of one batch: the score_rows inference."""
    if isinstance(model, str):
        from pih.baselines import predict_baseline

        return predict_baseline(model, feats, feats[0].future_xy.shape[0])
    with lock if lock is not None else _NoLock():
        out = model.run(feats, sel)
    return out.trajectories.numpy(), out.scores.numpy(), out.trajectory_valid.numpy()


class _NoLock:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _fill_rows(rows: list[dict], acc: MetricAccumulator, top: np.ndarray) -> None:
    """Copy the samples of ``acc`` into ``rows`` (one row per sample, in order; each column of the
    accumulator is gathered once, not once per row)."""
    cols = {}
    for prefix, block in (("k", "K6"), ("1", "K1")):
        cols[f"minADE_{block}"] = acc.column(f"{prefix}_ade")
        cols[f"minFDE_{block}"] = acc.column(f"{prefix}_fde")
        cols[f"MR_{block}"] = acc.column(f"{prefix}_miss")
        cols[f"brier_minFDE_{block}"] = acc.column(f"{prefix}_brier")
    de, counted = acc.column("lat_de"), acc.column("lat_counted")
    for j, col in enumerate(LATERAL_COLUMNS):
        cols[col] = np.where(counted[:, j], de[:, j], np.nan)
    with np.errstate(invalid="ignore"):  # rows that count no arc length: NaN, as before
        cols["lateral_DE"] = np.where(counted.any(1), (de * counted).sum(1) / counted.sum(1), np.nan)
    cols["top_score"] = np.asarray(top, dtype=np.float64)
    values = {c: v.astype(np.float64).tolist() for c, v in cols.items()}
    for i, row in enumerate(rows):
        for c, v in values.items():
            row[c] = v[i]


def _score_todo(rows: list[dict], todo: list[tuple[int, SceneFeatures]], model, sel, lock) -> None:
    """Score (row index, features) pairs as one batch; a failing batch is scored scene by scene."""
    try:
        _score_chunk(rows, todo, model, sel, lock)
    except Exception:  # noqa: BLE001 - a bad batch: score its scenes one by one
        for item in todo:
            try:
                _score_chunk(rows, [item], model, sel, lock)
            except Exception as e:  # noqa: BLE001
                rows[item[0]]["error"] = f"scoring failed: {_one_line(e)}"


def _feature_config(model: Predictor | str):
    from pih.features import FeatureConfig

    return model.feature_config if isinstance(model, Predictor) else FeatureConfig()


def score_scenes(
    items: Sequence[tuple[str, Scene | str]],
    model: Predictor | str,
    drop_rate: float = 0.0,
    seed: int = 0,
    sel: SelectorSettings = SelectorSettings(),
    batch_size: int = 32,
    lock: threading.Lock | None = None,
) -> list[dict]:
    """One row per (path, scene or its read error), in order. Scenes are featurised after the
    map-drop protocol at ``drop_rate`` and scored in batches exactly as `pih eval` scores them;
    ``lock`` (if given) is held around each network call (the viewer shares its model). A scene
    without a future, or one that fails, is a row with its error."""
    return score_scenes_by_model(items, {"": model}, drop_rate, seed, sel, batch_size, lock)[""]


def score_scenes_by_model(
    items: Sequence[tuple[str, Scene | str]],
    models: dict[str, Predictor | str],
    drop_rate: float = 0.0,
    seed: int = 0,
    sel: SelectorSettings = SelectorSettings(),
    batch_size: int = 32,
    lock: threading.Lock | None = None,
) -> dict[str, list[dict]]:
    """:func:`score_scenes` of several models at once ({tag: model} -> {tag: rows}): each scene is
    featurised once per distinct feature config, not once per model (the viewer's table scores
    the main and the compare model on every scene)."""
    from pih.evaluate import model_name

    prepared: dict = {}  # FeatureConfig -> [(row without model name, features)]
    out: dict[str, list[dict]] = {}
    for tag, model in models.items():
        cfg = _feature_config(model)
        if cfg not in prepared:
            prepared[cfg] = [prepare(path, scene, cfg, "", drop_rate, seed) for path, scene in items]
        name = model_name(model)
        rows = [{**row, "model": name} for row, _ in prepared[cfg]]
        todo = [(i, f) for i, (_, f) in enumerate(prepared[cfg]) if f is not None]
        for start in range(0, len(todo), batch_size):
            _score_todo(rows, todo[start : start + batch_size], model, sel, lock)
        out[tag] = rows
    return out


def _score_chunk(rows: list[dict], chunk: list[tuple[int, SceneFeatures]], model, sel, lock) -> None:
    feats = [f for _, f in chunk]
    pred, scores, valid = _predict(model, feats, sel, lock)
    gt = np.stack([f.future_xy for f in feats]).astype(np.float64)
    gt_valid = np.stack([f.future_valid for f in feats])
    acc = MetricAccumulator(k=sel.num_modes)
    acc.add(pred, scores, valid, gt, gt_valid)
    top = np.where(valid, scores, -np.inf).max(-1)
    _fill_rows([rows[j] for j, _ in chunk], acc, top)


# ------------------------------------------------------------------------------ pooled metrics


def scored(rows: Iterable[dict]) -> list[dict]:
    """The rows that carry metrics (no error)."""
    return [r for r in rows if not r.get("error")]


def summary_from_rows(rows: Sequence[dict], k: int = 6) -> dict:
    """The `pih eval` summary (num_scenes, K6, K1, lateral_DE) pooled over the scored rows: every
    metric is the mean of its column; lateral DE at s is the mean over the rows that count s."""
    good = scored(rows)
    if not good:
        raise PiHError("no scene could be scored")
    col = lambda c: np.asarray([r[c] for r in good], dtype=np.float64)  # noqa: E731

    def block(b: str) -> dict:
        return {m: float(col(f"{m}_{b}").mean()) for m in ("minADE", "minFDE", "MR", "brier_minFDE")}

    lateral = {}
    for s, c in zip(LATERAL_ARC_LENGTHS_M, LATERAL_COLUMNS):
        v = col(c)
        v = v[np.isfinite(v)]
        lateral[str(s)] = [float(v.mean()) if len(v) else None, int(len(v))]
    return {"num_scenes": len(good), f"K{k}": block("K6"), "K1": block("K1"), "lateral_DE": lateral}


# ------------------------------------------------------------------------------ files and the cache


def write_rows(rows: Sequence[dict], path: Path | str) -> Path:
    """Write rows as Parquet (columns of :data:`COLUMNS`), via a temp name renamed into place."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    types = {"string": pa.string(), "float64": pa.float64(), "int64": pa.int64()}
    table = pa.table({c: pa.array([r.get(c) for r in rows], type=types[t]) for c, t in COLUMNS})
    return atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def read_rows(path: Path | str) -> list[dict]:
    """Rows of a per-scene Parquet file (NaN for missing numbers)."""
    import pyarrow.parquet as pq

    try:
        rows = pq.read_table(path).to_pylist()
    except Exception as e:  # noqa: BLE001 - a torn or foreign file
        raise DataFormatError(path, f"not a per-scene results file ({_one_line(e)})") from None
    for r in rows:
        for c in NUMERIC:
            if c in r and r[c] is None:
                r[c] = float("nan")
    return rows


def source_fingerprint(path: Path | str) -> list:
    """(name, size, mtime_ns) of a scene source: the file itself, or every file of its folder."""
    p = Path(path)
    try:
        files = [p] if p.is_file() else sorted(f for f in p.iterdir() if f.is_file())
        return [str(p)] + [[f.name, st.st_size, st.st_mtime_ns] for f in files for st in [f.stat()]]
    except OSError as e:
        return [str(p), f"unreadable: {e.__class__.__name__}"]


_MODEL_HASHES: dict[tuple, str] = {}
_MODEL_HASH_LOCK = threading.Lock()


def model_fingerprint(model: Predictor | str) -> str:
    """``baseline:<name>``, or the sha256 of the checkpoint file's bytes (remembered per path,
    size and mtime), or of the weights of a Predictor built without a file."""
    if isinstance(model, str):
        return f"baseline:{model}"
    ckpt = getattr(model, "checkpoint", None)
    if ckpt is not None and Path(ckpt).is_file():
        st = Path(ckpt).stat()
        key = (str(Path(ckpt).resolve()), st.st_size, st.st_mtime_ns)
        with _MODEL_HASH_LOCK:
            if key in _MODEL_HASHES:
                return _MODEL_HASHES[key]
        h = hashlib.sha256()
        with open(ckpt, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        digest = "sha256:" + h.hexdigest()
        with _MODEL_HASH_LOCK:
            _MODEL_HASHES[key] = digest
        return digest
    h = hashlib.sha256()
    for name, t in sorted(model.model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return "weights:" + h.hexdigest()


def cache_key(paths: Sequence[str], model: Predictor | str, drop_rate: float, seed: int, sel: SelectorSettings) -> str:
    """The hash naming one cached result: scene sources, model, settings, row layout."""
    payload = {
        "version": RESULTS_VERSION,
        "model": model_fingerprint(model),
        "drop_rate": float(drop_rate),
        "seed": int(seed),
        "sel": asdict(sel),
        "drop_mode": "near-future",
        "features": repr(model.feature_config) if isinstance(model, Predictor) else "",
        "scenes": [source_fingerprint(p) for p in paths],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:40]


def cache_dir(path: Path | str | None = None) -> Path:
    """``path``, else $PIH_RESULTS_CACHE, else ~/.cache/pih/results."""
    return Path(path or os.environ.get("PIH_RESULTS_CACHE") or DEFAULT_CACHE_DIR).expanduser()


class ResultsCache:
    """Per-scene rows on disk, one Parquet file per :func:`cache_key`."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = cache_dir(root)

    def file(self, key: str) -> Path:
        return self.root / f"{key}.parquet"

    def get(self, key: str) -> list[dict] | None:
        f = self.file(key)
        if not f.is_file():
            return None
        try:
            return read_rows(f)
        except DataFormatError:
            return None

    def put(self, key: str, rows: Sequence[dict]) -> None:
        try:
            write_rows(rows, self.file(key))
        except OSError:
            pass  # a read-only cache folder only costs the next run its time


# ------------------------------------------------------------------------------ a whole dataset


def per_scene_results(
    data: Path | str,
    model: Predictor | str,
    drop_rate: float = 0.0,
    seed: int = 0,
    limit: int | None = None,
    sel: SelectorSettings = SelectorSettings(),
    cache: Path | str | None | Literal[False] = None,
    progress: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
    workers: int = 0,
) -> tuple[list[dict], bool]:
    """(rows, from cache) of every scene source under ``data`` (sorted, the first ``limit``).
    ``cache``: a folder, None for the default folder, False for no cache. ``workers`` > 1 reads and
    scores in that many forked processes, each of which reads, featurises and runs the network on
    its batches (command-line use only: never fork a process that runs threads, such as the
    viewer)."""
    from pih.data import find_scenes

    if not 0.0 <= drop_rate <= 1.0:
        raise PiHError(f"--drop-rate {drop_rate} is outside 0..1 (a fraction: 0.1 = 10 %)")
    # Listed from the resolved folder, as the viewer's catalog lists it: the cache keys (which
    # hold the paths) then match, and a table scored here opens from the cache in `pih view`.
    root = Path(data).expanduser()
    paths = [str(p) for p in find_scenes(root.resolve() if root.exists() else root)][:limit]
    if not paths:
        raise DataFormatError(data, "no scenario folders found")
    store = None if cache is False else ResultsCache(cache)
    key = cache_key(paths, model, drop_rate, seed, sel) if store is not None else ""
    if store is not None:
        rows = store.get(key)
        if rows is not None and [r["path"] for r in rows] == paths:
            return rows, True
    from tqdm import tqdm

    bar = tqdm(total=len(paths), desc="per-scene", unit="scene", disable=not progress)
    rows = _score_paths(paths, model, drop_rate, seed, sel, workers, bar, on_progress)
    bar.close()
    if store is not None:
        store.put(key, rows)
    return rows, False


def _score_batch_of_paths(job: dict, paths: list[str]) -> list[dict]:
    """Read, featurise and score ``paths`` as one batch (``job``: model, sel, cfg, name, drop_rate,
    seed); also the job of a forked worker (:func:`pih.workers.forked_map`)."""
    prepared = [read_and_prepare(p, job["cfg"], job["name"], job["drop_rate"], job["seed"]) for p in paths]
    rows = [row for row, _ in prepared]
    todo = [(i, f) for i, (_, f) in enumerate(prepared) if f is not None]
    if todo:
        _score_todo(rows, todo, job["model"], job["sel"], None)
    return rows


def _score_paths(
    paths: list[str],
    model: Predictor | str,
    drop_rate: float,
    seed: int,
    sel: SelectorSettings,
    workers: int,
    bar,
    on_progress: Callable[[int, int], None] | None,
    batch_size: int = 64,
) -> list[dict]:
    """Rows of ``paths`` in order, scored in batches of ``batch_size``. With ``workers`` > 1 each
    batch is one job of a forked worker that reads, featurises and runs the network on it with one
    torch thread (the workers share the loaded model copy-on-write; the network and the metrics
    are the same as here, so are the rows); this process only collects the rows."""

    from pih.evaluate import model_name

    job = dict(model=model, sel=sel, cfg=_feature_config(model), name=model_name(model), drop_rate=drop_rate, seed=seed)
    batches = [paths[i : i + batch_size] for i in range(0, len(paths), batch_size)]
    rows: list[dict] = []

    def collect(results) -> None:
        for batch_rows in results:
            rows.extend(batch_rows)
            bar.update(len(batch_rows))
            if on_progress is not None:
                on_progress(len(rows), len(paths))

    if workers > 1 and len(batches) > 2 and can_fork():
        # Each batch is one job of a forked worker; the workers share the loaded model copy-on-write.
        collect(forked_map(_score_batch_of_paths, batches, job, workers))
    else:
        collect(_score_batch_of_paths(job, b) for b in batches)
    return rows
