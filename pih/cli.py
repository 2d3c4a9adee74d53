"""The ``pih`` command line: one typed entry point for every job of the project.

Errors that come from bad input (PiHError) print one line on stderr and exit with code 2.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path
from typing import Annotated, NoReturn

import typer

from pih.errors import PiHError
from pih.paths import sample_scenes_dir

app = typer.Typer(
    help="PiH: planning-inspired hierarchical trajectory prediction, and its visual debugger.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
scenes_app = typer.Typer(help="Inspect scenario folders.", no_args_is_help=True)
app.add_typer(scenes_app, name="scenes")
anchors_app = typer.Typer(help="Free-move path anchors (K-means over training paths).", no_args_is_help=True)
app.add_typer(anchors_app, name="anchors")
real_app = typer.Typer(
    help="The real-data benchmark: windows of every real log, leave-one-log-out.", no_args_is_help=True
)
app.add_typer(real_app, name="real")

VariantOpt = Annotated[
    str | None,
    typer.Option(
        help="Model variant: full, road_only, free_only, no_temporal, goal_only, goal_only_temporal, fm28, fm38, fm48."
    ),
]
CheckpointOpt = Annotated[Path | None, typer.Option(help="A PiH checkpoint (default: the bundled one).")]
# Window cutting, shared by every command that cuts logs into forecasting windows.
NumObservedOpt = Annotated[int, typer.Option(help="Observed steps per window.")]
NumFutureOpt = Annotated[int, typer.Option(help="Future steps per window.")]
StrideOpt = Annotated[int, typer.Option(help="Steps between window starts (nuScenes: rounded to keyframes).")]
MinTravelOpt = Annotated[float, typer.Option(help="Least distance the focal vehicle travels in a window.")]


def _fail(msg: str) -> NoReturn:
    print(f"pih: error: {msg}", file=sys.stderr)
    raise typer.Exit(code=2)


@scenes_app.command("info")
def scenes_info(
    path: Annotated[
        Path,
        typer.Argument(
            help="A scene (AV2 scenario folder, ScenarioNet .pkl, Argoverse 1 .csv), or a folder holding many."
        ),
    ],
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per scenario, one per line.")] = False,
) -> None:
    """Summarise scenes of any format: id, format, agents, lanes, timesteps, focal track, city."""
    from pih.data import find_scenes, read_scene

    dirs = find_scenes(path)
    if not dirs:
        _fail(f"{path}: no scenes found")
    failed = 0
    for d in dirs:
        try:
            s = read_scene(d)
        except PiHError as e:
            print(f"pih: error: {e}", file=sys.stderr)
            failed += 1
            continue
        row = {
            "path": str(d),
            "format": s.extras.get("format", ""),
            "scenario_id": s.scenario_id,
            "num_agents": s.agents.num_agents,
            "num_lanes": s.lanes.num_lanes,
            "num_timesteps": s.num_timesteps,
            "num_observed": s.num_observed,
            "focal_id": s.focal_track_id,
            "city": s.city,
        }
        if "behaviour" in s.extras:
            row["behaviour"] = s.extras["behaviour"]
        if as_json:
            print(json.dumps(row))
        else:
            print("  ".join(f"{k}={v}" for k, v in row.items()))
    if failed:
        raise typer.Exit(code=2)


@app.command("synth")
def synth_cmd(
    out: Annotated[Path | None, typer.Option(help="Folder to write the scenario folders into.")] = None,
    n: Annotated[int, typer.Option(help="Number of scenes to generate.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed; scene i depends only on (seed, i).")] = 0,
    map: Annotated[
        Path | None, typer.Option("--map", help="Populate this AV2 map JSON instead of procedural maps.")
    ] = None,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    stats: Annotated[
        Path | None,
        typer.Option(help="Report behaviour mix and constant-velocity error of this folder instead of generating."),
    ] = None,
    real: Annotated[
        Path | None,
        typer.Option(
            help="With --stats: also report the constant-velocity error on real data; pass your AV2 data root "
            "(scenario folders and/or sensor logs). Default: none (synthetic figures only)."
        ),
    ] = None,
) -> None:
    """Generate synthetic traffic scenes (AV2 scenario folders), or report statistics of a set."""
    from pih.data import synth

    if stats is not None:
        real_dirs = [real] if real is not None and real.exists() else None
        print(synth.format_stats(synth.dataset_stats(stats, real_dirs)))
        return
    if out is None:
        _fail("give --out DIR to generate, or --stats DIR to report")
    if n <= 0:
        _fail(f"--n must be positive, got {n}")
    paths = synth.generate_dataset(n, seed, out, map_path=map, workers=workers)
    print(f"wrote {len(paths)} scenes to {out}")


@app.command("samples")
def samples_cmd(
    out: Annotated[Path, typer.Option(help="Folder for the sample scenes and index.json.")] = Path("sample_scenes"),
) -> None:
    """Regenerate the bundled sample scenes (deterministic) and their index.json."""
    from pih.data import synth

    print(f"wrote {synth.write_sample_scenes(out)}")


@app.command("convert-av2-sensor")
def convert_sensor_cmd(
    log_dir: Annotated[Path, typer.Argument(help="An AV2 sensor log folder (annotations.feather, poses, map/).")],
    out: Annotated[Path, typer.Option(help="Folder to write the windows into, as AV2 scenario folders.")],
    num_observed: NumObservedOpt = 20,
    num_future: NumFutureOpt = 30,
    stride: StrideOpt = 10,
    min_travel_m: MinTravelOpt = 5.0,
) -> None:
    """Cut an AV2 sensor log into forecasting windows, one per moving vehicle and start."""
    from pih.data.av2 import WindowConfig, convert_sensor_log

    cfg = WindowConfig(num_observed=num_observed, num_future=num_future, stride=stride, min_travel_m=min_travel_m)
    paths = convert_sensor_log(log_dir, out, cfg)
    print(f"wrote {len(paths)} windows to {out}")


@app.command("convert-scenarionet")
def convert_scenarionet_cmd(
    src: Annotated[
        Path, typer.Argument(help="A ScenarioNet .pkl file, or a folder holding some (searched recursively).")
    ],
    out: Annotated[Path, typer.Option(help="Folder to write the windows into, as AV2 scenario folders.")],
    num_observed: NumObservedOpt = 20,
    num_future: NumFutureOpt = 30,
    stride: StrideOpt = 10,
    min_travel_m: MinTravelOpt = 5.0,
) -> None:
    """Cut ScenarioNet scenarios (nuScenes, Waymo, ...) into forecasting windows, one per moving vehicle and start."""
    from pih.data.av2 import WindowConfig
    from pih.data.scenarionet import convert_scenarionet

    if num_observed < 2 or num_future < 1 or stride < 1:
        _fail("--num-observed must be >= 2, --num-future and --stride >= 1")
    cfg = WindowConfig(num_observed=num_observed, num_future=num_future, stride=stride, min_travel_m=min_travel_m)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # repairs are counted in the summary below
        res = convert_scenarionet(src, out, cfg)
    for msg in res.failed:
        print(f"pih: error: {msg}", file=sys.stderr)
    print(f"wrote {len(res.written)} windows from {res.files - len(res.failed)} of {res.files} files to {out}")
    for reason, n in sorted(res.skipped.items()):
        print(f"skipped {n}: {reason}")
    for kind, n in sorted(res.repairs.items()):
        print(f"repaired in {n} file(s): {kind}")
    if res.failed:
        print(f"failed {len(res.failed)} file(s) (see the errors above)")
        raise typer.Exit(code=2)


@app.command("cache")
def cache_cmd(
    data: Annotated[Path, typer.Option(help="Folder of AV2 scenario folders.")],
    out: Annotated[Path, typer.Option(help="Cache folder to (re)write.")],
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    limit: Annotated[int | None, typer.Option(help="Only the first N scenes.")] = None,
    max_drop_rate: Annotated[
        float,
        typer.Option(help="Build a map-drop augmentation cache: each scene's map broken at a rate in [0.02, this]."),
    ] = 0.0,
    drop_seed: Annotated[int, typer.Option(help="Seed of the augmentation rates and lanes.")] = 1,
) -> None:
    """Featurise scenes into a memory-mapped cache that training reads."""
    from pih.cache import build_cache

    n = build_cache(data, out, workers=workers, limit=limit, max_drop_rate=max_drop_rate, drop_seed=drop_seed)
    print(f"cached {n} scenes in {out}")


@app.command("pack")
def pack_cmd(
    data: Annotated[
        Path, typer.Option(help="A scene or a folder of scenes in any format PiH reads (searched recursively).")
    ],
    out: Annotated[Path, typer.Option(help="Folder to write <scenario id>.pihscene files into (must be empty).")],
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Write into a non-empty --out: replace its .pihscene files (other files stay)."
        ),
    ] = False,
) -> None:
    """Pack scenes into .pihscene files: a fast re-readable copy of a dataset read again and again.

    A packed scene reads several times faster than an AV2 scenario, so convert a
    dataset you view or evaluate repeatedly once, then pass --out to pih eval, pih view or pih cache.
    The originals stay the source of truth: re-pack after they change. Unreadable scenes are skipped
    and counted.
    """
    from pih.data.packed import pack_scenes

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a repaired scene is packed as read; its warnings were the reader's
        res = pack_scenes(data, out, workers=max(1, workers), overwrite=overwrite, progress=sys.stderr.isatty())
    size_mb = sum(p.stat().st_size for p in res.written) / 1e6
    total = len(res.written) + len(res.skipped)
    print(f"packed {len(res.written)} of {total} scenes into {out} ({size_mb:.1f} MB)")
    if res.removed:
        print(f"removed {res.removed} stale packed scene(s) from {out}")
    if res.skipped:
        print(f"skipped {len(res.skipped)} unreadable scene(s); the first:", file=sys.stderr)
        for reason in res.skipped[:5]:
            print(f"  {reason}", file=sys.stderr)
    if not res.written:
        _fail(f"no scene under {data} could be read")


@anchors_app.command("fit")
def anchors_fit_cmd(
    cache: Annotated[Path, typer.Option(help="A feature cache (pih cache) of training scenes.")],
    out: Annotated[Path, typer.Option(help="Where to write the anchors (.npy, [K, M, 2] agent frame).")],
    num: Annotated[int, typer.Option(help="Number of free-move anchors (K-means clusters).")] = 64,
    seed: Annotated[int, typer.Option(help="K-means seed.")] = 0,
) -> None:
    """Fit free-move anchors with K-means over the ground-truth paths of moving agents."""
    import numpy as np

    from pih.anchors import fit_free_move_anchors
    from pih.cache import free_move_paths, load_cache

    paths = free_move_paths(load_cache(cache))
    anchors = fit_free_move_anchors(paths, num, seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.save(out, anchors)
    print(f"fitted {num} anchors on {len(paths)} paths -> {out}")


@app.command("train")
def train_cmd(
    cache: Annotated[
        list[Path], typer.Option(help="Training feature cache (pih cache); repeat to read several as one.")
    ],
    out: Annotated[Path, typer.Option(help="Run folder: last.pt (resumable) and model.pt (weights).")],
    val_cache: Annotated[Path | None, typer.Option(help="Validation feature cache.")] = None,
    variant: VariantOpt = "full",
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 20000,
    batch_size: Annotated[int, typer.Option(help="Batch size per process.")] = 64,
    lr: Annotated[float, typer.Option(help="Initial learning rate (cosine schedule).")] = 5e-4,
    seed: Annotated[int, typer.Option(help="Seed of data order, anchors and weights.")] = 0,
    val_every: Annotated[int, typer.Option(help="Validate every N steps.")] = 1000,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads per process.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue out/last.pt exactly.")] = False,
    augment_cache: Annotated[
        Path | None, typer.Option(help="Map-dropped cache of the same scenes (pih cache --max-drop-rate).")
    ] = None,
    map_drop_augment: Annotated[
        float, typer.Option(help="Share of training samples read from --augment-cache (0 = the paper's training).")
    ] = 0.0,
    mix_cache: Annotated[
        list[Path] | None,
        typer.Option(
            help="Second cache(s) drawn at random for --mix-share of the samples (e.g. synthetic beside real)."
        ),
    ] = None,
    mix_share: Annotated[float, typer.Option(help="Share of samples drawn from --mix-cache.")] = 0.0,
    mirror: Annotated[float, typer.Option(help="Share of samples mirrored left-right (driving side included).")] = 0.0,
    init: Annotated[
        Path | None,
        typer.Option(help="Fine-tune: start from this checkpoint's weights and free-move anchors (same variant)."),
    ] = None,
) -> None:
    """Train PiH (or a variant). Run under `torchrun --nproc-per-node N` for data-parallel training."""
    from pih.checkpoint import TrainConfig, variant_config
    from pih.train import train

    cfg = TrainConfig(
        variant=variant or "full",
        model=variant_config(variant or "full"),
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        val_every=val_every,
        map_drop_augment=map_drop_augment,
        mix_share=mix_share,
        mirror_prob=mirror,
        init_checkpoint=str(init) if init else "",
    )
    result = train(
        cfg,
        list(cache),
        out,
        val_cache,
        resume=resume,
        threads=threads,
        augment_cache_path=augment_cache,
        mix_cache_path=list(mix_cache) if mix_cache else None,
    )
    print(f"wrote {result.checkpoint}")


@app.command("eval")
def eval_cmd(
    data: Annotated[
        Path, typer.Option(help="Folder of scenes to score, in any format PiH reads (AV2, ScenarioNet, AV1, packed).")
    ],
    checkpoint: CheckpointOpt = None,
    variant: VariantOpt = None,
    baseline: Annotated[str | None, typer.Option(help="Score a baseline instead: cv (K=1) or cv-k6.")] = None,
    drop_rate: Annotated[float, typer.Option(help="Map-drop protocol rate, a fraction (0.1 = 10 %).")] = 0.0,
    seed: Annotated[int, typer.Option(help="Map-drop seed.")] = 0,
    limit: Annotated[int | None, typer.Option(help="Only the first N scenes.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics JSON here.")] = None,
    per_scene: Annotated[
        Path | None,
        typer.Option(
            "--per-scene",
            help="Also write one row per scene (Parquet): id, path, format, city, behaviour, target type "
            "and speed, K=6/K=1 metrics, lateral DE, top score, lanes dropped, model, drop rate, error. "
            "Unscorable scenes are rows with their error; pooled metrics are the means of the others.",
        ),
    ] = None,
    cache_dir: Annotated[
        Path | None,
        typer.Option(
            help="With --per-scene: results cache folder (default ~/.cache/pih/results or $PIH_RESULTS_CACHE); "
            "keyed by scene files, checkpoint bytes and settings."
        ),
    ] = None,
    no_cache: Annotated[
        bool, typer.Option("--no-cache", help="With --per-scene: neither read nor write the cache.")
    ] = False,
    workers: Annotated[
        int | None,
        typer.Option(
            help="Worker processes, each reading, featurising and scoring whole batches with one torch thread "
            "(default: one per CPU core this process may use; 1 = everything in this process).",
            min=1,
        ),
    ] = None,
) -> None:
    """minADE/minFDE/MR at K=6 and K=1, brier-minFDE and lateral DE of a model or baseline."""
    from pih.evaluate import evaluate, model_name, resolve_model, write_json

    n_workers = workers if workers is not None else _usable_cpus()
    model = resolve_model(checkpoint, variant, baseline)
    t_start = time.perf_counter()
    hit = False
    if per_scene is not None:
        from pih.results import per_scene_results, scored, summary_from_rows, write_rows

        if per_scene.suffix != ".parquet":
            _fail(f"--per-scene {per_scene}: the file name must end in .parquet")
        rows, hit = per_scene_results(
            data,
            model,
            drop_rate=drop_rate,
            seed=seed,
            limit=limit,
            cache=False if no_cache else cache_dir,
            progress=sys.stderr.isatty(),
            workers=n_workers,
        )
        try:
            write_rows(rows, per_scene)
        except OSError as e:
            _fail(f"--per-scene {per_scene}: cannot write ({e.strerror or e})")
        bad = [r for r in rows if r["error"]]
        res = summary_from_rows(rows)
        res.update(
            {
                "drop_rate": drop_rate,
                "model": model_name(model),
                "data": str(data),
                "skipped": [f"{r['path']}: {r['error']}" for r in bad],
            }
        )
        print(
            f"wrote {len(rows)} rows ({len(scored(rows))} scored) to {per_scene}" + (" (from cache)" if hit else ""),
            file=sys.stderr,
        )
    else:
        res = evaluate(
            data, model, drop_rate=drop_rate, seed=seed, limit=limit, workers=n_workers, progress=sys.stderr.isatty()
        )
    if json_out:
        write_json(res, json_out)
    k6, k1 = res["K6"], res["K1"]
    print(
        f"{res['model']} on {res['num_scenes']} scenes (drop {drop_rate:.0%}): "
        f"K6 minADE {k6['minADE']:.3f} minFDE {k6['minFDE']:.3f} MR {k6['MR']:.3f} brier {k6['brier_minFDE']:.3f} | "
        f"K1 minADE {k1['minADE']:.3f} minFDE {k1['minFDE']:.3f} MR {k1['MR']:.3f}"
    )
    lat = "  ".join(
        f"{k}m {v[0]:.2f} (n={v[1]})" if v[0] is not None else f"{k}m - (n=0)" for k, v in res["lateral_DE"].items()
    )
    print(f"lateral DE: {lat}")
    if res["skipped"]:
        print(f"skipped {len(res['skipped'])} unreadable scenes", file=sys.stderr)
    took = time.perf_counter() - t_start
    n_all = res["num_scenes"] + len(res["skipped"])
    print(
        f"{n_all} scenes in {took:.1f} s"
        + (" (from the results cache)" if hit else f" ({n_all / max(took, 1e-9):.0f} scenes/s)"),
        file=sys.stderr,
    )


def _usable_cpus() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity masks (macOS, Windows)
        return max(1, os.cpu_count() or 1)


@app.command("robustness")
def robustness_cmd(
    data: Annotated[
        Path, typer.Option(help="Folder of scenes to score, in any format PiH reads (AV2, ScenarioNet, AV1, packed).")
    ],
    out: Annotated[Path, typer.Option(help="Folder for robustness.json / .md / .png.")] = Path("reports/robustness"),
    model: Annotated[
        list[str] | None,
        typer.Option(
            help="Models to compare (repeatable): full, road_only (bundled), cv, cv-k6, or a checkpoint path; "
            "LABEL=PATH names a checkpoint in the tables."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Map-drop seed.")] = 0,
    limit: Annotated[int | None, typer.Option(help="Only the first N scenes.")] = None,
    drop_mode: Annotated[
        str,
        typer.Option(
            help="Where holes go: near-future (the protocol: lanes near the ground-truth "
            "future), off-route (lanes along a route the agent does not take; also "
            "reports the pull of mass toward it) or random (future-blind)."
        ),
    ] = "near-future",
    workers: Annotated[
        int | None,
        typer.Option(
            help="Worker processes, each breaking the maps of its share of the scenes and scoring them at every "
            "rate with one torch thread (default: one per CPU core this process may use; 1 = in this process).",
            min=1,
        ),
    ] = None,
) -> None:
    """Map-drop sweep 0-10 %: table and plot of each metric's relative increase."""
    from pih.checkpoint import BUNDLED
    from pih.robustness import run_robustness, sweep_table

    n_workers = workers if workers is not None else _usable_cpus()
    res = run_robustness(
        data, model or list(BUNDLED), out, seed=seed, limit=limit, drop_mode=drop_mode, workers=n_workers
    )
    print(sweep_table(res["sweep"]))
    for name, r in res.get("route_pull", {}).items():
        print(
            f"{name}: off-route pull {r['mean_pull']:+.3f} (mass near the dropped route "
            f"{r['mass_near_route_intact']:.3f} -> {r['mass_near_route_dropped']:.3f}, {r['num_scenes']} scenes)"
        )
    print(f"wrote {out}/robustness.json, robustness.md, robustness.png")


