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
