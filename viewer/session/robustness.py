"""The Robustness folder of one tab: this scene's minADE/minFDE against the map-drop rate, for
both models, as a plot and a table (RobustnessMixin)."""

from __future__ import annotations

import numpy as np

from viewer.catalog import one_line
from viewer.mdsafe import md_text
from viewer.session.common import SessionState, multi_mode_key


class RobustnessMixin(SessionState):
    """compute_robustness(): the sweep over pih.evaluate.ROBUSTNESS_RATES (predictions cached)."""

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
                    dropped = frozenset(
                        int(x) for x in set(base.lanes.lane_id.tolist()) - set(sc.lanes.lane_id.tolist())
                    )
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
                series += [
                    {"label": f"{name} minADE", "stroke": color, "width": 2},
                    {"label": f"{name} minFDE", "stroke": color, "width": 2, "dash": [6, 4]},
                ]
            with self.lock:
                if self.g_robust_plot is not None:
                    self.g_robust_plot.remove()
                with self.g_robust_folder:
                    self.g_robust_plot = self.client.gui.add_uplot(
                        tuple(data),
                        tuple(series),
                        title=f"minADE / minFDE (K={sel.num_modes}) vs drop rate",
                        aspect=1.4,
                        scales={"x": {"time": False}},
                        axes=({"label": "drop rate %"}, {"label": "m"}),
                    )
                lines = ["| model | minADE 0→10 % | minFDE 0→10 % |", "|---|---:|---:|"]
                for name, r in res["models"].items():
                    a, f = r["minADE"], r["minFDE"]

                    def rel(v):
                        return f" ({(v[-1] / v[0] - 1) * 100:+.0f} %)" if v[0] > 0 else ""

                    lines.append(f"| {name} | {a[0]:.2f} → {a[-1]:.2f}{rel(a)} | {f[0]:.2f} → {f[-1]:.2f}{rel(f)} |")
                self.g_robust_md.content = (
                    "\n".join(lines) + f"\n\nSeed {seed}, L̄={sel.num_paths} M̄={sel.num_goals} K={sel.num_modes}."
                )
                self.robustness = res
            return res
        except Exception as e:  # noqa: BLE001
            self.g_robust_md.content = f"⚠ robustness failed: {md_text(one_line(e))}"
            return None
        finally:
            self.g_robust_btn.disabled = False