@app.command("report")
def report_cmd(
    config: Annotated[Path, typer.Option(help="Report config (TOML), e.g. configs/report_synthetic.toml.")],
    out: Annotated[Path, typer.Option(help="Folder for report.md, figures and results.json.")],
) -> None:
    """Reproduce the paper's tables and robustness figure: data, training, scoring, one report."""
    from pih.report import load_config, run_report
    from pih.report_real import is_real_config, load_real_config, run_real_report

    if is_real_config(config):
        import tomllib

        run_real_report(load_real_config(tomllib.loads(config.read_text()), config), out)
        return
    run_report(load_config(config), out)


@app.command("bench")
def bench_cmd(
    scenes: Annotated[Path | None, typer.Option(help="Scenes to run on (default: the bundled sample scenes).")] = None,
    checkpoint: CheckpointOpt = None,
    repeats: Annotated[int, typer.Option(help="Batch-1 predictions to take the median of.")] = 100,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures here.")] = None,
) -> None:
    """Latency per stage, throughput, FLOPs vs matmul rate, training samples/s."""
    from pih.bench import default_bench_scenes, run_bench
    from pih.evaluate import write_json
    from pih.predictor import Predictor

    res = run_bench(
        Predictor.from_checkpoint(checkpoint), default_bench_scenes(scenes or sample_scenes_dir()), repeats=repeats
    )
    if json_out:
        write_json(res, json_out)
    print(json.dumps(res, indent=2))


