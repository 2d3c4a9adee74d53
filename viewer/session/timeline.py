"""Target agent and time of one tab: which agent is predicted, from which step, which frame is
drawn, and Play (TimeMixin).

``target`` (agent row) and ``pred_step`` (current step) say what the model predicts; ``frame``
is the step drawn (agents, history, future) and scrubs freely without re-running the model.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from pih.errors import PiHError
from pih.scene import CATEGORY_SCORED
from viewer.mdsafe import md_code, md_text
from viewer.session.common import PLAY_HZ, SessionState, observed_steps


class TimeMixin(SessionState):
    """Target and time actions, and the Time folder's widgets kept in step with them."""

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
        assert step is not None  # set with the scene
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
        assert step is not None  # set with the scene
        dt = (f - step) / 10.0
        rel = "the current step" if f == step else f"{dt:+.1f} s from the current step"
        own = "" if step == base.current_step else f" (moved from the scene's own {base.current_step})"
        return (
            f"Frame **{f}** of 0–{base.num_timesteps - 1} · {rel}  \n"
            f"Prediction from step **{step}**{own}; target {self._target_desc()}"
        )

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
            assert self.pred_step is not None  # set with the scene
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
            assert scene is not None  # why is None: the replace above succeeded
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

    def step_frame(self, steps: int) -> None:
        """Move the drawn frame by ``steps`` (the Step buttons; clamped to the scene)."""
        self.set_frame(self.frame + int(steps))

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
                self._play_thread = threading.Thread(
                    target=self._play_loop, args=(stop,), daemon=True, name=f"pih-play-{self.client.client_id}"
                )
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
                self._time_refuse(
                    f"frame {frame} has {frame + 1} steps of history; predicting needs {need} "
                    f"({need / 10:.0f} s): use frame {need - 1} or later"
                )
                return False
            assert self.target is not None  # set with the scene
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
            assert target is not None  # set with the scene
            if self._target_problem(target, own) is not None:
                self.time_note = (
                    f"target {md_code(self.base.agents.track_id[target])} cannot be predicted at step "
                    f"{own}: back to the scene's focal agent"
                )
                target = self.base.focal_index
            self.target, self.pred_step, self.frame = target, own, own
            self.scene = self.base.replace(focal_index=target) if target != self.base.focal_index else self.base
            self.protocol_dropped = self._protocol_ids()
            self.manual_restored &= self.protocol_dropped
            self._refresh_time_gui()
        self.update(t0, "back to the scene's own current step")
