"""`pih view`: the interactive PiH debugger (viser).

The full model runs per scene on the server; each browser tab gets its own
:class:`~viewer.session.ClientSession` (scene, layers, map edits, selector sizes; its parts are
in ``viewer/session/``) built in ``on_client_connect`` on ``client.gui`` / ``client.scene``.
Shared things (the models, the
prediction cache, the session recorder) are guarded by locks, because viser runs callbacks
concurrently in a thread pool.

Hot path of an edit (click on a lane, slider): featurise + network + selector of the edited
scene (cached by inputs), then redraw only the layers whose inputs changed, inside
``client.atomic()``, then flush; the time from the event to the flush is shown in the UI.
"""

from __future__ import annotations

import contextlib
import io
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from pih.errors import CheckpointError, PiHError
from pih.predictor import Prediction, Predictor, SelectorSettings
from pih.scene import Scene
from viewer import draw
from viewer.catalog import SceneCatalog, one_line
from viewer.fill_pool import TableFillPool
from viewer.guard import WILDCARD_HOSTS, ConnectionGuard, guarded
from viewer.layers import LAYERS
from viewer.mdsafe import md_text
from viewer.scenes_table import ScenesTable, merge_rows
from viewer.session import ClientSession, UpdateTiming, has_full_future, multi_mode_key, observed_steps
from viewer.session.common import CAMERA_FOV_RAD
from viewer.session.recording import SESSION_QUEUE, SESSION_RECORDING_MAX_MB, SessionRecorder, _record_module

#: Re-exported: the session's pieces live in viewer/session/, the layer registry in pih.display.
__all__ = [
    "LAYERS",
    "SESSION_QUEUE",
    "SESSION_RECORDING_MAX_MB",
    "ClientSession",
    "SessionRecorder",
    "UpdateTiming",
    "ViewerApp",
    "_record_module",
    "has_full_future",
    "multi_mode_key",
    "observed_steps",
    "serve",
]

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")

PREDICTION_CACHE = 128
DRAWING_CACHE = 32
TABLE_PAGE_SIZE = 20
TABLE_SELECTOR = SelectorSettings(6, 8, 6)  # the scenes table scores at the benchmark sizes
#: From this many readable scenes the table fills in worker processes (viewer.fill_pool), one
#: per core up to TABLE_POOL_MAX_WORKERS (each holds torch and both models: ~280 MB).
TABLE_POOL_MIN_SCENES = 256
TABLE_POOL_MAX_WORKERS = 4