@app.command("view")
def view_cmd(
    scenes: Annotated[
        Path | None, typer.Option(help="Folder of scenario folders (default: bundled sample scenes).")
    ] = None,
    checkpoint: CheckpointOpt = None,
    compare_checkpoint: Annotated[
        Path | None,
        typer.Option(help="Model for the robustness compare mode (default: the bundled road-following-only variant)."),
    ] = None,
    host: Annotated[str, typer.Option(help="Interface to bind; 127.0.0.1 keeps the app local.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port (a busy port moves to the next free one).")] = 8080,
    record_dir: Annotated[Path, typer.Option(help="Where the Record button writes .rrd files.")] = Path("recordings"),
    session_recording: Annotated[
        bool,
        typer.Option(
            "--session-recording/--no-session-recording",
            help="Log every new prediction to a session .rrd in --record-dir (an `edit` timeline).",
        ),
    ] = True,
    session_recording_max_mb: Annotated[
        float, typer.Option(help="Stop the session recording (the file stays complete) once it reaches this size.")
    ] = 200.0,
    scenes_table: Annotated[
        bool,
        typer.Option(
            "--scenes-table/--no-scenes-table",
            help="Score every scene with both models in the background for the Dataset / Scenes panels.",
        ),
    ] = True,
    results_cache: Annotated[
        Path | None,
        typer.Option(help="Per-scene results cache folder (default ~/.cache/pih/results or $PIH_RESULTS_CACHE)."),
    ] = None,
    table_workers: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Worker processes that fill the scenes table (default: one per core, at most 4, from 256 scenes "
            "on; 0: in the viewer's process).",
        ),
    ] = None,
) -> None:
    """Open the interactive debugger: browse scenes, inspect each PiH stage, break the map live."""
    from viewer.app import serve

    if not session_recording_max_mb > 0:
        _fail(f"--session-recording-max-mb must be > 0 (got {session_recording_max_mb})")
    serve(
        scenes_dir=scenes or sample_scenes_dir(),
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


@app.command("record")
def record_cmd(
    scene_dirs: Annotated[list[Path], typer.Argument(help="Scenario folders (or folders holding them).")],
    out: Annotated[Path, typer.Option(help="Output .rrd file.")],
    checkpoint: CheckpointOpt = None,
    drop_sweep: Annotated[
        bool, typer.Option("--drop-sweep", help="Also log each map-drop rate on a drop_rate timeline.")
    ] = False,
) -> None:
    """Write a Rerun recording of every PiH stage for the given scenes."""
    from pih.record import record_scenes

    path = record_scenes(scene_dirs, out, checkpoint=checkpoint, drop_sweep=drop_sweep)
    print(f"wrote {path}")


@real_app.command("build")
def real_build_cmd(
    data: Annotated[
        Path, typer.Option(help="Data root: AV2 sensor logs, AV2 scenarios, ScenarioNet files (any depth).")
    ],
    out: Annotated[Path, typer.Option(help="Folder for the windows, one sub-folder per log, and real_set.json.")],
    num_observed: NumObservedOpt = 20,
    num_future: NumFutureOpt = 30,
    stride: StrideOpt = 10,
    min_travel_m: MinTravelOpt = 5.0,
) -> None:
    """Cut every real log under DATA into windows (every moving vehicle a target), grouped by log."""
    from pih.data.av2 import WindowConfig
    from pih.realbench import build_real_set

    cfg = WindowConfig(num_observed=num_observed, num_future=num_future, stride=stride, min_travel_m=min_travel_m)
    summary = build_real_set(data, out, cfg)
    for e in summary["logs"]:
        extra = f", skipped {len(e['skipped'])} files ({e['skipped'][0]})" if e["skipped"] else ""
        print(f"{e['name']}: {e['windows']} windows ({e['source']}, {e['city']}){extra}")
    print(f"wrote {sum(e['windows'] for e in summary['logs'])} windows of {len(summary['logs'])} logs to {out}")


@real_app.command("lolo")
def real_lolo_cmd(
    real: Annotated[Path, typer.Option(help="A real set (pih real build).")],
    base: Annotated[Path, typer.Option(help="The synthetic-pretrained checkpoint every fold starts from.")],
    synthetic_cache: Annotated[list[Path], typer.Option(help="Synthetic feature cache(s) mixed into fine-tuning.")],
    work: Annotated[Path, typer.Option(help="Work folder: per-log caches and per-fold runs.")],
    out: Annotated[Path, typer.Option(help="Where to write lolo.json and lolo.md.")],
    name: Annotated[str, typer.Option(help="Recipe name (a run folder per fold under WORK/NAME).")] = "real-ft",
    steps: Annotated[int, typer.Option(help="Fine-tuning steps per fold.")] = 400,
    lr: Annotated[float, typer.Option(help="Fine-tuning learning rate (cosine).")] = 2e-4,
    synthetic_share: Annotated[float, typer.Option(help="Share of each batch drawn from the synthetic cache.")] = 0.5,
    mirror: Annotated[float, typer.Option(help="Share of samples mirrored left-right.")] = 0.0,
    fold: Annotated[list[str] | None, typer.Option(help="Only these held-out logs (repeatable).")] = None,
) -> None:
    """Leave-one-log-out: fine-tune on all logs but one (plus synthetic), score the held-out one."""
    from dataclasses import asdict

    from pih.realbench import FineTuneRecipe, lolo_table, pooled, run_lolo

    recipe = FineTuneRecipe(name=name, steps=steps, lr=lr, synthetic_share=synthetic_share, mirror_prob=mirror)
    folds = run_lolo(real, base, list(synthetic_cache), work, recipe, folds=fold)
    from pih.baselines import BASELINES

    models = [name, "synthetic-only", *BASELINES]
    table = lolo_table(folds, models)
    out.mkdir(parents=True, exist_ok=True)
    (out / "lolo.json").write_text(
        json.dumps(
            {
                "recipe": asdict(recipe),
                "base": str(base),
                "real": str(real),
                "folds": [asdict(f) for f in folds],
                "pooled": {m: pooled(folds, m) for m in models},
            },
            indent=2,
        )
    )
    (out / "lolo.md").write_text(table)
    print(table)


def main() -> None:
    """Console entry point: run the app, turning project errors into one-line messages."""
    from pih.runtime import tune_allocator

    tune_allocator()
    warnings.simplefilter("once")
    warnings.showwarning = lambda message, category, *args, **kw: print(f"pih: warning: {message}", file=sys.stderr)
    try:
        app()
    except PiHError as e:
        print(f"pih: error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("pih: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
