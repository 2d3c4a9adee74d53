"""Scene choice and map edits of one tab: which scene, which lanes are dropped (clicked or by
the map-drop protocol), selector sizes, compare mode and layer switches (EditsMixin).

Locking: ``self.lock`` guards the session state and is held only briefly (never while
predicting); an action mutates the state under it, releases it, then calls ``update`` (or
``redraw``) with no lock held.
"""

from __future__ import annotations

import time

import numpy as np

from pih.errors import PiHError
from pih.predictor import SelectorSettings
from pih.scene import Scene, map_drop_lane_ids, without_lanes
from viewer.catalog import one_line
from viewer.mdsafe import md_code, md_text, safe_markdown
from viewer.session.common import SessionState


class EditsMixin(SessionState):
    """Actions that change what the model sees or what is drawn (public API: tests drive them)."""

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
            entry = cat.entries[index]
            # Titles, descriptions, ids and names come from the data: no images, no HTML (mdsafe).
            desc = [f"**{md_text(entry.title)}**" if entry.title else f"**{md_code(scene.scenario_id)}**"]
            if entry.description or scene.description:
                desc.append(safe_markdown(entry.description or scene.description))
            desc.append(
                f"{md_code(entry.name)} · {scene.agents.num_agents} agents · {scene.lanes.num_lanes} lanes · "
                f"city {md_text(scene.city or '–')}"
            )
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
            sel = SelectorSettings(
                int(np.clip(num_paths, 1, 16)), int(np.clip(num_goals, 1, 30)), int(np.clip(num_modes, 1, 12))
            )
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

    def edited_scene(self) -> Scene | None:
        """The scene the model sees: the target and current step applied, edited lanes removed."""
        with self.lock:
            base, dropped = self.scene, self.dropped
        if base is None:
            return None
        return without_lanes(base, sorted(dropped)) if dropped else base
