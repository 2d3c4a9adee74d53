"""`pih robustness`: the map-drop sweep (0-10 %) for several models, as JSON, a Markdown table
and a PNG plot of each metric's relative increase over the intact map."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pih.baselines import BASELINES
from pih.checkpoint import BUNDLED
from pih.errors import PiHError
from pih.evaluate import (
    ROBUSTNESS_RATES,
    load_scenes,
    model_name,
    relative_increase,
    resolve_model,
    robustness_sweep,
    write_json,
)
from pih.predictor import Predictor

METRICS = (("K6", "minADE"), ("K6", "minFDE"), ("K6", "MR"), ("K1", "minFDE"))


def resolve_spec(spec: str) -> Predictor | str:
    """A model spec: a baseline (cv, cv-k6), a bundled variant (full, road_only) or a checkpoint path,
    optionally labelled as ``LABEL=SPEC`` (two checkpoints of one variant need distinct labels)."""
    label, sep, rest = spec.partition("=")
    if sep:
        if not label or not rest:
            raise PiHError(f"model spec {spec!r}: write LABEL=SPEC with both parts non-empty")
        model = resolve_spec(rest)
        if isinstance(model, str):
            raise PiHError(f"model spec {spec!r}: baselines keep their own names ({rest})")
        model.name = label
        return model
    if spec in BASELINES:
        return spec
    if spec in BUNDLED:
        return resolve_model(None, spec, None)
    path = Path(spec)
    if not path.exists():
        raise PiHError(f"model {spec!r} is neither a baseline, a bundled variant nor a checkpoint file")
    return resolve_model(path, None, None)


def sweep_table(sweep: dict, rates=ROBUSTNESS_RATES) -> str:
    """Markdown: each model's minADE/minFDE (K=6) per rate and the relative increase at the top rate."""
    top = f"{rates[-1]:.2f}"
    head = "| model | " + " | ".join(f"{r:.0%}" for r in rates) + f" | rel. increase at {float(top):.0%} |"
    lines = []
    for block, metric in METRICS:
        rel = relative_increase(sweep, metric, block)
        lines += [f"\n**{metric} (K={block[1:]})**\n", head, "|---" * (len(rates) + 2) + "|"]
        for name, by_rate in sweep.items():
            vals = " | ".join(f"{by_rate[f'{r:.2f}'][block][metric]:.3f}" for r in rates)
            lines.append(f"| {name} | {vals} | {rel[name][top]:+.2f}x |")
    return "\n".join(lines) + "\n"


