"""The update of one tab: snapshot the state, predict (cached by inputs), compute the stages'
geometry and metrics, then redraw the layers whose inputs changed and the panels, all inside
``client.atomic()``, then flush (UpdateMixin).

``self._draw_lock`` serialises predict + redraw; bursts (slider drags) coalesce: an update that
a newer one already covered returns at once.
"""

from __future__ import annotations

import time

from pih.display import scene_metrics, stage_geometry
from pih.scene import without_lanes
from viewer.catalog import one_line
from viewer.session.common import SessionState, UpdateTiming


class UpdateMixin(SessionState):
    """update() (re-predict and redraw) and redraw() (layer switches and frame only)."""

    def _snapshot(self) -> dict:
        return dict(
            index=self.index,
            base=self.base,
            scene=self.scene,
            drawing=self.drawing,
            dropped=self.dropped,
            sel=self.sel,
            compare=self.compare,
            layers=dict(self.layers),
            target=self.target,
            step=self.pred_step,
            frame=self.frame,
        )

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
