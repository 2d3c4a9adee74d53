"""``pih synth --stats``: behaviour mix and constant-velocity difficulty of a data set, beside real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pih.data.av2 import cut_windows, find_scenario_dirs, read_scenario, read_sensor_log
from pih.data.synth.constants import DT_S, SynthError
from pih.scene import Scene


def _cv_endpoint_error(scene: Scene, horizon_steps: int) -> float | None:
    """Constant-velocity endpoint error of the focal: extrapolate the velocity at the current
    step for ``horizon_steps`` steps of 0.1 s; None when the scene is too short or invalid there."""
    c = scene.current_step
    end = c + horizon_steps
    f = scene.focal_index
    if end >= scene.num_timesteps or not (scene.agents.valid[f, c] and scene.agents.valid[f, end]):
        return None
    p, v = scene.agents.position_m[f], scene.agents.velocity_mps[f]
    return float(np.linalg.norm(p[c] + v[c] * horizon_steps * DT_S - p[end]))


def _summary(errors: list[float]) -> dict:
    e = np.asarray(errors, dtype=np.float64)
    if len(e) == 0:
        return {"count": 0, "median_m": None, "mean_m": None}
    return {"count": int(len(e)), "median_m": float(np.median(e)), "mean_m": float(e.mean())}


def _real_scenes(real_dirs: list[Path]) -> list[Scene]:
    """AV2 scenario folders and sensor-log windows found at or below each of ``real_dirs``."""
    scenes: list[Scene] = []
    for root in real_dirs:
        root = Path(root)
        logs = (
            [root]
            if (root / "annotations.feather").is_file()
            else sorted(p.parent for p in root.rglob("annotations.feather"))
        )
        for log in logs:
            scenes += cut_windows(read_sensor_log(log))
        if not logs or any(root.rglob("scenario_*.parquet")):
            scenes += [read_scenario(d) for d in find_scenario_dirs(root)]
    return scenes


def dataset_stats(data_dir: Path, real_dirs: list[Path] | None = None, horizon_steps: int = 30) -> dict:
    """Focal behaviour mix and constant-velocity difficulty of a synthetic data set.

    ``cv_error``: focal endpoint error after ``horizon_steps`` steps (0.1 s each) of
    constant-velocity extrapolation from the current step (num_observed - 1), median and mean
    in metres, overall and per behaviour. With ``real_dirs`` (AV2 scenario folders and/or
    sensor logs, whose windows are cut with :func:`pih.data.av2.cut_windows`) the same figure
    is computed on the real windows, so one can check that synthetic data is not easier.
    """
    import warnings

    from pih.errors import DataRepairWarning

    dirs = find_scenario_dirs(data_dir)
    if not dirs:
        raise SynthError(f"{data_dir}: no scenario folders found")
    counts: dict[str, int] = {}
    errors: list[float] = []
    per_behaviour: dict[str, list[float]] = {}
    agents: list[int] = []
    speeds: list[float] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataRepairWarning)
        for d in dirs:
            scene = read_scenario(d)
            b = str(scene.extras.get("behaviour", "unlabelled"))
            counts[b] = counts.get(b, 0) + 1
            agents.append(scene.agents.num_agents)
            speeds.append(float(np.linalg.norm(scene.agents.velocity_mps[scene.focal_index, scene.current_step])))
            err = _cv_endpoint_error(scene, horizon_steps)
            if err is not None:
                errors.append(err)
                per_behaviour.setdefault(b, []).append(err)
        real = _real_scenes(real_dirs) if real_dirs else []
    n = len(dirs)
    stats = {
        "data_dir": str(data_dir),
        "num_scenes": n,
        "horizon_steps": horizon_steps,
        "behaviour_fraction": {b: counts[b] / n for b in sorted(counts)},
        "behaviour_count": dict(sorted(counts.items())),
        "agents_per_scene_mean": float(np.mean(agents)),
        "focal_speed_mps_median": float(np.median(speeds)),
        "cv_error": _summary(errors),
        "cv_error_by_behaviour": {b: _summary(v) for b, v in sorted(per_behaviour.items())},
    }
    if real_dirs:
        real_err = [e for e in (_cv_endpoint_error(s, horizon_steps) for s in real) if e is not None]
        stats["real"] = {"dirs": [str(p) for p in real_dirs], "num_windows": len(real), "cv_error": _summary(real_err)}
    return stats


def format_stats(stats: dict) -> str:
    """A terminal table of :func:`dataset_stats`."""

    def fmt(x: float | None) -> str:
        return "   -  " if x is None else f"{x:6.2f}"

    h = stats["horizon_steps"] * DT_S
    lines = [
        f"{stats['num_scenes']} scenes in {stats['data_dir']}  "
        f"(mean {stats['agents_per_scene_mean']:.1f} agents, focal median speed "
        f"{stats['focal_speed_mps_median']:.1f} m/s)",
        f"{'behaviour':14s} {'share':>6s} {'count':>6s}  CV {h:.0f} s error: {'median':>6s} {'mean':>6s} m",
    ]
    for b, frac in stats["behaviour_fraction"].items():
        e = stats["cv_error_by_behaviour"].get(b, {})
        lines.append(
            f"{b:14s} {frac * 100:5.1f}% {stats['behaviour_count'][b]:6d}  {'':14s}"
            f"{fmt(e.get('median_m'))} {fmt(e.get('mean_m'))}"
        )
    e = stats["cv_error"]
    lines.append(f"{'synthetic':14s} {'':6s} {e['count']:6d}  {'':14s}{fmt(e['median_m'])} {fmt(e['mean_m'])}")
    if "real" in stats:
        r = stats["real"]["cv_error"]
        lines.append(f"{'real AV2':14s} {'':6s} {r['count']:6d}  {'':14s}{fmt(r['median_m'])} {fmt(r['mean_m'])}")
        if e["median_m"] is not None and r["median_m"] is not None:
            verdict = "harder" if e["median_m"] >= r["median_m"] else "EASIER"
            lines.append(
                f"synthetic is {verdict} than real for constant velocity "
                f"(median {e['median_m']:.2f} vs {r['median_m']:.2f} m)"
            )
    return "\n".join(lines)
