"""The CLI: JSON output of `pih scenes info`, one-line errors with exit code 2, eval JSON format."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import FORECASTING, SAMPLE_SCENES

PIH = [sys.executable, "-m", "pih.cli"]


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(PIH + list(args), capture_output=True, text=True, timeout=300, cwd=cwd)


@pytest.mark.skipif(not FORECASTING.is_dir(), reason="real AV2 data not found")
def test_scenes_info_json_on_real_data():
    r = run("scenes", "info", str(FORECASTING.parent), "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout.strip().splitlines()[0])
    assert row["scenario_id"] == FORECASTING.name and row["num_agents"] == 58 and row["focal_id"] == "138951"
    assert row["num_timesteps"] == 110 and row["city"] == "austin" and row["num_lanes"] == 71


def test_errors_are_one_line_with_exit_code_2(tmp_path):
    bad = tmp_path / "scen"
    bad.mkdir()
    (bad / "scenario_x.parquet").write_text("garbage")
    (bad / "log_map_archive_x.json").write_text("{}")
    for args in (
        ("scenes", "info", str(tmp_path / "missing")),
        ("scenes", "info", str(bad), "--json"),
        ("eval", "--data", str(bad), "--checkpoint", str(tmp_path / "none.pt")),
        ("eval", "--data", str(SAMPLE_SCENES), "--baseline", "nope"),
        ("eval", "--data", str(SAMPLE_SCENES), "--baseline", "cv", "--drop-rate", "5"),
    ):
        r = run(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("pih: warning")]
        assert len(lines) == 1 and lines[0].startswith("pih: error: "), (args, r.stderr)
        assert "Traceback" not in r.stderr


def test_eval_json_format(tmp_path):
    out = tmp_path / "m.json"
    r = run("eval", "--data", str(SAMPLE_SCENES), "--baseline", "cv-k6", "--json", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert set(res) >= {"num_scenes", "K6", "K1", "lateral_DE", "drop_rate", "model"}
    assert set(res["K6"]) == {"minADE", "minFDE", "MR", "brier_minFDE"}
    assert all(len(v) == 2 for v in res["lateral_DE"].values())
    assert res["model"] == "cv-k6" and res["num_scenes"] > 0
    # The run's size and speed on stderr (no progress bar when stderr is not a terminal).
    tail = r.stderr.strip().splitlines()[-1]
    assert re.fullmatch(rf"{res['num_scenes']} scenes in [\d.]+ s \(\d+ scenes/s\)", tail), r.stderr
    assert "%|" not in r.stderr


def test_help_explains_every_command():
    r = run("--help")
    for cmd in ("view", "record", "train", "eval", "robustness", "bench", "synth", "scenes", "report", "cache"):
        assert cmd in r.stdout


def test_eval_workers_option(tmp_path):
    """--workers N is passed through (same metrics with 1 and 2); 0 is refused by the parser. The
    forked path itself is tested in tests/test_results.py."""
    outs = []
    for w in ("1", "2"):
        out = tmp_path / f"w{w}.json"
        r = run("eval", "--data", str(SAMPLE_SCENES), "--baseline", "cv-k6", "--workers", w, "--json", str(out))
        assert r.returncode == 0, r.stderr
        outs.append(json.loads(out.read_text()))
    assert outs[0]["K6"] == outs[1]["K6"] and outs[0]["num_scenes"] == 16
    r = run("eval", "--data", str(SAMPLE_SCENES), "--baseline", "cv", "--workers", "0")
    assert r.returncode == 2 and "--workers" in r.stderr and "Traceback" not in r.stderr
