"""The markdown panels of one tab: status line, map edits, metrics table, timing (PanelsMixin).

Everything that comes from the user or the data goes through viewer.mdsafe (no images, no HTML).
"""

from __future__ import annotations

import numpy as np

from pih.predictor import Prediction
from viewer.mdsafe import md_code, md_text
from viewer.session.common import SessionState, UpdateTiming, fmt, multi_mode_key


class PanelsMixin(SessionState):
    """Markdown of the session's state (called with ``self.lock`` held or on a snapshot)."""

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
                parts.append(
                    f"Target {self._target_desc()} · current step {self.scene.current_step}"
                    + (
                        ""
                        if self.scene.current_step == self.base.current_step
                        else f" (the scene's own: {self.base.current_step})"
                    )
                )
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

    def _metrics_md(
        self, pred: Prediction | None, metrics: dict | None, cmp_metrics: dict | None, cmp: Prediction | None = None
    ) -> str:
        if pred is None:
            return "No prediction."
        scores = []
        for name, p in (("PiH", pred), (self.app.compare_predictor.name if self.app.compare_predictor else "", cmp)):
            if p is not None:
                sv = p.output.scores[0][p.output.trajectory_valid[0]].numpy()
                scores.append(f"{name} scores: " + ", ".join(f"{v:.2f}" for v in np.sort(sv)[::-1]))
        tail = "\n\n" + "  \n".join(scores)
        if metrics is None:
            sc = pred.scene
            if sc.current_step + self.app.future_steps < sc.num_timesteps:
                return (
                    f"No ground truth: target {md_code(sc.focal_track_id)} has no ground-truth future over the "
                    f"{self.app.future_steps} steps after step {sc.current_step}: no metrics." + tail
                )
            return "This scene has no ground-truth future: no metrics." + tail
        cols = [("PiH", metrics)]
        if cmp_metrics is not None and self.app.compare_predictor is not None:
            cols.append((self.app.compare_predictor.name, cmp_metrics))
        head = "| metric | " + " | ".join(c for c, _ in cols) + " |\n|---|" + "---:|" * len(cols) + "\n"
        rows = []
        for k in dict.fromkeys([multi_mode_key(metrics), "K1"]):
            for m in ("minADE", "minFDE", "MR"):
                rows.append(f"| {m} (K={k[1:]}) | " + " | ".join(fmt(c.get(k, {}).get(m)) for _, c in cols) + " |")
        for s in ("10", "20", "30", "40", "50"):
            vals = []
            for _, c in cols:
                v, n = c["lateral_DE"].get(s, [None, 0])
                vals.append(fmt(v) if n else "–")
            rows.append(f"| lateral DE {s} m | " + " | ".join(vals) + " |")
        return head + "\n".join(rows) + "\n\nK = the K slider (6 is the benchmark setting)." + tail

    def _timing_md(self, tm: UpdateTiming) -> str:
        recent = [t.total_ms for t in self.timings[-20:] if not t.cached]
        med = f" · median of last {len(recent)} re-predictions {np.median(recent):.0f} ms" if recent else ""
        cached = " (cached prediction)" if tm.cached else ""
        return (
            f"**{tm.total_ms:.0f} ms** event → prediction sent{cached}{med}  \n"
            f"features {tm.features_ms:.1f} · network {tm.network_ms:.1f} · selector {tm.selector_ms:.1f} · "
            f"metrics {tm.metrics_ms:.1f} · drawing {tm.drawing_ms:.1f} ms  \n_{tm.reason}_"
        )
