"""The widgets of one browser tab, in folders, and the callbacks that turn their events into
session actions (GuiMixin of ClientSession).

Widgets are built on ``client.gui`` (per tab); the layer checkboxes come from the registry
(pih.display.LAYERS). Values the session sets itself are set inside ``_suspended()`` so that
their on_update echoes are ignored.
"""

from __future__ import annotations

import contextlib
import time

from viewer.layers import LAYERS
from viewer.mdsafe import md_code, md_text
from viewer.session.common import SessionState


class GuiMixin(SessionState):
    """Builds the tab's GUI and routes its events to the session's actions."""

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
            self.g_open_path = gui.add_text(
                "Open folder",
                "",
                hint="A scenario folder under the scenes folder "
                "(relative or absolute); anything outside it is refused.",
            )
            self.g_open = gui.add_button("Open")
            self.g_target = gui.add_dropdown(
                "Target",
                ("—",),
                initial_value="—",
                hint="The agent to predict: agents valid at the current step with >= 2 "
                "observed steps (★ scored / to predict). Clicking an agent's box in the "
                "view also picks it.",
            )
        with gui.add_folder("Time", order=1.5):
            self.g_frame = gui.add_slider(
                "Frame",
                0,
                1,
                1,
                0,
                hint="The step drawn (agents, history, ground-truth future); the prediction stays until "
                "'Predict from here'. Drag it, type the step, or use Step: arrow keys also turn the camera.",
            )
            # One step at a time. Viser's arrow-key camera control ignores only text fields, so
            # arrow keys on the slider turn the camera as well as the slider.
            self.g_step = gui.add_button_group("Step", ["◀ −1", "+1 ▶"])
            self.g_play = gui.add_button("▶ Play")
            self.g_time_md = gui.add_markdown("")
            self.g_here = gui.add_button(
                "Predict from here",
                hint="Re-run the model with the current step moved to this frame (needs the model's 2 s of history).",
            )
            self.g_back = gui.add_button("Back to the scene's own current step")
            self.g_time_note = gui.add_markdown("")
        with gui.add_folder("Map edits", order=2):
            gui.add_markdown("Click a lane to drop it; click a dashed red lane to restore it.")
            self.g_rate = gui.add_slider(
                "Drop rate %",
                0,
                10,
                1,
                0,
                hint="Map-drop protocol: lanes within 5 m of the ground-truth future, round(rate · lanes) of them.",
            )
            self.g_seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.g_reset = gui.add_button("Reset map")
            self.g_edits = gui.add_markdown("No lane dropped.")
        with gui.add_folder("Model", order=3):
            self.g_paths = gui.add_slider("L̄ paths", 1, 16, 1, self.sel.num_paths)
            self.g_goals = gui.add_slider("M̄ goals / path", 1, 30, 1, self.sel.num_goals)
            self.g_modes = gui.add_slider("K modes", 1, 12, 1, self.sel.num_modes)
            cmp_name = self.app.compare_predictor.name if self.app.compare_predictor else "—"
            self.g_compare = gui.add_checkbox(
                f"Compare with {cmp_name} (orange)",
                False,
                disabled=self.app.compare_predictor is None,
                hint=self.app.compare_note or "Full PiH is green, the compared model orange.",
            )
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
            note = (
                f"Session recording: {md_code(rec.path)}"
                if rec and not rec.error
                else md_text(self.app.recorder_note or "Session recording: off")
            )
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
        self.g_step.on_click(lambda e: self.step_frame(-1 if str(self.g_step.value).startswith("◀") else 1))
        self.g_here.on_click(lambda e: self.predict_from_here())
        self.g_back.on_click(lambda e: self.back_to_own_step())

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

    def _refuse(self, msg: str) -> None:
        self.message = f"⚠ {md_text(msg)}"  # messages quote paths and names from the user / data
        self._set_status(self._status_md())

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
