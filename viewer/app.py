"""`pih view`: the interactive PiH debugger (viser).

The full model runs per scene on the server; each browser tab gets its own
:class:`ClientSession` (scene, layers, map edits, selector sizes) built in
``on_client_connect`` on ``client.gui`` / ``client.scene``. Shared things (the models, the
prediction cache, the session recorder) are guarded by locks, because viser runs callbacks
concurrently in a thread pool.

Hot path of an edit (click on a lane, slider): featurise + network + selector of the edited
scene (cached by inputs), then redraw only the layers whose inputs changed, inside
``client.atomic()``, then flush; the time from the event to the flush is shown in the UI.
"""

from __future__ import annotations

import contextlib
import io
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pih.errors import CheckpointError, PiHError
from pih.paths import inside, safe_name
from pih.predictor import Prediction, Predictor, SelectorSettings
from pih.scene import CATEGORY_SCORED, Scene, map_drop_lane_ids, without_lanes
from viewer import draw
from viewer.layers import LAYERS, layer_key, layer_specs
from viewer.catalog import SceneCatalog, one_line
from viewer.guard import WILDCARD_HOSTS, ConnectionGuard, guarded
from viewer.mdsafe import md_code, md_text, safe_markdown
from viewer.scenes_table import ALL, SORTS, THRESHOLDS, ScenesTable, TableQuery, histogram, merge_rows, page_markdown
from viewer.scenes_table import pooled, step_series, summary_markdown

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")

PREDICTION_CACHE = 128
SESSION_RECORDING_MAX_MB = 200  # default cap of one session recording (--session-recording-max-mb)
SESSION_QUEUE = 64  # predictions waiting to be logged; more are dropped (and counted)
DRAWING_CACHE = 32
TABLE_PAGE_SIZE = 20
TABLE_SELECTOR = SelectorSettings(6, 8, 6)  # the scenes table scores at the benchmark sizes
TABLE_REFRESH_S = 0.4  # a tab redraws its table at most this often while the fill runs
CAMERA_FOV_RAD = np.deg2rad(24.0)
PLAY_HZ = 10.0  # Play steps the drawn frame this often (the data's rate: real time)


