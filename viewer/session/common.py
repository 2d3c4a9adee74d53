"""Small shared pieces of a tab's session: constants, the timing record of one update and
helpers about a scene's target (used by the session's parts and by the app)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pih.scene import Scene

if TYPE_CHECKING:
    from viewer.scenes_table import TablePage

CAMERA_FOV_RAD = np.deg2rad(24.0)
PLAY_HZ = 10.0  # Play steps the drawn frame this often (the data's rate: real time)
TABLE_REFRESH_S = 0.4  # a tab redraws its table at most this often while the fill runs


class SessionState:
    """Base of ClientSession's parts (the mixins): the declared types of the state that several
    parts assign. Declarations only, for the type checker; ClientSession.__init__ sets the values."""

    index: int | None
    target: int | None
    pred_step: int | None
    _play_thread: threading.Thread | None
    last_click: dict | None
    robustness: dict | None
    last_record: Path | None
    table_page: TablePage | None
    _record_these: threading.Thread | None


@dataclass
class UpdateTiming:
    """Server-side milliseconds of one update, from the UI event to the flush of the redraw."""

    reason: str
    total_ms: float
    features_ms: float = 0.0
    network_ms: float = 0.0
    selector_ms: float = 0.0
    metrics_ms: float = 0.0
    drawing_ms: float = 0.0
    cached: bool = False


def has_full_future(scene: Scene, future_steps: int) -> bool:
    """True if the scene's target is valid at the last step of its ground-truth future (what
    featurising with ground truth needs)."""
    last = scene.current_step + int(future_steps)
    return last < scene.num_timesteps and bool(scene.agents.valid[scene.focal_index, last])


def observed_steps(scene: Scene, agent: int, step: int, window: int) -> int:
    """Valid steps of ``agent`` in the ``window`` steps up to and including ``step``."""
    return int(scene.agents.valid[agent, max(0, step + 1 - window) : step + 1].sum())


def multi_mode_key(metrics: dict) -> str:
    """The "K<k>" block of a scene_metrics summary for the K the selector produced (K6 by default)."""
    keys = [k for k in metrics if k.startswith("K") and k[1:].isdigit()]
    multi = [k for k in keys if k != "K1"]
    return multi[0] if multi else "K1"


def fmt(v: float | None, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"
