"""Shared fixtures: paths to the real AV2 samples and the bundled sample scenes."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data" / "av2"
FORECASTING = SHARED / "forecasting" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SENSOR_LOGS = sorted((SHARED / "sensor").glob("*")) if (SHARED / "sensor").is_dir() else []
SAMPLE_SCENES = ROOT / "sample_scenes"
ARTIFACTS = ROOT / "test-artifacts"


def read_quiet(path):
    from pih.data.av2 import read_scenario

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_scenario(path)


@pytest.fixture(scope="session")
def real_scene():
    if not FORECASTING.is_dir():
        pytest.skip("real AV2 data not found at ../shared/data/av2")
    return read_quiet(FORECASTING)


@pytest.fixture(scope="session")
def sample_scenes():
    from pih.data.av2 import find_scenario_dirs

    dirs = find_scenario_dirs(SAMPLE_SCENES)
    assert dirs, "sample_scenes/ holds no scenario folders"
    return [read_quiet(d) for d in dirs]


@pytest.fixture(autouse=True, scope="session")
def _results_cache(tmp_path_factory):
    """Per-scene results (pih eval --per-scene, the viewer's scenes table) go to a temporary
    cache, never the user's ~/.cache/pih/results."""
    import os

    old = os.environ.get("PIH_RESULTS_CACHE")
    os.environ["PIH_RESULTS_CACHE"] = str(tmp_path_factory.mktemp("results-cache"))
    yield
    if old is None:
        os.environ.pop("PIH_RESULTS_CACHE", None)
    else:
        os.environ["PIH_RESULTS_CACHE"] = old