def _quiet(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` with viser's banner prints swallowed."""
    with contextlib.redirect_stdout(io.StringIO()):
        return fn()


def _record_module():
    try:
        from pih import record  # another engineer's module: SceneRecorder, record_prediction_file
    except ImportError:
        return None
    return record


# ------------------------------------------------------------------------------ session recording


class SessionRecorder:
    """Logs new predictions to ``record_dir/session_<ts>.rrd`` on an ``edit`` timeline.

    One worker thread owns the pih.record.SceneRecorder (Rerun's time is per thread), so
    logging never delays the UI; ``log`` only enqueues (never blocks) and takes the counter lock.

    Bounded: the queue holds ``max_queue`` predictions (more are dropped and counted in
    ``dropped``), and when the file reaches ``max_bytes`` the recording is closed (complete, with
    its footer) and later predictions are counted in ``skipped``; ``note`` then says so (the UI
    shows it).
    """

    def __init__(self, path: Path, max_bytes: int = SESSION_RECORDING_MAX_MB * 2**20,
                 max_queue: int = SESSION_QUEUE) -> None:
        self.path = path
        self.max_bytes = int(max_bytes)
        self.error: str | None = None
        self.note = ""
        self.count = 0
        self.logged = 0
        self.dropped = 0  # queue full
        self.skipped = 0  # after the size cap stopped the recording
        self.stopped = False
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self._closing = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pih-session-recorder", daemon=True)
        self._thread.start()
        self._ready.wait(30)

    def _size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def _run(self) -> None:
        rec = None
        try:
            mod = _record_module()
            if mod is None:
                raise PiHError("pih.record is not available")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            rec = mod.SceneRecorder(self.path, app_id="pih")
        except Exception as e:  # noqa: BLE001 - recording must never take the viewer down
            self.error = one_line(e)
        self._ready.set()
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    break
                if rec is None:
                    continue
                if self.stopped:
                    with self._lock:
                        self.skipped += 1
                    continue
                pred, index, label, compare = item
                try:
                    rec.log_prediction(pred, index, label, compare)
                    self.logged += 1
                    rec.flush()
                except Exception as e:  # noqa: BLE001
                    self.error = one_line(e)
                if self._size() >= self.max_bytes:
                    self._stop(rec)
            finally:
                self._queue.task_done()
        if rec is not None:
            try:
                rec.close()
            except Exception as e:  # noqa: BLE001
                self.error = one_line(e)

    def _stop(self, rec) -> None:
        """The size cap is reached: close the file (complete) and log nothing more."""
        try:
            rec.close()
        except Exception as e:  # noqa: BLE001
            self.error = one_line(e)
        self.stopped = True
        self.note = (f"session recording stopped at its {self.max_bytes / 2**20:.0f} MB cap after {self.logged} "
                     f"predictions (file complete: {self.path}); raise it with --session-recording-max-mb")

    def log(self, pred: Prediction, label: str, compare: Prediction | None) -> int | None:
        """Queue one new prediction; its edit index, or None if it was not queued (queue full,
        recording stopped or closing)."""
        with self._lock:
            if self.stopped or self._closing.is_set():
                self.skipped += 1
                return None
            index = self.count
            try:
                self._queue.put_nowait((pred, index, label, compare))
            except queue.Full:
                self.dropped += 1
                self.note = (f"session recording: {self.dropped} prediction{'s' if self.dropped != 1 else ''} "
                             "not logged (the recorder fell behind)")
                return None
            self.count += 1
        return index

    def flush(self, timeout: float = 30.0) -> None:
        """Wait until everything queued so far has been logged (tests)."""
        t_end = time.monotonic() + timeout
        while self._queue.unfinished_tasks and time.monotonic() < t_end:
            time.sleep(0.02)

    def close(self, timeout: float = 60.0) -> None:
        """Log what is queued, then write the footer; safe to call twice."""
        with self._lock:
            if self._closing.is_set():
                return
            self._closing.set()
        self._queue.put(None)  # blocks while full: the worker drains it
        self._thread.join(timeout)


# ------------------------------------------------------------------------------ the app


class ViewerApp:
    """The viewer server: scenes, models, and one ClientSession per browser tab.

    ``start()`` binds the server (``port=0`` picks a free one; see ``port``), ``stop()`` shuts
    it down. ``sessions`` maps client ids to sessions; ``wait_for_session`` helps tests.
    """

    def __init__(self, scenes_dir: Path | str, checkpoint: Path | str | None = None,
                 compare_checkpoint: Path | str | None = None, host: str = "127.0.0.1", port: int = 8080,
                 record_dir: Path | str = "recordings", session_recording: bool = True,
                 torch_threads: int | None = 1, session_recording_max_mb: float = SESSION_RECORDING_MAX_MB,
                 scenes_table: bool = True, results_cache: Path | str | None | bool = None,
                 table_page_size: int = TABLE_PAGE_SIZE) -> None:
        self.catalog = SceneCatalog(scenes_dir)
        # Batch-1 inference is a few ms of small matmuls: one intra-op thread is as fast and,
        # on a busy 2-core machine, avoids OpenMP spin-waits that turned 15 ms into 500 ms.
        self.torch_threads = torch_threads
        self._saved_threads: int | None = None
        # Wrong-kind or corrupt checkpoints raise CheckpointError (one line) here, at start-up.
        self.predictor = Predictor.from_checkpoint(checkpoint)
        self.model_desc = f"{self.predictor.name} ({Path(checkpoint).name if checkpoint else 'bundled'})"
        self.compare_predictor: Predictor | None = None
        self.compare_note = ""
        if compare_checkpoint is not None:
            self.compare_predictor = Predictor.from_checkpoint(compare_checkpoint)
        else:
            try:
                self.compare_predictor = Predictor.from_checkpoint(None, variant="road_only")
            except CheckpointError as e:
                if "missing" not in str(e):
                    raise
                self.compare_note = f"compare mode off: {e}"
        self.host, self.port = host, port
        self.record_dir = Path(record_dir)
        self.session_recording = session_recording
        self.session_recording_max_mb = float(session_recording_max_mb)
        self.future_steps = self.predictor.feature_config.future_steps
        self.obs_steps = self.predictor.feature_config.obs_steps
        self.model_lock = threading.Lock()
        self._cache_lock = threading.Lock()
        self._pred_cache: OrderedDict[tuple, Prediction] = OrderedDict()
        self._drawings: OrderedDict[tuple, draw.SceneDrawing] = OrderedDict()
        self._drawing_locks: dict[tuple, threading.Lock] = {}
        self.sessions: dict[int, ClientSession] = {}
        self._sessions_lock = threading.Lock()
        self._session_event = threading.Condition(self._sessions_lock)
        self.server = None
        self.guard: ConnectionGuard | None = None
        self.recorder: SessionRecorder | None = None
        self.recorder_note = ""
        self.share_requests_refused = 0
        self.results_cache = results_cache
        self.table_page_size = int(table_page_size)
        self.table: ScenesTable | None = self._make_table() if scenes_table else None

    # ------------------------------------------------------------------ the scenes table (whole dataset)

    def _make_table(self) -> ScenesTable:
        """The table of every catalog entry with both models' metrics (pih.results rows at the
        benchmark selector sizes), read from the results cache or filled in the background."""
        from pih import results

        entries = [(i, e.name, e.error or "") for i, e in enumerate(self.catalog.entries)]
        todo = [i for i, _, err in entries if not err]
        raw: dict[tuple[str, int], dict] = {}
        models = [("main", self.predictor)] + ([("cmp", self.compare_predictor)] if self.compare_predictor else [])

        def scorer(indices: list[int]) -> list[dict]:
            items = []
            for i in indices:
                path = str(self.catalog.entries[i].path)
                try:
                    items.append((path, self.catalog.scene(i)))
                except PiHError as e:
                    items.append((path, str(e)))
            out = {}
            for tag, m in models:
                out[tag] = results.score_scenes(items, m, sel=TABLE_SELECTOR)
                for i, r in zip(indices, out[tag]):
                    raw[(tag, i)] = r
            return [merge_rows(a, b) for a, b in zip(out["main"], out.get("cmp", [None] * len(indices)))]

        store = None if self.results_cache is False else results.ResultsCache(self.results_cache or None)
        paths = [str(self.catalog.entries[i].path) for i in todo]

        def keys() -> dict[str, str]:
            return {tag: results.cache_key(paths, m, 0.0, 0, TABLE_SELECTOR) for tag, m in models}

        def load() -> list[dict] | None:
            if store is None or not paths:
                return None
            got = {tag: store.get(k) for tag, k in keys().items()}
            if any(v is None or [r["path"] for r in v] != paths for v in got.values()):
                return None
            return [merge_rows(a, b) for a, b in zip(got["main"], got.get("cmp", [None] * len(paths)))]

        def save(_rows: list[dict]) -> None:
            if store is None:
                return
            for tag, k in keys().items():
                store.put(k, [raw[(tag, i)] for i in todo])

        return ScenesTable(entries, scorer, load=load, save=save, chunk=4)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "ViewerApp":
        import viser
        from viser import _messages

        if self.torch_threads:
            import torch

            self._saved_threads = torch.get_num_threads()
            torch.set_num_threads(self.torch_threads)
        if self.session_recording:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            self.recorder = SessionRecorder(self.record_dir / f"session_{stamp}.rrd",
                                            max_bytes=int(self.session_recording_max_mb * 2**20))
            if self.recorder.error:
                self.recorder_note = f"session recording off: {self.recorder.error}"
        self.guard = ConnectionGuard(self.host)
        try:
            with guarded(self.guard):
                server = _quiet(lambda: viser.ViserServer(host=self.host, port=self.port, label="PiH viewer",
                                                          verbose=False))
                self.server = server
        except RuntimeError:
            if self.server is not None:
                _quiet(self.server.stop)
                self.server = None
            raise
        self.port = server.get_port()
        self.guard.port = self.port
        self._disable_sharing(server, _messages)
        server.gui.configure_theme(show_share_button=False, control_width="large", show_logo=False,
                                   brand_color=(22, 120, 72))
        server.scene.set_up_direction("+z")
        server.initial_camera.up = (0.0, 1.0, 0.0)
        server.initial_camera.position = (0.0, 0.0, 200.0)
        server.initial_camera.look_at = (0.0, 0.0, 0.0)
        server.initial_camera.fov = float(CAMERA_FOV_RAD)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        if self.table is not None:
            self.table.start()
        return self

    def _disable_sharing(self, server, _messages) -> None:
        """No public share tunnel: hide the button (theme) and refuse the request server-side."""
        ws = server._websock_server

        def refuse(client_id, msg) -> None:
            self.share_requests_refused += 1

        for cls in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
            if cls in ws._incoming_handlers:
                ws.unregister_handler(cls)
            ws.register_handler(cls, refuse)

        def no_share(*args, **kwargs):
            self.share_requests_refused += 1
            return None

        server.request_share_url = no_share  # also covers direct calls from Python

    def stop(self) -> None:
        for s in list(self.sessions.values()):
            s.closed = True
        if self.table is not None:
            self.table.stop()
        if self.server is not None:
            _quiet(self.server.stop)
            self.server = None
        if self.recorder is not None:
            self.recorder.close()
        if self._saved_threads is not None:
            import torch

            torch.set_num_threads(self._saved_threads)
            self._saved_threads = None

    @property
    def url(self) -> str:
        """The page's URL with this run's token: usable as is (a wildcard bind shows 127.0.0.1)."""
        host = "127.0.0.1" if self.host in WILDCARD_HOSTS else self.host
        host = f"[{host}]" if ":" in host else host
        token = f"?token={self.guard.token}" if self.guard is not None else ""
        return f"http://{host}:{self.port}/{token}"

    def banner(self) -> str:
        cmp = f", compare {self.compare_predictor.name}" if self.compare_predictor else ""
        broken = sum(1 for e in self.catalog.entries if e.error)
        bad = f", {broken} unreadable" if broken else ""
        rec = f", session recording {self.recorder.path}" if self.recorder and not self.recorder.error else ""
        return (f"PiH viewer on {self.url} ({len(self.catalog)} scenes{bad}, model {self.model_desc}{cmp}{rec})")

    def _on_connect(self, client) -> None:
        try:
            session = ClientSession(self, client)
        except Exception as e:  # noqa: BLE001 - one broken tab must not break the server
            client.gui.add_markdown(f"⚠ **viewer error:** {md_text(one_line(e))}")
            raise
        with self._session_event:
            self.sessions[client.client_id] = session
            self._session_event.notify_all()

    async def _on_disconnect(self, client) -> None:
        # Async: runs on viser's event loop, so a tab closing while the server shuts down
        # never needs the (already shut) thread pool. It only pops a dict entry.
        with self._session_event:
            s = self.sessions.pop(client.client_id, None)
        if s is not None:
            s.closed = True

    def wait_for_session(self, timeout: float = 30.0, client_id: int | None = None,
                         exclude: set[int] | frozenset[int] = frozenset()) -> "ClientSession":
        """The newest ready session (of ``client_id``, or not in ``exclude``), waiting for it."""
        t_end = time.monotonic() + timeout
        with self._session_event:
            while True:
                ready = [s for cid, s in self.sessions.items()
                         if (client_id is None or cid == client_id) and cid not in exclude and s.ready]
                if ready:
                    return ready[-1]
                left = t_end - time.monotonic()
                if left <= 0:
                    raise TimeoutError("no viewer session connected")
                self._session_event.wait(min(left, 0.1))

    # ------------------------------------------------------------------ shared, locked

    def _drawing_key(self, index: int) -> tuple:
        """Identity of scene ``index`` on disk: its folder and the (name, mtime, size) of its files,
        so a drawing is reused by every tab (and after the catalog re-reads the scene) until the
        files change."""
        path = self.catalog.entries[index].path
        try:
            files = tuple(sorted((f.name, st.st_mtime_ns, st.st_size) for f in path.iterdir()
                                 if f.is_file() for st in [f.stat()]))
        except OSError:
            files = ()
        return (str(path), files)

    def build_drawing(self, scene: Scene) -> draw.SceneDrawing:
        return draw.SceneDrawing(scene, self.obs_steps, self.future_steps)

    def drawing(self, index: int, scene: Scene) -> draw.SceneDrawing:
        """The static drawing of scene ``index``, computed once for all tabs: an LRU of
        DRAWING_CACHE entries; a per-scene lock makes two tabs that open it at once wait for
        one computation."""
        key = self._drawing_key(index)
        with self._cache_lock:
            d = self._drawings.get(key)
            if d is not None:
                self._drawings.move_to_end(key)
                return d
            lock = self._drawing_locks.setdefault(key, threading.Lock())
        with lock:
            with self._cache_lock:
                d = self._drawings.get(key)
                if d is not None:
                    self._drawings.move_to_end(key)
                    return d
            try:
                d = self.build_drawing(scene)
            except BaseException:
                with self._cache_lock:
                    self._drawing_locks.pop(key, None)
                raise
            with self._cache_lock:  # stored and unlocked in one step: a later tab finds one or the other
                self._drawings[key] = d
                self._drawing_locks.pop(key, None)
                while len(self._drawings) > DRAWING_CACHE:
                    self._drawings.popitem(last=False)
        return d

    def clear_prediction_cache(self) -> None:
        with self._cache_lock:
            self._pred_cache.clear()

    def predict(self, predictor: Predictor, key: tuple, scene: Scene, sel: SelectorSettings) -> tuple[Prediction, bool]:
        """(prediction, cache hit) of ``scene`` — cached on (model, scene, dropped set, target,
        current step, sizes): ``key`` is (index, dropped, target row, current step). A target
        without a full ground-truth future is predicted without one (no metrics)."""
        full_key = (id(predictor),) + key + (sel,)
        with self._cache_lock:
            p = self._pred_cache.get(full_key)
            if p is not None:
                self._pred_cache.move_to_end(full_key)
                return p, True
        with self.model_lock:
            if has_full_future(scene, self.future_steps):
                p = predictor.predict(scene, sel)
            else:
                p = predictor.predict(scene, sel, with_future=False)
        with self._cache_lock:
            self._pred_cache[full_key] = p
            while len(self._pred_cache) > PREDICTION_CACHE:
                self._pred_cache.popitem(last=False)
        return p, False


# ------------------------------------------------------------------------------ one browser tab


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
    return int(scene.agents.valid[agent, max(0, step + 1 - window): step + 1].sum())


def multi_mode_key(metrics: dict) -> str:
    """The "K<k>" block of a scene_metrics summary for the K the selector produced (K6 by default)."""
    keys = [k for k in metrics if k.startswith("K") and k[1:].isdigit()]
    multi = [k for k in keys if k != "K1"]
    return multi[0] if multi else "K1"


def _same_spec(a: draw.NodeSpec | None, b: draw.NodeSpec) -> bool:
    if a is None or a.kind != b.kind or a.args.keys() != b.args.keys():
        return False
    for k, v in a.args.items():
        w = b.args[k]
        if isinstance(v, np.ndarray) or isinstance(w, np.ndarray):
            if not (isinstance(v, np.ndarray) and isinstance(w, np.ndarray) and v.shape == w.shape
                    and v.dtype == w.dtype and np.array_equal(v, w)):
                return False
        elif v != w:
            return False
    return True


def _fmt(v: float | None, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


class ClientSession:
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
        self.nodes: dict[str, Any] = {}
        self._specs: dict[str, draw.NodeSpec] = {}
        self._layer_nodes: dict[str, list[str]] = {}
        self._layer_keys: dict[str, Any] = {}
        self.timings: list[UpdateTiming] = []
        self.last_click: dict | None = None
        self.robustness: dict | None = None
        self.last_record: Path | None = None
        self.updates = 0
        self.table_query = TableQuery(page_size=app.table_page_size)
        self.table_page = None  # the TablePage shown (its rows back the open buttons)
        self._table_lock = threading.Lock()
        self._table_shown_at = 0.0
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

    # ------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        gui = self.client.gui
        cat = self.app.catalog
        self.g_status = gui.add_markdown("**PiH viewer** — loading…", order=0)
        with gui.add_folder("Timing", order=0.5):
            self.g_timing = gui.add_markdown("")
        if self.app.table is not None:
            self._build_table_gui(gui)
        with gui.add_folder("Scene", order=1):
            self.g_scene = gui.add_dropdown("Scene", cat.labels, initial_value=cat.labels[0])
            self.g_prevnext = gui.add_button_group("Browse", ["◀ Previous", "Next ▶"])
            self.g_desc = gui.add_markdown("")
            self.g_open_path = gui.add_text("Open folder", "", hint="A scenario folder under the scenes folder "
                                            "(relative or absolute); anything outside it is refused.")
            self.g_open = gui.add_button("Open")
            self.g_target = gui.add_dropdown("Target", ("—",), initial_value="—",
                                             hint="The agent to predict: agents valid at the current step with >= 2 "
                                             "observed steps (★ scored / to predict). Clicking an agent's box in the "
                                             "view also picks it.")
        with gui.add_folder("Time", order=1.5):
            self.g_frame = gui.add_slider("Frame", 0, 1, 1, 0, hint="The step drawn (agents, history, ground-truth "
                                          "future); the prediction stays until 'Predict from here'.")
            self.g_play = gui.add_button("▶ Play")
            self.g_time_md = gui.add_markdown("")
            self.g_here = gui.add_button("Predict from here", hint="Re-run the model with the current step moved "
                                         "to this frame (needs the model's 2 s of history).")
            self.g_back = gui.add_button("Back to the scene's own current step")
            self.g_time_note = gui.add_markdown("")
        with gui.add_folder("Map edits", order=2):
            gui.add_markdown("Click a lane to drop it; click a dashed red lane to restore it.")
            self.g_rate = gui.add_slider("Drop rate %", 0, 10, 1, 0, hint="Map-drop protocol: lanes within 5 m of "
                                         "the ground-truth future, round(rate · lanes) of them.")
            self.g_seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.g_reset = gui.add_button("Reset map")
            self.g_edits = gui.add_markdown("No lane dropped.")
        with gui.add_folder("Model", order=3):
            self.g_paths = gui.add_slider("L̄ paths", 1, 16, 1, self.sel.num_paths)
            self.g_goals = gui.add_slider("M̄ goals / path", 1, 30, 1, self.sel.num_goals)
            self.g_modes = gui.add_slider("K modes", 1, 12, 1, self.sel.num_modes)
            cmp_name = self.app.compare_predictor.name if self.app.compare_predictor else "—"
            self.g_compare = gui.add_checkbox(f"Compare with {cmp_name} (orange)", False,
                                              disabled=self.app.compare_predictor is None,
                                              hint=self.app.compare_note or "Full PiH is green, the compared model orange.")
            self.g_model = gui.add_markdown(self._model_md())
        with gui.add_folder("Metrics", order=4):
            self.g_metrics = gui.add_markdown("")
        with gui.add_folder("Layers", order=5):
            self.g_layers = {}
            for lay in LAYERS:  # one checkbox per layer of the registry
                self.g_layers[lay.key] = gui.add_checkbox(lay.label, lay.default)
        with gui.add_folder("Robustness", order=6, expand_by_default=False):
            self.g_robust_btn = gui.add_button("Compute minADE/minFDE vs drop rate")
            self.g_robust_md = gui.add_markdown("This scene, both models, drop rates 0–10 % (current seed).")
            self.g_robust_folder = gui.add_folder("Plot")
            self.g_robust_plot = None
        with gui.add_folder("Record", order=7, expand_by_default=False):
            self.g_record = gui.add_button("Record scene + edits (.rrd)")
            rec = self.app.recorder
            note = (f"Session recording: {md_code(rec.path)}" if rec and not rec.error else
                    md_text(self.app.recorder_note or "Session recording: off"))
            self.g_record_md = gui.add_markdown(note)

        self.g_scene.on_update(lambda e: self._on_scene_dropdown())
        self.g_prevnext.on_click(lambda e: self._on_prevnext())
        self.g_open.on_click(lambda e: self._on_open())
        for key, h in self.g_layers.items():
            h.on_update(lambda e, k=key: self.set_layer(k, bool(self.g_layers[k].value)))
        for h in (self.g_paths, self.g_goals, self.g_modes):
            h.on_update(lambda e: self._on_selector())
        self.g_compare.on_update(lambda e: self.set_compare(bool(self.g_compare.value)))
        self.g_rate.on_update(lambda e: self._on_rate())
        self.g_seed.on_update(lambda e: self._on_rate())
        self.g_reset.on_click(lambda e: self.reset())
        self.g_robust_btn.on_click(lambda e: self.compute_robustness())
        self.g_record.on_click(lambda e: self.record())
        self.g_target.on_update(lambda e: self._on_target_dropdown())
        self.g_frame.on_update(lambda e: self._on_frame_slider())
        self.g_play.on_click(lambda e: self.set_playing(not self.playing))
        self.g_here.on_click(lambda e: self.predict_from_here())
        self.g_back.on_click(lambda e: self.back_to_own_step())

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
            self.g_tbl_pages = gui.add_button_group("Page", ["◀ Prev page", "Next page ▶"])
            self.g_tbl_info = gui.add_markdown("")
            self.g_tbl_md = gui.add_markdown("")
            self.g_tbl_open = []
            for k in range(self.table_query.page_size):
                b = gui.add_button(f"open #{k + 1}", visible=False)
                b.on_click(lambda e, k=k: self.open_table_row(k))
                self.g_tbl_open.append(b)
        for h in (self.g_tbl_sort, self.g_tbl_reverse, self.g_tbl_text, self.g_tbl_behaviour, self.g_tbl_city,
                  self.g_tbl_type, self.g_tbl_thr_on, self.g_tbl_thr):
            h.on_update(lambda e: self._on_table_controls())
        self.g_tbl_pages.on_click(lambda e: self.table_page_step(-1 if str(self.g_tbl_pages.value).startswith("◀") else 1))

    def _bind_clicks(self) -> None:
        @self.client.scene.on_click()
        def _(event) -> None:
            self.on_scene_click(event.ray_origin, event.ray_direction)

    def _model_md(self) -> str:
        lines = [f"Model: **{md_text(self.app.model_desc)}**"]  # the checkpoint's file name
        if self.app.compare_predictor:
            lines.append(f"Compare: **{md_text(self.app.compare_predictor.name)}**")
        elif self.app.compare_note:
            lines.append(md_text(self.app.compare_note))
        return "  \n".join(lines)

    @property
    def _suspend(self) -> bool:
        """True while this thread sets GUI values itself (their on_update echoes are ignored)."""
        return getattr(self._tls, "suspend", 0) > 0

    @contextlib.contextmanager
    def _suspended(self):
        self._tls.suspend = getattr(self._tls, "suspend", 0) + 1
        try:
            yield
        finally:
            self._tls.suspend -= 1

    def _set_status(self, text: str) -> None:
        self.g_status.content = text

    # ------------------------------------------------------------------ UI callbacks

    def _on_scene_dropdown(self) -> None:
        if self._suspend:
            return
        t0 = time.perf_counter()
        i = self.app.catalog.index_of_label(str(self.g_scene.value))
        if i is None:
            self._refuse(f"{self.g_scene.value!r} is not a listed scene")
            return
        self.select(i, t0=t0, reason="select scene")

    def _on_prevnext(self) -> None:
        t0 = time.perf_counter()
        direction = -1 if str(self.g_prevnext.value).startswith("◀") else 1
        self.step(direction, t0=t0)

    def _on_open(self) -> None:
        t0 = time.perf_counter()
        self.open_path(str(self.g_open_path.value), t0=t0)

    def _on_selector(self) -> None:
        if self._suspend:
            return
        t0 = time.perf_counter()
        self.set_selector(int(self.g_paths.value), int(self.g_goals.value), int(self.g_modes.value), t0=t0)

    def _on_rate(self) -> None:
        if self._suspend:
            return
        t0 = time.perf_counter()
        try:
            seed = int(self.g_seed.value)
        except (TypeError, ValueError):
            seed = 0
        self.set_drop_rate(int(self.g_rate.value), seed, t0=t0)

    def _refuse(self, msg: str) -> None:
        self.message = f"⚠ {md_text(msg)}"  # messages quote paths and names from the user / data
        self._set_status(self._status_md())

    # ------------------------------------------------------------------ actions (public API, tests drive these too)
    #
    # Locking: ``self.lock`` guards the session state and is held only briefly (never while
    # predicting); ``self._draw_lock`` serialises predict + redraw. An action mutates the
    # state under ``self.lock``, releases it, then calls ``update`` (never with the lock held).

    def select(self, index: int, t0: float | None = None, reason: str = "select scene") -> bool:
        """Show scene ``index``; an unreadable one shows its error and the current scene stays."""
        t0 = time.perf_counter() if t0 is None else t0
        cat = self.app.catalog
        try:
            scene = cat.scene(index)
        except PiHError as e:
            with self.lock:
                self._refresh_labels()
                self._refuse(f"skipped unreadable scene: {e}")
                self._show_index(self.index)
            return False
        try:
            drawing = self.app.drawing(index, scene)
        except Exception as e:  # noqa: BLE001 - odd map geometry must not take the tab down
            with self.lock:
                self._refuse(f"cannot draw {cat.entries[index].name}: {one_line(e)}")
                self._show_index(self.index)
            return False
        self.set_playing(False)
        with self.lock:
            self.index = index
            self.base = scene
            self.scene = scene
            self.target, self.pred_step, self.frame = scene.focal_index, scene.current_step, scene.current_step
            self.time_note = ""
            self.drawing = drawing
            self.manual_dropped.clear()
            self.manual_restored.clear()
            self.protocol_dropped = self._protocol_ids()
            self._refresh_time_gui(slider_range=True)
            self.robustness = None
            self.message = ""
            self._show_index(index)
            e = cat.entries[index]
            # Titles, descriptions, ids and names come from the data: no images, no HTML (mdsafe).
            desc = [f"**{md_text(e.title)}**" if e.title else f"**{md_code(scene.scenario_id)}**"]
            if e.description or scene.description:
                desc.append(safe_markdown(e.description or scene.description))
            desc.append(f"{md_code(e.name)} · {scene.agents.num_agents} agents · {scene.lanes.num_lanes} lanes · "
                        f"city {md_text(scene.city or '–')}")
            if drawing.notes:
                desc.append("⚠ large map, drawing limited: " + "; ".join(drawing.notes) + " (the model sees all of it)")
            self.g_desc.content = "  \n".join(desc)
            self.g_robust_md.content = "This scene, both models, drop rates 0–10 % (current seed)."
            self._aim_camera()
        self.update(t0, reason)
        return True

    def _show_index(self, index: int | None) -> None:
        if index is None:
            return
        label = self.app.catalog.entries[index].label
        if self.g_scene.value != label:
            with self._suspended():
                self.g_scene.value = label

    def _refresh_labels(self) -> None:
        labels = tuple(self.app.catalog.labels)
        if tuple(self.g_scene.options) != labels:
            with self._suspended():
                self.g_scene.options = labels

    def step(self, direction: int, t0: float | None = None) -> None:
        """Previous (-1) / next (+1) readable scene; unreadable ones are skipped."""
        cat = self.app.catalog
        j = cat.step(self.index, direction) if self.index is not None else cat.first_readable()
        with self.lock:
            self._refresh_labels()
        if j is not None:
            self.select(j, t0=t0, reason="next scene" if direction > 0 else "previous scene")

    def open_path(self, path: str, t0: float | None = None) -> bool:
        """Open a scene folder named by a path from the UI (only folders under the scenes folder)."""
        try:
            i = self.app.catalog.resolve(path)
        except PiHError as e:
            with self.lock:
                self._refuse(str(e))
            return False
        return self.select(i, t0=t0, reason=f"open {path}")

    def set_layer(self, key: str, on: bool) -> None:
        with self.lock:
            if key not in self.layers or self.layers[key] == on:
                return
            self.layers[key] = on
            if self.g_layers[key].value != on:
                with self._suspended():
                    self.g_layers[key].value = on
        self.redraw()

    def set_selector(self, num_paths: int, num_goals: int, num_modes: int, t0: float | None = None) -> None:
        with self.lock:
            sel = SelectorSettings(int(np.clip(num_paths, 1, 16)), int(np.clip(num_goals, 1, 30)),
                                   int(np.clip(num_modes, 1, 12)))
            if sel == self.sel:
                return
            self.sel = sel
            with self._suspended():
                self.g_paths.value, self.g_goals.value, self.g_modes.value = sel.num_paths, sel.num_goals, sel.num_modes
        self.update(t0, f"L̄={sel.num_paths} M̄={sel.num_goals} K={sel.num_modes}")

    def set_compare(self, on: bool, t0: float | None = None) -> None:
        with self.lock:
            on = bool(on) and self.app.compare_predictor is not None
            if on == self.compare:
                return
            self.compare = on
            if self.g_compare.value != on:
                with self._suspended():
                    self.g_compare.value = on
        self.update(t0, "compare on" if on else "compare off")

    @property
    def dropped(self) -> frozenset[int]:
        """The lanes removed from the predictor's scene: protocol drops (minus restored ones)
        plus lanes dropped by clicking."""
        with self.lock:
            return frozenset((self.protocol_dropped - self.manual_restored) | self.manual_dropped)

    def toggle_lane(self, lane_id: int, t0: float | None = None) -> bool:
        """Drop ``lane_id`` (or restore it if dropped); returns True if it is dropped now."""
        with self.lock:
            if self.base is None:
                return False
            lane_id = int(lane_id)
            if lane_id not in self.base.lanes.index_by_id:
                self._refuse(f"lane {lane_id} is not in this scene")
                return False
            if lane_id in self.dropped:
                if lane_id in self.manual_dropped:
                    self.manual_dropped.discard(lane_id)
                else:
                    self.manual_restored.add(lane_id)
                now = False
            else:
                if lane_id in self.manual_restored:
                    self.manual_restored.discard(lane_id)
                else:
                    self.manual_dropped.add(lane_id)
                now = True
            self.message = f"Lane {lane_id} {'dropped' if now else 'restored'}."
        self.update(t0, f"{'drop' if now else 'restore'} lane {lane_id}")
        return now

    def on_scene_click(self, ray_origin, ray_direction, t0: float | None = None) -> int | None:
        """A click in the 3-D view: intersect the ray with the ground (z = 0); inside another
        agent's box (as drawn at the current frame) it picks that agent as the target, else it
        toggles the nearest lane."""
        t0 = time.perf_counter() if t0 is None else t0
        with self.lock:
            if self.drawing is None or ray_origin is None or ray_direction is None:
                return None
            o = np.asarray(ray_origin, dtype=np.float64)
            d = np.asarray(ray_direction, dtype=np.float64)
            if abs(d[2]) < 1e-9 or -o[2] / d[2] <= 0:
                return None
            p = o + (-o[2] / d[2]) * d
            agent = self.drawing.agent_at(p[:2], self.frame)
            if agent is not None and agent != self.target:
                self.last_click = {"xy": p[:2].tolist(), "lane": None, "agent": agent}
            else:
                agent = None
        if agent is not None:
            self.set_target(agent, t0=t0, reason="click on agent")
            return None
        with self.lock:
            lane = self.drawing.nearest_lane(p[:2])
            self.last_click = {"xy": p[:2].tolist(), "lane": lane}
            if lane is None:
                self.message = f"No lane within 4 m of the click at ({p[0]:.1f}, {p[1]:.1f})."
                self._set_status(self._status_md())
                return None
        self.toggle_lane(lane, t0=t0)
        return lane

    def set_drop_rate(self, rate_pct: int, seed: int, t0: float | None = None) -> None:
        with self.lock:
            rate_pct = int(np.clip(rate_pct, 0, 10))
            seed = int(max(seed, 0))
            if (rate_pct, seed) == (self.drop_rate_pct, self.seed):
                return
            self.drop_rate_pct, self.seed = rate_pct, seed
            with self._suspended():
                if self.g_rate.value != rate_pct:
                    self.g_rate.value = rate_pct
                if self.g_seed.value != seed:
                    self.g_seed.value = seed
            self.protocol_dropped = self._protocol_ids()
            self.manual_restored &= self.protocol_dropped
        self.update(t0, f"drop rate {rate_pct} % seed {seed}")

    def _protocol_ids(self) -> set[int]:
        """The map-drop protocol's lanes: near the ground-truth future of the current target."""
        if self.scene is None or self.drop_rate_pct == 0:
            return set()
        ids = map_drop_lane_ids(self.scene, self.drop_rate_pct / 100.0, self.seed, future_len=self.app.future_steps)
        return {int(i) for i in ids}

    def reset(self, t0: float | None = None) -> None:
        with self.lock:
            self.manual_dropped.clear()
            self.manual_restored.clear()
            self.drop_rate_pct = 0
            with self._suspended():
                self.g_rate.value = 0
            self.protocol_dropped = set()
            self.message = "Map reset."
        self.update(t0, "reset map")

    # ------------------------------------------------------------------ target agent and time

    def _on_target_dropdown(self) -> None:
        if self._suspend:
            return
        t0 = time.perf_counter()
        agent = self._target_labels.get(str(self.g_target.value))
        if agent is None:
            self._refuse(f"{self.g_target.value!r} is not an agent of this scene")
            return
        self.set_target(agent, t0=t0)

    def _on_frame_slider(self) -> None:
        if self._suspend:
            return
        try:
            self.set_frame(int(self.g_frame.value))
        except (TypeError, ValueError):
            pass

    def _target_problem(self, agent: int, step: int) -> str | None:
        """Why ``agent`` cannot be the target at current step ``step`` (None: it can)."""
        base = self.base
        ag = base.agents
        tid = str(ag.track_id[agent])
        if not ag.valid[agent, step]:
            return f"agent {tid} is not valid at step {step}: it cannot be the target there"
        n = observed_steps(base, agent, step, self.app.obs_steps)
        if n < 2:
            return f"agent {tid} has {n} observed step{'s' if n != 1 else ''} up to step {step}: a target needs 2"
        return None

    def _target_desc(self, agent: int | None = None) -> str:
        agent = self.target if agent is None else agent
        ag = self.base.agents
        return f"{md_code(ag.track_id[agent])} ({md_text(str(ag.object_type[agent]))})"

    def _target_choices(self) -> list[tuple[str, int]]:
        """(label, agent row) of the agents that may be the target at the current step: the
        scene's focal first, then scored / to-predict agents, then the rest, nearest first."""
        base, step = self.base, self.pred_step
        ag = base.agents
        ttp = {str(t) for t in (base.extras.get("tracks_to_predict") or [])}
        here = ag.position_m[self.target if self.target is not None else base.focal_index, step]
        out = []
        for a in range(ag.num_agents):
            if a != self.target and self._target_problem(a, step) is not None:
                continue  # (the target itself is always listed, so the dropdown can show it)
            tid = str(ag.track_id[a])
            focal = a == base.focal_index
            marks = []
            if focal:
                marks.append("focal")
            if int(ag.object_category[a]) == CATEGORY_SCORED:
                marks.append("★ scored")
            if tid in ttp:
                marks.append("★ to predict")
            label = f"{tid} · {ag.object_type[a]}" + (f" · {', '.join(marks)}" if marks else "")
            rank = 0 if focal else 1 if marks else 2
            out.append((rank, float(np.linalg.norm(ag.position_m[a, step] - here)), label, a))
        out.sort(key=lambda r: r[:2])
        return [(label, a) for _, _, label, a in out]

    def _refresh_time_gui(self, slider_range: bool = False) -> None:
        """Target dropdown, frame slider and time notes from the state (``self.lock`` held)."""
        if self.base is None:
            return
        choices = self._target_choices()
        self._target_labels = {label: a for label, a in choices}
        current = next((label for label, a in choices if a == self.target), None)
        with self._suspended():
            opts = tuple(label for label, _ in choices) or ("—",)
            if tuple(self.g_target.options) != opts:
                self.g_target.options = opts
            if current is not None and self.g_target.value != current:
                self.g_target.value = current
            if slider_range and self.g_frame.max != self.base.num_timesteps - 1:
                self.g_frame.max = self.base.num_timesteps - 1
            if self.g_frame.value != self.frame:
                self.g_frame.value = self.frame
        self.g_time_md.content = self._time_md()
        self.g_time_note.content = self.time_note

    def _time_md(self) -> str:
        base, f, step = self.base, self.frame, self.pred_step
        dt = (f - step) / 10.0
        rel = "the current step" if f == step else f"{dt:+.1f} s from the current step"
        own = "" if step == base.current_step else f" (moved from the scene's own {base.current_step})"
        return (f"Frame **{f}** of 0–{base.num_timesteps - 1} · {rel}  \n"
                f"Prediction from step **{step}**{own}; target {self._target_desc()}")

    def _time_refuse(self, msg: str) -> None:
        self.time_note = f"⚠ {md_text(msg)}"
        self.g_time_note.content = self.time_note

    def set_target(self, agent: int, t0: float | None = None, reason: str | None = None) -> bool:
        """Predict agent row ``agent`` (at the current step); an agent that cannot be the target
        there is refused with a note and the target stays."""
        with self.lock:
            if self.base is None:
                return False
            agent = int(agent)
            if not 0 <= agent < self.base.agents.num_agents:
                self._refuse(f"agent row {agent} is not in this scene")
                return False
            if agent == self.target:
                return True
            why = self._target_problem(agent, self.pred_step)
            scene = None
            if why is None:
                try:
                    scene = self.base.replace(focal_index=agent, num_observed=self.pred_step + 1)
                except PiHError as e:
                    why = str(e)
            if why is not None:
                self._refuse(why)
                self._refresh_time_gui()  # the dropdown shows the target that stays
                return False
            self.target, self.scene = agent, scene
            self.protocol_dropped = self._protocol_ids()
            self.manual_restored &= self.protocol_dropped
            self.message = ""  # the status line names the target
            self.time_note = ""
            self._refresh_time_gui()
            self._aim_camera()
            tid = scene.focal_track_id
        self.update(t0, f"{reason or 'target'} {tid}")
        return True

    def set_frame(self, frame: int, _stop: threading.Event | None = None) -> None:
        """Draw agents, history and ground-truth future at ``frame`` (the model does not run)."""
        with self.lock:
            if self.base is None or self.closed or (_stop is not None and _stop.is_set()):
                return
            frame = int(np.clip(frame, 0, self.base.num_timesteps - 1))
            if frame == self.frame and self.g_frame.value == frame:
                return
            self.frame = frame
            with self._suspended():
                if self.g_frame.value != frame:
                    self.g_frame.value = frame
            self.g_time_md.content = self._time_md()
        self.redraw()

    def set_playing(self, on: bool) -> None:
        """Play (a thread of this tab steps the frame at PLAY_HZ until the last frame, Pause or
        the tab closing) or pause."""
        with self.lock:
            on = bool(on) and self.base is not None and not self.closed
            if on == self.playing:
                return
            self.playing = on
            self._play_stop.set()
            if on:
                if self.frame >= self.base.num_timesteps - 1:
                    self.frame = 0
                stop = self._play_stop = threading.Event()
                self._play_thread = threading.Thread(target=self._play_loop, args=(stop,), daemon=True,
                                                     name=f"pih-play-{self.client.client_id}")
                self._play_thread.start()
            self.g_play.label = "⏸ Pause" if on else "▶ Play"

    def _play_loop(self, stop: threading.Event) -> None:
        period = 1.0 / PLAY_HZ
        next_t = time.monotonic()
        try:
            while not stop.is_set() and not self.closed:
                with self.lock:
                    last = self.base.num_timesteps - 1 if self.base is not None else 0
                    frame = self.frame
                if frame >= last:
                    break
                self.set_frame(frame + 1, _stop=stop)
                next_t += period
                stop.wait(max(0.0, next_t - time.monotonic()))
        except Exception:  # noqa: BLE001 - a tab that went away while playing
            pass
        finally:
            with self.lock:
                mine = self._play_stop is stop
                if mine:
                    self.playing = False
            if mine and not self.closed:
                try:
                    self.g_play.label = "▶ Play"
                except Exception:  # noqa: BLE001
                    pass

    def predict_from_here(self, t0: float | None = None) -> bool:
        """Re-run the model with the current step moved to the drawn frame; refused (one-line
        note under the button) without the model's obs_steps of history or a valid target."""
        with self.lock:
            if self.base is None:
                return False
            frame, need = self.frame, self.app.obs_steps
            if frame == self.pred_step:
                self._time_refuse(f"the prediction is already from step {frame}")
                return False
            if frame + 1 < need:
                self._time_refuse(f"frame {frame} has {frame + 1} steps of history; predicting needs {need} "
                                  f"({need / 10:.0f} s): use frame {need - 1} or later")
                return False
            why = self._target_problem(self.target, frame)
            scene = None
            if why is None:
                try:
                    scene = self.base.replace(focal_index=self.target, num_observed=frame + 1)
                except PiHError as e:
                    why = str(e)
            if why is not None:
                self._time_refuse(f"{why}; pick another target or frame")
                return False
            self.pred_step, self.scene = frame, scene
            self.protocol_dropped = self._protocol_ids()
            self.manual_restored &= self.protocol_dropped
            self.time_note = ""
            self._refresh_time_gui()
        self.update(t0, f"predict from step {frame}")
        return True

    def back_to_own_step(self, t0: float | None = None) -> None:
        """The scene's own current step again (drawn and predicted); a target that cannot be
        predicted there falls back to the scene's focal agent."""
        with self.lock:
            if self.base is None:
                return
            own = self.base.current_step
            self.time_note = ""
            target = self.target
            if self._target_problem(target, own) is not None:
                self.time_note = (f"target {md_code(self.base.agents.track_id[target])} cannot be predicted at step "
                                  f"{own}: back to the scene's focal agent")
                target = self.base.focal_index
            self.target, self.pred_step, self.frame = target, own, own
            self.scene = self.base.replace(focal_index=target) if target != self.base.focal_index else self.base
            self.protocol_dropped = self._protocol_ids()
            self.manual_restored &= self.protocol_dropped
            self._refresh_time_gui()
        self.update(t0, "back to the scene's own current step")

    # ------------------------------------------------------------------ the update (predict + redraw)

    def edited_scene(self) -> Scene | None:
        """The scene the model sees: the target and current step applied, edited lanes removed."""
        with self.lock:
            base, dropped = self.scene, self.dropped
        if base is None:
            return None
        return without_lanes(base, sorted(dropped)) if dropped else base

    def _snapshot(self) -> dict:
        return dict(index=self.index, base=self.base, scene=self.scene, drawing=self.drawing, dropped=self.dropped,
                    sel=self.sel, compare=self.compare, layers=dict(self.layers), target=self.target,
                    step=self.pred_step, frame=self.frame)

    def update(self, t0: float | None = None, reason: str = "") -> UpdateTiming | None:
        """Re-predict (if inputs changed) and redraw. Bursts coalesce (slider drags): an update
        that a newer one already covered returns None at once."""
        t0 = time.perf_counter() if t0 is None else t0
        with self.lock:
            self._gen += 1
            gen = self._gen
        with self._draw_lock:
            with self.lock:
                if self._drawn_gen >= gen or self.closed:
                    return None
                self._drawn_gen = self._gen
                view = self._snapshot()
            return self._update_locked(view, t0, reason)

    def redraw(self) -> None:
        """Redraw with the current layer switches, without re-predicting."""
        with self._draw_lock:
            with self.lock:
                if not self._view:
                    return
                self._view["layers"] = dict(self.layers)
                self._view["frame"] = self.frame
            with self.client.atomic():
                self._draw_layers()
            self.client.flush()

    def _update_locked(self, view: dict, t0: float, reason: str) -> UpdateTiming | None:
        from pih.display import scene_metrics, stage_geometry

        app = self.app
        tm = UpdateTiming(reason=reason, total_ms=0.0)
        error = None
        pred = cmp = None
        fresh = False  # a prediction of this update was computed now (not from the cache)
        base, dropped, sel = view["base"], view["dropped"], view["sel"]
        if base is not None:
            target_scene = view["scene"] if view["scene"] is not None else base
            scene = without_lanes(target_scene, sorted(dropped)) if dropped else target_scene
            key = (view["index"], dropped, view["target"], view["step"])
            try:
                pred, hit = app.predict(app.predictor, key, scene, sel)
                tm.cached = hit
                parts = [] if hit else [pred]
                if view["compare"] and app.compare_predictor is not None:
                    cmp, hit2 = app.predict(app.compare_predictor, key, scene, sel)
                    tm.cached = tm.cached and hit2
                    parts += [] if hit2 else [cmp]
                fresh = bool(parts)
                for p in parts:
                    tm.features_ms += p.timings_ms.get("features", 0.0)
                    tm.network_ms += p.timings_ms.get("network", 0.0)
                    tm.selector_ms += p.timings_ms.get("selector", 0.0)
            except Exception as e:  # noqa: BLE001 - a bad scene must not take the app down
                error = f"prediction failed: {one_line(e)}"
                pred = cmp = None
        t_m = time.perf_counter()
        metrics = cmp_metrics = stages = cmp_stages = None
        try:
            metrics = scene_metrics(pred) if pred is not None else None
            cmp_metrics = scene_metrics(cmp) if cmp is not None else None
            stages = stage_geometry(pred) if pred is not None else None
            cmp_stages = stage_geometry(cmp) if cmp is not None else None
        except Exception as e:  # noqa: BLE001
            error = f"drawing the prediction failed: {one_line(e)}"
            metrics = cmp_metrics = stages = cmp_stages = None
        tm.metrics_ms = (time.perf_counter() - t_m) * 1e3
        view.update(prediction=pred, compare_prediction=cmp, stages=stages, cmp_stages=cmp_stages)
        with self.lock:
            self.prediction, self.compare_prediction = pred, cmp
            self.metrics, self.compare_metrics = metrics, cmp_metrics
            self.error = error
            view["layers"] = dict(self.layers)
            self._view = view
            status, edits = self._status_md(), self._edits_md()
        t_d = time.perf_counter()
        with self.client.atomic():
            try:
                self._draw_layers()
            except Exception as e:  # noqa: BLE001 - show it, keep the app alive
                self.error = f"drawing failed: {one_line(e)}"
                status = self._status_md()
            self.g_metrics.content = self._metrics_md(pred, metrics, cmp_metrics, cmp)
            self.g_edits.content = edits
            self._set_status(status)
        self.client.flush()
        t_end = time.perf_counter()
        tm.drawing_ms = (t_end - t_d) * 1e3
        tm.total_ms = (t_end - t0) * 1e3
        with self.lock:
            self.timings.append(tm)
            del self.timings[:-500]
            self.updates += 1
        self.g_timing.content = self._timing_md(tm)
        # Only predictions computed now are logged: a cached one is already in the recording
        # (it was logged when it was computed), and re-logging it on every click grew the file.
        if app.recorder is not None and pred is not None and not app.recorder.error and fresh:
            app.recorder.log(pred, f"tab {self.client.client_id} · {base.scenario_id} · {reason}", cmp)
        return tm

    # ------------------------------------------------------------------ drawing

    def _draw_layers(self) -> None:
        """Redraw each layer whose inputs changed; remove the nodes of layers switched off.
        Called with ``_draw_lock`` held, inside ``client.atomic()``."""
        v = self._view
        for layer in (lay.key for lay in LAYERS):
            if not v["layers"][layer]:
                self._remove_layer(layer)
                continue
            key = layer_key(layer, v)
            if self._layer_keys.get(layer) == key and layer in self._layer_nodes:
                continue
            specs = layer_specs(layer, v)
            names = [sp.name for sp in specs]
            for old in self._layer_nodes.get(layer, []):
                if old not in names:
                    self._remove_node(old)
            for sp in specs:
                self._add_node(sp)
            self._layer_nodes[layer] = names
            self._layer_keys[layer] = key

    def _remove_layer(self, layer: str) -> None:
        for name in self._layer_nodes.pop(layer, []):
            self._remove_node(name)
        self._layer_keys.pop(layer, None)

    def _remove_node(self, name: str) -> None:
        self._specs.pop(name, None)
        h = self.nodes.pop(name, None)
        if h is not None:
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - already gone with its parent
                pass

    def _add_node(self, s: draw.NodeSpec) -> None:
        """Add (or replace) one node; a node whose spec is unchanged is left alone."""
        old = self._specs.get(s.name)
        if s.name in self.nodes and _same_spec(old, s):
            return
        if s.kind == "label" and old is not None and old.kind == "label" and s.name in self.nodes:
            # Cheaper than a new node: only text / position change (score labels on every edit).
            h = self.nodes[s.name]
            if old.args["text"] != s.args["text"]:
                h.text = s.args["text"]
            if old.args["position"] != s.args["position"]:
                h.position = s.args["position"]
            if all(old.args[k] == s.args[k] for k in s.args if k not in ("text", "position")):
                self._specs[s.name] = s
                return
        self._specs[s.name] = s
        sc = self.client.scene
        a = dict(s.args)
        if s.kind == "segments":
            h = sc.add_line_segments(s.name, a.pop("points"), a.pop("colors"), **a)
        elif s.kind == "points":
            h = sc.add_point_cloud(s.name, a.pop("points"), a.pop("colors"), **a)
        elif s.kind == "mesh":
            h = sc.add_mesh_simple(s.name, a.pop("vertices"), a.pop("faces"), **a)
        elif s.kind == "label":
            h = sc.add_label(s.name, a.pop("text"), **a)
        else:
            raise ValueError(f"unknown node kind {s.kind}")
        self.nodes[s.name] = h

    def _aim_camera(self) -> None:
        """Look straight down on the focal agent (narrow fov, +y up) framing its history and future."""
        d = self.drawing
        if d is None:
            return
        own = self.base is not None and (self.target, self.pred_step) == (self.base.focal_index, self.base.current_step)
        if self.target is None or own:
            centre, half = d.view_box()
        else:
            centre, half = d.view_box(self.target, self.pred_step)
        cam = self.client.camera
        try:
            aspect = float(cam.aspect) if cam.aspect and np.isfinite(cam.aspect) else 16 / 9
        except Exception:  # noqa: BLE001 - no camera message yet
            aspect = 16 / 9
        tan = np.tan(CAMERA_FOV_RAD / 2)
        # The control panel covers the right ~quarter of a wide window: frame into the rest
        # (fit the box into 70 % of the width and shift the camera so the box sits left of centre).
        height = max(half[1] / tan, half[0] / (tan * max(aspect * 0.7, 0.5)))
        height = float(np.clip(height, 60.0, 900.0))
        shift = 0.15 * 2 * height * tan * aspect if aspect > 1.2 else 0.0
        cx, cy = float(centre[0] + shift), float(centre[1])
        try:
            cam.fov = float(CAMERA_FOV_RAD)
            cam.far = 5000.0
            cam.up_direction = (0.0, 1.0, 0.0)
            cam.position = (cx, cy, height)
            cam.look_at = (cx, cy, 0.0)
        except Exception:  # noqa: BLE001 - the camera of a tab that has not reported yet
            pass

    # ------------------------------------------------------------------ panels

    def _status_md(self) -> str:
        parts = []
        if self.error:
            parts.append(f"⚠ **{md_text(self.error)}**")
        rec = self.app.recorder
        if rec is not None and rec.note:
            parts.append(f"⚠ {md_text(rec.note)}")
        if self.message:
            parts.append(self.message)
        if self.base is not None:
            n = len(self.dropped)
            pred = "PiH (green)" + (" vs road-following only (orange)" if self.compare_prediction is not None else "")
            parts.append(f"{md_code(self.base.scenario_id)} · {pred} · {n} lane{'s' if n != 1 else ''} dropped")
            if self.scene is not None:
                parts.append(f"Target {self._target_desc()} · current step {self.scene.current_step}"
                             + ("" if self.scene.current_step == self.base.current_step else
                                f" (the scene's own: {self.base.current_step})"))
        return "  \n".join(parts) if parts else "**PiH viewer**"

    def _edits_md(self) -> str:
        if not self.dropped:
            return "No lane dropped."
        manual = sorted(self.manual_dropped)
        proto = sorted(self.protocol_dropped - self.manual_restored)
        rows = []
        if proto:
            rows.append(f"Protocol ({self.drop_rate_pct} %, seed {self.seed}): " + ", ".join(map(str, proto)))
        if manual:
            rows.append("Clicked: " + ", ".join(map(str, manual)))
        if self.manual_restored:
            rows.append("Restored: " + ", ".join(map(str, sorted(self.manual_restored))))
        return "  \n".join(rows)

    def _metrics_md(self, pred: Prediction | None, metrics: dict | None, cmp_metrics: dict | None,
                    cmp: Prediction | None = None) -> str:
        if pred is None:
            return "No prediction."
        scores = []
        for name, p in (("PiH", pred), (self.app.compare_predictor.name if self.app.compare_predictor else "", cmp)):
            if p is not None:
                sc = p.output.scores[0][p.output.trajectory_valid[0]].numpy()
                scores.append(f"{name} scores: " + ", ".join(f"{v:.2f}" for v in np.sort(sc)[::-1]))
        tail = "\n\n" + "  \n".join(scores)
        if metrics is None:
            sc = pred.scene
            if sc.current_step + self.app.future_steps < sc.num_timesteps:
                return (f"No ground truth: target {md_code(sc.focal_track_id)} has no ground-truth future over the "
                        f"{self.app.future_steps} steps after step {sc.current_step}: no metrics." + tail)
            return "This scene has no ground-truth future: no metrics." + tail
        cols = [("PiH", metrics)]
        if cmp_metrics is not None and self.app.compare_predictor is not None:
            cols.append((self.app.compare_predictor.name, cmp_metrics))
        head = "| metric | " + " | ".join(c for c, _ in cols) + " |\n|---|" + "---:|" * len(cols) + "\n"
        rows = []
        for k in dict.fromkeys([multi_mode_key(metrics), "K1"]):
            for m in ("minADE", "minFDE", "MR"):
                rows.append(f"| {m} (K={k[1:]}) | " + " | ".join(_fmt(c.get(k, {}).get(m)) for _, c in cols) + " |")
        for s in ("10", "20", "30", "40", "50"):
            vals = []
            for _, c in cols:
                v, n = c["lateral_DE"].get(s, [None, 0])
                vals.append(_fmt(v) if n else "–")
            rows.append(f"| lateral DE {s} m | " + " | ".join(vals) + " |")
        return head + "\n".join(rows) + "\n\nK = the K slider (6 is the benchmark setting)." + tail

    def _timing_md(self, tm: UpdateTiming) -> str:
        recent = [t.total_ms for t in self.timings[-20:] if not t.cached]
        med = f" · median of last {len(recent)} re-predictions {np.median(recent):.0f} ms" if recent else ""
        cached = " (cached prediction)" if tm.cached else ""
        return (f"**{tm.total_ms:.0f} ms** event → prediction sent{cached}{med}  \n"
                f"features {tm.features_ms:.1f} · network {tm.network_ms:.1f} · selector {tm.selector_ms:.1f} · "
                f"metrics {tm.metrics_ms:.1f} · drawing {tm.drawing_ms:.1f} ms  \n_{tm.reason}_")

    # ------------------------------------------------------------------ the scenes table

    def _on_table_controls(self) -> None:
        if self._suspend:
            return
        try:
            thr = float(self.g_tbl_thr.value)
        except (TypeError, ValueError):
            thr = 0.0
        self.set_table_query(sort=str(self.g_tbl_sort.value), reverse=bool(self.g_tbl_reverse.value),
                             text=str(self.g_tbl_text.value), behaviour=str(self.g_tbl_behaviour.value),
                             city=str(self.g_tbl_city.value), agent_type=str(self.g_tbl_type.value),
                             threshold_on=str(self.g_tbl_thr_on.value), threshold=thr if thr > 0 else None, page=0)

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
            for h, v in ((self.g_tbl_sort, q.sort), (self.g_tbl_reverse, q.reverse), (self.g_tbl_text, q.text),
                         (self.g_tbl_thr_on, q.threshold_on), (self.g_tbl_thr, q.threshold or 0.0)):
                if h.value != v:
                    h.value = v
            for h, v in ((self.g_tbl_behaviour, q.behaviour), (self.g_tbl_city, q.city), (self.g_tbl_type, q.agent_type)):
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
            if not force and now - self._table_shown_at < TABLE_REFRESH_S:
                return
            self._table_shown_at = now
            q = self.table_query
        from viewer.scenes_table import options, query

        rows = table.rows()
        done, total = sum(r["state"] != "pending" for r in rows), len(rows)
        page = query(rows, q)
        cmp = self.app.compare_predictor
        failed = sum(r["state"] == "failed" for r in rows)
        head = (f"**{done}/{total} scenes scored**" + (" (from the results cache)" if table.from_cache else "")
                + (f" · {failed} failed" if failed else "") + (f" · ⚠ {md_text(table.error)}" if table.error else ""))
        summary = summary_markdown(pooled(rows), pooled(rows, "cmp_") if cmp else None, self.app.predictor.name,
                                   cmp.name if cmp else None)
        info = (f"Page {page.page + 1}/{page.num_pages} · {page.num_matching} of {total} scenes match · "
                "a button opens its scene")
        with self.client.atomic():
            self.g_ds_progress.value = 100.0 * done / max(total, 1)
            self.g_ds_progress.animated = not table.finished
            self.g_ds_md.content = head + "\n\n" + summary
            with self._suspended():
                for h, key in ((self.g_tbl_behaviour, "behaviour"), (self.g_tbl_city, "city"),
                               (self.g_tbl_type, "target_type")):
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

    def _draw_histogram(self, rows: list[dict]) -> None:
        cmp = self.app.compare_predictor
        prefixes = ("", "cmp_") if cmp else ("",)
        edges, counts = histogram(rows, "minFDE_K6", prefixes=prefixes)
        if sum(int(c.sum()) for c in counts) == 0:
            return
        data, series = [], [{"label": "minFDE m"}]
        for p, c, name, color in zip(prefixes, counts, (self.app.predictor.name, cmp.name if cmp else ""),
                                     ("#16a048", "#ff820e")):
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
                    tuple(np.asarray(d, np.float64) for d in data), tuple(series), title="scenes per minFDE bin (K=6)",
                    aspect=1.6, scales={"x": {"time": False}}, axes=({"label": "minFDE m"}, {"label": "scenes"}))

    # ------------------------------------------------------------------ robustness and recording

    def compute_robustness(self) -> dict | None:
        """minADE/minFDE (K=6) of this scene against drop rate, both models (button)."""
        from pih.display import scene_metrics
        from pih.evaluate import ROBUSTNESS_RATES
        from pih.scene import drop_map

        with self.lock:
            base, seed, sel, index = self.scene, self.seed, self.sel, self.index
            target, step = self.target, self.pred_step
        if base is None:
            return None
        self.g_robust_btn.disabled = True
        self.g_robust_md.content = "Computing…"
        try:
            models = [("PiH", self.app.predictor, "#16a048")]
            if self.app.compare_predictor is not None:
                models.append((self.app.compare_predictor.name, self.app.compare_predictor, "#ff820e"))
            res: dict = {"rates": list(ROBUSTNESS_RATES), "models": {}}
            for name, predictor, _ in models:
                ade, fde = [], []
                for r in ROBUSTNESS_RATES:
                    sc = drop_map(base, r, seed, future_len=self.app.future_steps)
                    dropped = frozenset(int(x) for x in set(base.lanes.lane_id.tolist()) - set(sc.lanes.lane_id.tolist()))
                    p, _ = self.app.predict(predictor, (index, dropped, target, step), sc, sel)
                    m = scene_metrics(p)
                    if m is None:
                        self.g_robust_md.content = "This scene has no ground-truth future: no robustness curve."
                        return None
                    ade.append(m[multi_mode_key(m)]["minADE"])
                    fde.append(m[multi_mode_key(m)]["minFDE"])
                res["models"][name] = {"minADE": ade, "minFDE": fde}
            x = np.asarray(ROBUSTNESS_RATES, dtype=np.float64) * 100
            data = [x]
            series: list[dict] = [{"label": "drop rate %"}]
            for name, _, color in models:
                r = res["models"][name]
                data += [np.asarray(r["minADE"], np.float64), np.asarray(r["minFDE"], np.float64)]
                series += [{"label": f"{name} minADE", "stroke": color, "width": 2},
                           {"label": f"{name} minFDE", "stroke": color, "width": 2, "dash": [6, 4]}]
            with self.lock:
                if self.g_robust_plot is not None:
                    self.g_robust_plot.remove()
                with self.g_robust_folder:
                    self.g_robust_plot = self.client.gui.add_uplot(
                        tuple(data), tuple(series), title=f"minADE / minFDE (K={sel.num_modes}) vs drop rate", aspect=1.4,
                        scales={"x": {"time": False}},
                        axes=({"label": "drop rate %"}, {"label": "m"}))
                lines = ["| model | minADE 0→10 % | minFDE 0→10 % |", "|---|---:|---:|"]
                for name, r in res["models"].items():
                    a, f = r["minADE"], r["minFDE"]
                    rel = (lambda v: f" ({(v[-1] / v[0] - 1) * 100:+.0f} %)" if v[0] > 0 else "")
                    lines.append(f"| {name} | {a[0]:.2f} → {a[-1]:.2f}{rel(a)} | {f[0]:.2f} → {f[-1]:.2f}{rel(f)} |")
                self.g_robust_md.content = "\n".join(lines) + f"\n\nSeed {seed}, L̄={sel.num_paths} M̄={sel.num_goals} K={sel.num_modes}."
                self.robustness = res
            return res
        except Exception as e:  # noqa: BLE001
            self.g_robust_md.content = f"⚠ robustness failed: {md_text(one_line(e))}"
            return None
        finally:
            self.g_robust_btn.disabled = False

    def record(self) -> Path | None:
        """Write the current scene and edits as a Rerun recording; shows the path in the UI."""
        mod = _record_module()
        with self.lock:
            pred, base = self.prediction, self.base
            desc = self._edits_description()
        if pred is None or base is None:
            self.g_record_md.content = "⚠ nothing to record: no prediction."
            return None
        if mod is None:
            self.g_record_md.content = "⚠ recording unavailable: pih.record is not installed."
            return None
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")[:-3]
        try:
            # The scenario id comes from the data: it only names the file, never where it goes.
            path = inside(self.app.record_dir, self.app.record_dir / f"{safe_name(base.scenario_id)}_{stamp}.rrd")
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                out = Path(mod.record_prediction_file(pred, path, desc, model=self.app.model_desc))
            except TypeError:  # an older pih.record without the model keyword
                out = Path(mod.record_prediction_file(pred, path, desc))
        except Exception as e:  # noqa: BLE001
            self.g_record_md.content = f"⚠ recording failed: {md_text(one_line(e))}"
            return None
        self.last_record = out
        self.g_record_md.content = f"Wrote {md_code(out.resolve())}"
        try:
            self.client.add_notification("Recording written", str(out.resolve()), auto_close_seconds=8.0)
        except Exception:  # noqa: BLE001
            pass
        return out

    def _edits_description(self) -> str:
        s = self.sel
        parts = [f"scene {self.base.scenario_id if self.base else '?'}",
                 f"L̄={s.num_paths} M̄={s.num_goals} K={s.num_modes}"]
        if self.drop_rate_pct:
            parts.append(f"map-drop {self.drop_rate_pct} % seed {self.seed}")
        if self.manual_dropped:
            parts.append("dropped lanes " + ",".join(map(str, sorted(self.manual_dropped))))
        if self.manual_restored:
            parts.append("restored lanes " + ",".join(map(str, sorted(self.manual_restored))))
        if not self.dropped:
            parts.append("map unedited")
        if self.scene is not None and self.base is not None:
            if self.scene.focal_index != self.base.focal_index:
                parts.append(f"target {self.scene.focal_track_id}")
            if self.scene.current_step != self.base.current_step:
                parts.append(f"current step {self.scene.current_step}")
        return "; ".join(parts)


# ------------------------------------------------------------------------------ entry point


def serve(scenes_dir: Path | str, checkpoint: Path | str | None = None, compare_checkpoint: Path | str | None = None,
          host: str = "127.0.0.1", port: int = 8080, record_dir: Path | str = "recordings",
          session_recording: bool = True, session_recording_max_mb: float = SESSION_RECORDING_MAX_MB,
          scenes_table: bool = True, results_cache: Path | str | None = None) -> None:
    """Run the viewer until Ctrl-C or SIGTERM (both close the session recording cleanly, with
    its footer). Bad checkpoints / scene folders raise PiHError (one line)."""
    import signal
    import socket
    import sys

    app = ViewerApp(scenes_dir, checkpoint=checkpoint, compare_checkpoint=compare_checkpoint, host=host, port=port,
                    record_dir=record_dir, session_recording=session_recording,
                    session_recording_max_mb=session_recording_max_mb, scenes_table=scenes_table,
                    results_cache=results_cache)

    def on_term(signum, frame):
        raise KeyboardInterrupt  # SIGTERM (kill, systemd, docker stop) ends the viewer like Ctrl-C

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, on_term)
    app.start()
    try:
        print(app.banner(), flush=True)
        if host not in LOCAL_HOSTS:
            where = (f"from other machines open http://{socket.gethostname()}:{app.port}/?token={app.guard.token}; "
                     if host in WILDCARD_HOSTS else "")
            print(f"pih: warning: bound to {host}: {where}anyone who can reach this port and knows the URL's "
                  "token can use the viewer (plain http: the token travels unencrypted)", file=sys.stderr, flush=True)
        for note in (app.compare_note, app.recorder_note, app.catalog.index_note):
            if note:
                print(f"pih: warning: {note}", file=sys.stderr, flush=True)
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        try:
            app.stop()
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        if app.recorder is not None and not app.recorder.error:
            print(f"pih: session recording closed: {app.recorder.path}", file=sys.stderr, flush=True)