def plot_sweep(sweep: dict, path: Path, rates=ROBUSTNESS_RATES, title: str = "") -> None:
    """PNG: minADE and minFDE (K=6) against drop rate, and their relative increase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    xs = [100 * r for r in rates]
    for name, by_rate in sweep.items():
        for ax, metric in zip(axes[:2], ("minADE", "minFDE")):
            ax.plot(xs, [by_rate[f"{r:.2f}"]["K6"][metric] for r in rates], marker="o", label=name)
        rel = relative_increase(sweep, "minFDE", "K6")[name]
        axes[2].plot(xs, [rel[f"{r:.2f}"] for r in rates], marker="o", label=name)
    for ax, lab in zip(axes, ("minADE (m, K=6)", "minFDE (m, K=6)", "minFDE relative increase")):
        ax.set_xlabel("map drop rate (%)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[2].axhline(0.3, color="grey", ls="--", lw=1, label="paper: PiH +0.3x")
    axes[0].legend()
    axes[2].legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def route_pull(scenes: list, model, rate: float = 0.10, seed: int = 0, near_m: float = 3.0) -> dict:
    """Off-route probe: drop lanes along a route the agent does not take and measure how much
    predicted probability mass ends within ``near_m`` of those lanes, intact map vs dropped.

    A model that learned "go through the hole" would move mass toward the dropped route
    (positive ``mean_pull``). Scenes without such a route are not counted.
    """
    import numpy as np

    from pih.geometry import point_to_polylines
    from pih.scene import map_drop_lane_ids, without_lanes

    before, after = [], []
    for s in scenes:
        ids = map_drop_lane_ids(s, rate, seed, future_len=model.feature_config.future_steps, mode="off-route")
        if len(ids) == 0:
            continue
        rows = np.isin(s.lanes.lane_id, ids)
        masses = []
        for scene in (s, without_lanes(s, ids)):
            p = model.predict(scene)
            ends = p.world_trajectories()[:, -1]  # [K, 2]
            sc = p.output.scores[0].numpy() * p.output.trajectory_valid[0].numpy()
            near = np.zeros(len(ends), dtype=bool)
            for k, e in enumerate(ends):
                d, _, _ = point_to_polylines(s.lanes.centerline_m[rows], e)
                near[k] = d.min() <= near_m
            masses.append(float(sc[near].sum()))
        before.append(masses[0])
        after.append(masses[1])
    b, a = np.asarray(before), np.asarray(after)
    return {
        "rate": rate,
        "num_scenes": len(b),
        "mass_near_route_intact": float(b.mean()) if len(b) else float("nan"),
        "mass_near_route_dropped": float(a.mean()) if len(a) else float("nan"),
        "mean_pull": float((a - b).mean()) if len(b) else float("nan"),
        "share_pulled": float(((a - b) > 0.05).mean()) if len(b) else float("nan"),
    }


def run_robustness(
    data: Path,
    specs: list[str],
    out_dir: Path,
    seed: int = 0,
    limit: int | None = None,
    progress: bool = True,
    drop_mode: str = "near-future",
    workers: int = 0,
) -> dict:
    """Sweep (in ``workers`` forked processes when > 1), then write robustness.json, robustness.md
    and robustness.png into ``out_dir``.

    ``drop_mode`` picks where holes go (pih.scene.DROP_MODES); with ``off-route`` the result also
    holds each model's route pull (:func:`route_pull`) at 10 %.
    """
    from pih.scene import DROP_MODES

    if drop_mode not in DROP_MODES:
        raise PiHError(f"unknown --drop-mode {drop_mode!r}; choose one of {', '.join(DROP_MODES)}")
    models = [resolve_spec(s) for s in specs]
    names = [model_name(m) for m in models]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise PiHError(f"two models are named {dup[0]!r}; label them as LABEL=PATH, e.g. {dup[0]}_aug=runs/x/model.pt")
    ss = load_scenes(data, limit, progress=progress)
    sweep = robustness_sweep(ss.scenes, models, seed=seed, progress=progress, drop_mode=drop_mode, workers=workers)
    result: dict[str, Any] = {
        "data": str(data),
        "num_scenes": len(ss.scenes),
        "seed": seed,
        "rates": list(ROBUSTNESS_RATES),
        "drop_mode": drop_mode,
        "models": [model_name(m) for m in models],
        "sweep": sweep,
        "skipped": ss.skipped,
    }
    pull_md = ""
    if drop_mode == "off-route":
        result["route_pull"] = {
            model_name(m): route_pull(ss.scenes, m, seed=seed) for m in models if not isinstance(m, str)
        }
        pull_md = (
            "\n| model | scenes | mass near route, intact | dropped | mean pull |\n|---|---|---|---|---|\n"
            + "".join(
                f"| {n} | {r['num_scenes']} | {r['mass_near_route_intact']:.3f} | {r['mass_near_route_dropped']:.3f} | "
                f"{r['mean_pull']:+.3f} |\n"
                for n, r in result["route_pull"].items()
            )
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(result, out_dir / "robustness.json")
    md = (
        f"# Map-drop robustness\n\nData: `{data}` ({len(ss.scenes)} scenes), map-drop seed {seed}, "
        f"rates {', '.join(f'{r:.0%}' for r in ROBUSTNESS_RATES)}, drop mode `{drop_mode}`.\n"
        + sweep_table(sweep)
        + pull_md
        + "\n![robustness](robustness.png)\n"
    )
    (out_dir / "robustness.md").write_text(md)
    plot_sweep(sweep, out_dir / "robustness.png", title=f"{data} ({len(ss.scenes)} scenes)")
    return result
