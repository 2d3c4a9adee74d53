"""pih.rows: the per-scene row (identity, target speed) that pih eval writes for every scene."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pih import rows
from pih.features import FeatureConfig
from pih.rows import COLUMNS, empty_row, prepare, target_speed
from tests.helpers import straight_scene


def _target_speed_step_by_step(scene, window_s: float = rows.SPEED_WINDOW_S) -> float:
    """The rule as first written (a Python walk over the steps): the reference."""
    ag, i, t = scene.agents, scene.focal_index, scene.current_step
    ts = scene.timestamps_ns.astype(np.int64)
    lo = ts[t] - int(round(window_s * 1e9)) - 1_000_000
    steps = [j for j in range(t) if ts[j] >= lo and ag.valid[i, j]]
    if not steps or not ag.valid[i, t]:
        return float("nan")
    j = steps[0]
    dt = (ts[t] - ts[j]) * 1e-9
    if dt <= 0:
        return float("nan")
    return float(np.linalg.norm(ag.position_m[i, t] - ag.position_m[i, j]) / dt)


def _with(scene, valid=None, timestamps_ns=None, position_m=None):
    ag = scene.agents
    agents = dataclasses.replace(
        ag,
        valid=ag.valid.copy() if valid is None else valid,
        position_m=ag.position_m.copy() if position_m is None else position_m,
        heading_rad=ag.heading_rad.copy(),
        velocity_mps=ag.velocity_mps.copy(),
        size_m=ag.size_m.copy(),
    )
    ts = scene.timestamps_ns if timestamps_ns is None else timestamps_ns
    return dataclasses.replace(scene, agents=agents, timestamps_ns=ts)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_target_speed_by_hand():
    s = straight_scene(speed_mps=10.0)  # 1 m a step, 0.1 s a step, current step 19
    t = s.current_step
    assert target_speed(s) == pytest.approx(10.0, rel=1e-12)  # step 14 to 19: 5 m in 0.5 s

    valid = s.agents.valid.copy()
    valid[0, : t - 4] = False  # steps before 15 invalid: 15 to 19, 4 m in 0.4 s
    assert target_speed(_with(s, valid=valid)) == pytest.approx(10.0, rel=1e-12)

    valid = s.agents.valid.copy()
    valid[0, :t] = False  # nothing valid before now
    assert math.isnan(target_speed(_with(s, valid=valid)))

    # A step 0.5 s + 0.9 ms back is inside the window (1 ms of slack), 0.5 s + 1.1 ms is not.
    for late_ns, first in ((900_000, t - 5), (1_100_000, t - 4)):
        ts = s.timestamps_ns.copy()
        ts[: t - 4] -= late_ns
        pos = s.agents.position_m.copy()
        pos[0, :, 0] = np.arange(s.num_timesteps) ** 2 * 0.1  # a distinct distance for each start
        got = target_speed(_with(s, timestamps_ns=ts, position_m=pos))
        want = (pos[0, t, 0] - pos[0, first, 0]) / ((ts[t] - ts[first]) * 1e-9)
        assert got == pytest.approx(want, rel=1e-12), late_ns


def test_target_speed_equals_the_step_by_step_rule():
    rng = np.random.default_rng(5)
    base = straight_scene(speed_mps=7.0, steps=60, observed=25)
    checked = 0
    for _ in range(300):
        valid = rng.random(base.agents.valid.shape) < rng.choice([0.2, 0.6, 0.95])
        valid[0, base.current_step] = True  # (a Scene's focal track is valid at the current step)
        ts = np.cumsum(rng.choice([0, 50_000_000, 99_000_000, 100_000_000, 101_500_000], size=base.num_timesteps))
        ts = ts.astype(np.int64) + 10**15
        pos = base.agents.position_m + rng.normal(size=base.agents.position_m.shape)
        pos = np.where(valid[..., None], pos, 0.0)
        try:
            s = _with(base, valid=valid, timestamps_ns=ts, position_m=pos)
        except Exception:  # noqa: BLE001 - a draw the Scene checks refuse (e.g. repeated timestamps)
            continue
        got, want = target_speed(s), _target_speed_step_by_step(s)
        assert type(got) is float and _same(got, want), (got, want)
        checked += 1
    assert checked > 100


def test_prepare_row_columns_and_a_template_that_stays_empty():
    s = straight_scene()
    cfg = FeatureConfig()
    row, f = prepare("some/dir/file.pihscene", s, cfg, "m1", 0.0, 0)
    assert f is not None and list(row) == [c for c, _ in COLUMNS]
    assert row["scenario_id"] == "straight" and row["path"] == "some/dir/file.pihscene" and row["model"] == "m1"
    assert row["error"] == "" and row["lanes_dropped"] == 0 and type(row["lanes_dropped"]) is int
    assert row["drop_rate"] == 0.0 and type(row["drop_rate"]) is float
    assert row["target_id"] == "a0" and row["target_type"] == "vehicle" and row["city"] == "test"
    assert row["target_speed_mps"] == pytest.approx(10.0)
    row["minADE_K6"] = 1.0  # a caller filling in its row must not change the next scene's
    again, _ = prepare("p", s, cfg, "m1", 0.0, 0)
    assert math.isnan(again["minADE_K6"])
    e = empty_row("a/b/broken.pihscene", "unreadable", "m2", 0.1)
    assert list(e) == [c for c, _ in COLUMNS] and e["scenario_id"] == "broken.pihscene" and e["error"] == "unreadable"
    assert all(math.isnan(e[c]) for c, t in COLUMNS if t == "float64" and c != "drop_rate")
    assert e["drop_rate"] == 0.1 and e["lanes_dropped"] == 0
    bad, none = prepare("x/y.pihscene", "cannot read", cfg, "m", 0.0, 0)
    assert none is None and bad["error"] == "cannot read" and bad["scenario_id"] == "y.pihscene"