def _quiet(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` with viser's banner prints swallowed."""
    with contextlib.redirect_stdout(io.StringIO()):
        return fn()


# ------------------------------------------------------------------------------ the app


class ViewerApp:
    """The viewer server: scenes, models, and one ClientSession per browser tab.

    ``start()`` binds the server (``port=0`` picks a free one; see ``port``), ``stop()`` shuts
    it down. ``sessions`` maps client ids to sessions; ``wait_for_session`` helps tests.
    """

    def __init__(
        self,
        scenes_dir: Path | str,
        checkpoint: Path | str | None = None,
        compare_checkpoint: Path | str | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        record_dir: Path | str = "recordings",
        session_recording: bool = True,
        torch_threads: int | None = 1,
        session_recording_max_mb: float = SESSION_RECORDING_MAX_MB,
        scenes_table: bool = True,
        results_cache: Path | str | None | Literal[False] = None,
        table_page_size: int = TABLE_PAGE_SIZE,
        table_workers: int | None = None,
    ) -> None:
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
        self.table_workers = table_workers
        self.table_workers_note = ""
        self.table_workers_used = 0  # worker processes the table fill was given (0: this process)
        self._table_pool: TableFillPool | Literal[False] | None = None  # False: fill in this process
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

        # Workers load the models from their files: a model built in memory fills in this process.
        workers = self._table_workers_for(len(todo)) if all(m.checkpoint for _, m in models) else 0

        def score_here(indices: list[int]) -> dict[str, list[dict]]:
            items: list[tuple[str, Scene | str]] = []
            for i in indices:
                path = str(self.catalog.entries[i].path)
                try:
                    items.append((path, self.catalog.scene(i)))
                except PiHError as e:
                    items.append((path, str(e)))
            return results.score_scenes_by_model(items, dict(models), sel=TABLE_SELECTOR)

        def score_in_pool(indices: list[int]) -> dict[str, list[dict]] | None:
            """Rows from the worker processes, or None when they cannot run (then the fill goes
            on in this process and the table says why)."""
            try:
                pool = self._table_pool
                if pool is None:
                    files = [(tag, str(m.checkpoint)) for tag, m in models]
                    pool = self._table_pool = TableFillPool(files, self.catalog.root, workers, TABLE_SELECTOR)
                assert pool
                entries = self.catalog.entries
                items = [(str(entries[i].path), entries[i].name, self.catalog.refusal(i)) for i in indices]
                out, errors = pool.score(items)
            except Exception as e:  # noqa: BLE001 - a broken pool must not stop the fill
                self.table_workers_note = f"table workers stopped ({one_line(e)}); filling in this process"
                self._close_table_pool()
                return None
            for i, err in zip(indices, errors):
                self.catalog.mark_failed(i, err)
            return out

        def scorer(indices: list[int]) -> list[dict]:
            out = score_in_pool(indices) if self._table_pool is not False else None
            if out is None:
                out = score_here(indices)
            for tag, _ in models:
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
            got: dict[str, Any] = {tag: store.get(k) for tag, k in keys().items()}
            if any(v is None or [r["path"] for r in v] != paths for v in got.values()):
                return None
            return [merge_rows(a, b) for a, b in zip(got["main"], got.get("cmp", [None] * len(paths)))]

        def save(_rows: list[dict]) -> None:
            if store is None:
                return
            for tag, k in keys().items():
                store.put(k, [raw[(tag, i)] for i in todo])

        if not workers:
            self._table_pool = False  # in this process
        self.table_workers_used = workers
        table = ScenesTable(entries, scorer, load=load, save=save, chunk=32 * workers if workers else 16)

        def close_pool_when_done(done: int, total: int) -> None:
            if table.finished:  # the workers' memory goes back once every row is in
                self._close_table_pool()

        table.listeners.append(close_pool_when_done)
        return table

    def _table_workers_for(self, num_scenes: int) -> int:
        """Worker processes for a table of ``num_scenes`` readable entries: the setting, or (None)
        one per core (at most TABLE_POOL_MAX_WORKERS) from TABLE_POOL_MIN_SCENES scenes on (below,
        starting them costs more than they save); 0 = fill in this process."""
        if self.table_workers is not None:
            return max(0, int(self.table_workers))
        if num_scenes < TABLE_POOL_MIN_SCENES:
            return 0
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        return min(cores, TABLE_POOL_MAX_WORKERS) if cores > 1 else 0

    @property
    def table_pool_workers(self) -> int:
        """Worker processes filling the table now (0: none)."""
        return self._table_pool.workers if self._table_pool else 0

    def _close_table_pool(self) -> None:
        pool, self._table_pool = self._table_pool, False
        if pool:
            pool.close()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ViewerApp:
        import viser
        from viser import _messages

        if self.torch_threads:
            import torch

            self._saved_threads = torch.get_num_threads()
            torch.set_num_threads(self.torch_threads)
        if self.session_recording:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            self.recorder = SessionRecorder(
                self.record_dir / f"session_{stamp}.rrd", max_bytes=int(self.session_recording_max_mb * 2**20)
            )
            if self.recorder.error:
                self.recorder_note = f"session recording off: {self.recorder.error}"
        self.guard = ConnectionGuard(self.host)
        try:
            with guarded(self.guard):
                server = _quiet(
                    lambda: viser.ViserServer(host=self.host, port=self.port, label="PiH viewer", verbose=False)
                )
                self.server = server
        except RuntimeError:
            if self.server is not None:
                _quiet(self.server.stop)
                self.server = None
            raise
        self.port = server.get_port()
        self.guard.port = self.port
        self._disable_sharing(server, _messages)
        server.gui.configure_theme(
            show_share_button=False, control_width="large", show_logo=False, brand_color=(22, 120, 72)
        )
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
        self._close_table_pool()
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
        return f"PiH viewer on {self.url} ({len(self.catalog)} scenes{bad}, model {self.model_desc}{cmp}{rec})"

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

    def wait_for_session(
        self, timeout: float = 30.0, client_id: int | None = None, exclude: set[int] | frozenset[int] = frozenset()
    ) -> ClientSession:
        """The newest ready session (of ``client_id``, or not in ``exclude``), waiting for it."""
        t_end = time.monotonic() + timeout
        with self._session_event:
            while True:
                ready = [
                    s
                    for cid, s in self.sessions.items()
                    if (client_id is None or cid == client_id) and cid not in exclude and s.ready
                ]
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
            files = tuple(
                sorted((f.name, st.st_mtime_ns, st.st_size) for f in path.iterdir() if f.is_file() for st in [f.stat()])
            )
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


# ------------------------------------------------------------------------------ entry point


def serve(
    scenes_dir: Path | str,
    checkpoint: Path | str | None = None,
    compare_checkpoint: Path | str | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    record_dir: Path | str = "recordings",
    session_recording: bool = True,
    session_recording_max_mb: float = SESSION_RECORDING_MAX_MB,
    scenes_table: bool = True,
    results_cache: Path | str | None = None,
    table_workers: int | None = None,
) -> None:
    """Run the viewer until Ctrl-C or SIGTERM (both close the session recording cleanly, with
    its footer). Bad checkpoints / scene folders raise PiHError (one line)."""
    import signal
    import socket
    import sys

    app = ViewerApp(
        scenes_dir,
        checkpoint=checkpoint,
        compare_checkpoint=compare_checkpoint,
        host=host,
        port=port,
        record_dir=record_dir,
        session_recording=session_recording,
        session_recording_max_mb=session_recording_max_mb,
        scenes_table=scenes_table,
        results_cache=results_cache,
        table_workers=table_workers,
    )

    def on_term(signum, frame):
        raise KeyboardInterrupt  # SIGTERM (kill, systemd, docker stop) ends the viewer like Ctrl-C

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, on_term)
    app.start()
    try:
        print(app.banner(), flush=True)
        if host not in LOCAL_HOSTS:
            assert app.guard is not None  # set by app.start()
            where = (
                f"from other machines open http://{socket.gethostname()}:{app.port}/?token={app.guard.token}; "
                if host in WILDCARD_HOSTS
                else ""
            )
            print(
                f"pih: warning: bound to {host}: {where}anyone who can reach this port and knows the URL's "
                "token can use the viewer (plain http: the token travels unencrypted)",
                file=sys.stderr,
                flush=True,
            )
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
