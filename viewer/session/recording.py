"""Rerun recording from the viewer: the app's session recording (every new prediction on an
``edit`` timeline, in a worker thread) and a tab's Record button (RecordMixin).
Both write through pih.record, the recorder that ``pih record`` uses.
"""

from __future__ import annotations

import queue
import threading
import time
from datetime import datetime
from pathlib import Path

from pih.errors import PiHError
from pih.paths import inside, safe_name
from pih.predictor import Prediction
from viewer.catalog import one_line
from viewer.mdsafe import md_code, md_text
from viewer.session.common import SessionState

SESSION_RECORDING_MAX_MB = 200  # default cap of one session recording (--session-recording-max-mb)
SESSION_QUEUE = 64  # predictions waiting to be logged; more are dropped (and counted)


def _record_module():
    try:
        from pih import record  # another engineer's module: SceneRecorder, record_prediction_file
    except ImportError:
        return None
    return record


class SessionRecorder:
    """Logs new predictions to ``record_dir/session_<ts>.rrd`` on an ``edit`` timeline.

    One worker thread owns the pih.record.SceneRecorder (Rerun's time is per thread), so
    logging never delays the UI; ``log`` only enqueues (never blocks) and takes the counter lock.

    Bounded: the queue holds ``max_queue`` predictions (more are dropped and counted in
    ``dropped``), and when the file reaches ``max_bytes`` the recording is closed (complete, with
    its footer) and later predictions are counted in ``skipped``; ``note`` then says so (the UI
    shows it).
    """

    def __init__(
        self, path: Path, max_bytes: int = SESSION_RECORDING_MAX_MB * 2**20, max_queue: int = SESSION_QUEUE
    ) -> None:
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
        self.note = (
            f"session recording stopped at its {self.max_bytes / 2**20:.0f} MB cap after {self.logged} "
            f"predictions (file complete: {self.path}); raise it with --session-recording-max-mb"
        )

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
                self.note = (
                    f"session recording: {self.dropped} prediction{'s' if self.dropped != 1 else ''} "
                    "not logged (the recorder fell behind)"
                )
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


class RecordMixin(SessionState):
    """The Record button: the current scene, edits and prediction as one .rrd file."""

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
        parts = [
            f"scene {self.base.scenario_id if self.base else '?'}",
            f"L̄={s.num_paths} M̄={s.num_goals} K={s.num_modes}",
        ]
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
