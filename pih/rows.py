"""Per-scene rows, the part that needs no network: each row's identity and error columns, and
reading one scene up to its features (read, map-drop protocol, featurise). It never imports
torch; :mod:`pih.results` adds the network, the metrics and the cache."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pih.errors import PiHError
from pih.metrics import LATERAL_ARC_LENGTHS_M
from pih.scene import Scene

if TYPE_CHECKING:
    from pih.features import FeatureConfig, SceneFeatures

SPEED_WINDOW_S = 0.5

METRIC_COLUMNS = (
    "minADE_K6",
    "minFDE_K6",
    "MR_K6",
    "brier_minFDE_K6",
    "minADE_K1",
    "minFDE_K1",
    "MR_K1",
    "brier_minFDE_K1",
)
LATERAL_COLUMNS = tuple(f"lateral_DE_{s}" for s in LATERAL_ARC_LENGTHS_M)
#: Every column of a row, in file order, with its Arrow type name.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("scenario_id", "string"),
    ("path", "string"),
    ("format", "string"),
    ("city", "string"),
    ("behaviour", "string"),
    ("target_id", "string"),
    ("target_type", "string"),
    ("target_speed_mps", "float64"),
    *((c, "float64") for c in METRIC_COLUMNS),
    ("lateral_DE", "float64"),
    *((c, "float64") for c in LATERAL_COLUMNS),
    ("top_score", "float64"),
    ("lanes_dropped", "int64"),
    ("model", "string"),
    ("drop_rate", "float64"),
    ("error", "string"),
)
NUMERIC = {c for c, t in COLUMNS if t in ("float64", "int64")}


# ------------------------------------------------------------------------------ one row per scene


def target_speed(scene: Scene, window_s: float = SPEED_WINDOW_S) -> float:
    """The target's speed (m/s) over the last ``window_s`` of observed positions: distance from
    the earliest valid observed position in the window to the current one over the time between
    them. NaN with fewer than two valid positions in the window."""
    ag, i, t = scene.agents, scene.focal_index, scene.current_step
    ts = scene.timestamps_ns.astype(np.int64)
    lo = ts[t] - int(round(window_s * 1e9)) - 1_000_000  # 1 ms slack for jittered clocks
    if not ag.valid[i, t]:
        return float("nan")
    # The earliest step before t inside the window with a valid position (one array pass).
    steps = ((ts[:t] >= lo) & ag.valid[i, :t]).nonzero()[0]
    if not len(steps):
        return float("nan")
    j = steps[0]
    dt = (ts[t] - ts[j]) * 1e-9
    if dt <= 0:
        return float("nan")
    d = ag.position_m[i, t] - ag.position_m[i, j]
    return float(np.sqrt(d.dot(d)) / dt)  # np.linalg.norm of a 2-vector, without its wrapper


def _scene_info(scene: Scene, path: str) -> dict:
    ag, i = scene.agents, scene.focal_index
    return {
        "scenario_id": scene.scenario_id,
        "path": path,
        "format": str(scene.extras.get("format", "") or ""),
        "city": str(scene.city or ""),
        "behaviour": str(scene.extras.get("behaviour", "") or ""),
        "target_id": str(ag.track_id[i]),
        "target_type": str(ag.object_type[i]),
        "target_speed_mps": target_speed(scene),
    }


#: The row of every column's empty value (NaN or ""), copied for each new row.
_EMPTY_ROW: dict = {c: (float("nan") if t == "float64" else "") for c, t in COLUMNS}


def empty_row(path: str, error: str, model: str = "", drop_rate: float = 0.0, scenario_id: str = "") -> dict:
    """The row of a scene that could not be read or scored."""
    row = _EMPTY_ROW.copy()
    row.update(
        scenario_id=scenario_id or Path(path).name,
        path=path,
        lanes_dropped=0,
        model=model,
        drop_rate=float(drop_rate),
        error=error,
    )
    return row


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return msg if isinstance(e, PiHError) and msg else (f"{type(e).__name__}: {msg}" if msg else type(e).__name__)


def prepare(
    path: str, scene: Scene | str, cfg: FeatureConfig, name: str, drop_rate: float, seed: int
) -> tuple[dict, SceneFeatures | None]:
    """(row, features or None) of one scene (or of its read error): its identity, the map-drop
    protocol at ``drop_rate`` and the model's features; a scene that cannot be featurised or has
    no future is an error row."""
    from pih.features import scene_features
    from pih.scene import drop_map

    if isinstance(scene, str):
        return empty_row(path, scene, name, drop_rate), None
    try:
        seen = drop_map(scene, drop_rate, seed, future_len=cfg.future_steps) if drop_rate > 0 else scene
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = scene_features(seen, cfg)
    except Exception as e:  # noqa: BLE001 - one odd scene must not end the run
        return empty_row(path, _one_line(e), name, drop_rate, scene.scenario_id), None
    row = empty_row(path, "", name, drop_rate, scene.scenario_id)
    row.update(_scene_info(scene, path))  # the scene's identity over the empty row
    row["lanes_dropped"] = int(scene.lanes.num_lanes - seen.lanes.num_lanes)
    if not f.has_future:
        row["error"] = f"no {cfg.future_steps}-step future to score"
        return row, None
    return row, f


def read_and_prepare(
    path: str, cfg: FeatureConfig, name: str, drop_rate: float, seed: int
) -> tuple[dict, SceneFeatures | None]:
    """:func:`prepare` of the scene read from ``path`` (a read error becomes the row's error)."""
    from pih.data.formats import read_or_reason

    return prepare(path, read_or_reason(path), cfg, name, drop_rate, seed)
