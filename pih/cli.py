"""The ``pih`` command line: one typed entry point for every job of the project.

Errors that come from bad input (PiHError) print one line on stderr and exit with code 2.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from typing import Annotated, Optional

import typer

from pih.errors import PiHError

app = typer.Typer(
    help="PiH: planning-inspired hierarchical trajectory prediction, and its visual debugger.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
scenes_app = typer.Typer(help="Inspect scenario folders.", no_args_is_help=True)
app.add_typer(scenes_app, name="scenes")


def _fail(msg: str) -> None:
    print(f"pih: error: {msg}", file=sys.stderr)
    raise typer.Exit(code=2)


@scenes_app.command("info")
def scenes_info(
    path: Annotated[Path, typer.Argument(help="A scenario folder, or a folder holding many.")],
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per scenario, one per line.")] = False,
) -> None:
    """Summarise scenario folders: id, agents, lanes, timesteps, focal track, city."""
    from pih.data.av2 import find_scenario_dirs, read_scenario

    dirs = find_scenario_dirs(path)
    if not dirs:
        _fail(f"{path}: no scenario folders found")
    failed = 0
    for d in dirs:
        try:
            s = read_scenario(d)
        except PiHError as e:
            print(f"pih: error: {e}", file=sys.stderr)
            failed += 1
            continue
        row = {
            "path": str(d), "scenario_id": s.scenario_id, "num_agents": s.agents.num_agents,
            "num_lanes": s.lanes.num_lanes, "num_timesteps": s.num_timesteps,
            "num_observed": s.num_observed, "focal_id": s.focal_track_id, "city": s.city,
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
    out: Annotated[Optional[Path], typer.Option(help="Folder to write the scenario folders into.")] = None,
    n: Annotated[int, typer.Option(help="Number of scenes to generate.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed; scene i depends only on (seed, i).")] = 0,
    map: Annotated[Optional[Path], typer.Option("--map", help="Populate this AV2 map JSON instead of procedural maps.")] = None,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    stats: Annotated[Optional[Path], typer.Option(help="Report behaviour mix and constant-velocity error of this folder instead of generating.")] = None,
    real: Annotated[Optional[Path], typer.Option(help="Real AV2 data root to compare with (--stats).")] = Path("../shared/data/av2"),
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
    num_observed: Annotated[int, typer.Option(help="Observed steps per window.")] = 20,
    num_future: Annotated[int, typer.Option(help="Future steps per window.")] = 30,
    stride: Annotated[int, typer.Option(help="Steps between window starts.")] = 10,
    min_travel_m: Annotated[float, typer.Option(help="Least distance the focal vehicle travels in a window.")] = 5.0,
) -> None:
    """Cut an AV2 sensor log into forecasting windows, one per moving vehicle and start."""
    from pih.data.av2 import WindowConfig, convert_sensor_log

    cfg = WindowConfig(num_observed=num_observed, num_future=num_future, stride=stride, min_travel_m=min_travel_m)
    paths = convert_sensor_log(log_dir, out, cfg)
    print(f"wrote {len(paths)} windows to {out}")


def main() -> None:
    """Console entry point: run the app, turning project errors into one-line messages."""
    warnings.simplefilter("once")
    warnings.showwarning = lambda message, category, *args, **kw: print(
        f"pih: warning: {message}", file=sys.stderr)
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
