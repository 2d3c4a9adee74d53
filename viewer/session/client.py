"""ClientSession: everything one browser tab sees and edits, assembled from its parts.

Each part is a mixin in its own module and reads and writes the state set up here:

* gui.GuiMixin          the widgets (in folders) and their callbacks
* table.TableMixin      the Dataset / Scenes folders (the shared scenes table)
* edits.EditsMixin      scene choice, map edits, selector sizes, compare, layer switches
* timeline.TimeMixin    target agent, prediction step, drawn frame, Play
* pipeline.UpdateMixin  predict + redraw inside ``client.atomic()`` (layers via canvas.LayerCanvas)
* panels.PanelsMixin    status / edits / metrics / timing markdown
* robustness.RobustnessMixin, recording.RecordMixin   the Robustness and Record buttons

Methods are safe to call from any thread (viser runs callbacks in a thread pool).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from pih.predictor import Prediction, SelectorSettings
from pih.scene import Scene
from viewer import draw
from viewer.layers import LAYERS
from viewer.scenes_table import TableQuery
from viewer.session.camera import aim_camera
from viewer.session.canvas import LayerCanvas
from viewer.session.common import TABLE_REFRESH_S, UpdateTiming
from viewer.session.edits import EditsMixin
from viewer.session.gui import GuiMixin
from viewer.session.panels import PanelsMixin
from viewer.session.pipeline import UpdateMixin
from viewer.session.recording import RecordMixin
from viewer.session.robustness import RobustnessMixin
from viewer.session.table import TableMixin
from viewer.session.timeline import TimeMixin

if TYPE_CHECKING:
    from viewer.app import ViewerApp


class ClientSession(
    GuiMixin, TableMixin, EditsMixin, TimeMixin, UpdateMixin, PanelsMixin, RobustnessMixin, RecordMixin
):
    """Everything one browser tab sees and edits. Methods are safe to call from any thread."""

    def __init__(self, app: ViewerApp, client) -> None:
        self.app = app
        self.client = client
        self.closed = False
        self.ready = False
        self.lock = threading.RLock()
        self._gen = 0
        self._drawn_gen = -1
        self._tls = threading.local()
        self._draw_lock = threading.Lock()
        self._view: dict = {}
        self.index: int | None = None
        self.base: Scene | None = None
        self.drawing: draw.SceneDrawing | None = None
        self.manual_dropped: set[int] = set()
        self.manual_restored: set[int] = set()
        self.protocol_dropped: set[int] = set()
        self.drop_rate_pct = 0
        self.seed = 0
        self.layers = {lay.key: lay.default for lay in LAYERS}
        # Target and time: ``target`` (agent row) and ``pred_step`` (current step) say what the model
        # predicts; ``frame`` is the step drawn (agents, history, future) and scrubs freely.
        self.scene: Scene | None = None  # base with the target and current step applied
        self.target: int | None = None
        self.pred_step: int | None = None
        self.frame = 0
        self.time_note = ""
        self.playing = False
        self._play_stop = threading.Event()
        self._play_thread: threading.Thread | None = None
        self._target_labels: dict[str, int] = {}
        self.sel = SelectorSettings(6, 8, 6)
        self.compare = False
        self.prediction: Prediction | None = None
        self.compare_prediction: Prediction | None = None
        self.metrics: dict | None = None
        self.compare_metrics: dict | None = None
        self.error: str | None = None
        self.message = ""
        self.canvas = LayerCanvas(client.scene)
        self.nodes = self.canvas.nodes  # name -> handle of every node this tab shows
        self.timings: list[UpdateTiming] = []
        self.last_click: dict | None = None
        self.robustness: dict | None = None
        self.last_record: Path | None = None
        self._record_these: threading.Thread | None = None  # the Scenes panel's "Record these"
        self.updates = 0
        self.table_query = TableQuery(page_size=app.table_page_size)
        self.table_page = None  # the TablePage shown (its rows back the open buttons)
        self._table_lock = threading.Lock()
        self._table_shown_at = 0.0
        self._table_gap_s = TABLE_REFRESH_S  # seconds between redraws while the table fills
        self._hist_lock = threading.Lock()
        self._table_hist_done = -1
        self._build_gui()
        self._bind_clicks()
        if app.table is not None:
            app.table.listeners.append(self._on_table_progress)
            self.refresh_table(force=True)
        first = app.catalog.first_readable()
        self.ready = True
        if first is None:
            self._set_status("No readable scene in the folder: see the list above.")
        else:
            with self._suspended():
                self.g_scene.value = app.catalog.entries[first].label
            self.select(first, t0=time.perf_counter(), reason="open")

    def _draw_layers(self) -> None:
        """Redraw the layers from ``self._view`` (``_draw_lock`` held, inside ``client.atomic()``)."""
        self.canvas.draw(self._view)

    def _aim_camera(self) -> None:
        """Look straight down on the target (narrow fov, +y up) framing its history and future."""
        if self.drawing is None:
            return
        own = self.base is not None and (self.target, self.pred_step) == (self.base.focal_index, self.base.current_step)
        if self.target is None or own:
            aim_camera(self.client.camera, self.drawing)
        else:
            aim_camera(self.client.camera, self.drawing, self.target, self.pred_step)
