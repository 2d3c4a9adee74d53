"""No peeking: perturbing every sample after a window's current step changes no model input.

Run for every reader: AV2 sensor logs (perturbed in the raw feather, then read and cut), the AV2
forecasting scenario (perturbed in the raw parquet), synthetic scenes, and a scene edited in
memory (the feature builder alone).
"""

from __future__ import annotations

import dataclasses
import shutil
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest

from pih.data.av2 import WindowConfig, cut_windows, read_scenario, read_sensor_log
from pih.features import scene_features
from tests.conftest import FORECASTING, SENSOR_LOGS
from tests.helpers import assert_same_model_inputs, straight_scene

assert_same_inputs = assert_same_model_inputs


def assert_future_moved(a, b) -> None:
    fa, fb = scene_features(a), scene_features(b)
    assert not np.allclose(fa.future_xy, fb.future_xy), "the perturbation did not reach the future"


def _shift(col: pa.ChunkedArray, mask: pa.ChunkedArray, by: float) -> pa.ChunkedArray:
    return pc.if_else(mask, pc.add(col, by), col)


def test_feature_builder_reads_no_future_sample():
    scene = straight_scene(speed_mps=12.0, steps=50, observed=20, neighbours=3)
    ag = scene.agents
    fut = np.arange(ag.num_timesteps) > scene.current_step
    rng = np.random.default_rng(0)
    moved = dataclasses.replace(
        ag,
        position_m=np.where(
            (fut[None] & ag.valid)[..., None], ag.position_m + rng.normal(0, 3, ag.position_m.shape), ag.position_m
        ),
        velocity_mps=np.where((fut[None] & ag.valid)[..., None], ag.velocity_mps * -2.0, ag.velocity_mps),
        heading_rad=np.where(fut[None] & ag.valid, ag.heading_rad + 1.0, ag.heading_rad),
    )
    # The stored velocity AT the current step is not an input either (a source may have built it
    # with later samples): features derive velocity from past positions.
    vel = moved.velocity_mps.copy()
    vel[:, scene.current_step] += 5.0
    moved = dataclasses.replace(moved, velocity_mps=vel)
    perturbed = scene.replace(agents=moved)
    assert_same_inputs(scene, perturbed)
    assert_future_moved(scene, perturbed)


@pytest.mark.skipif(not SENSOR_LOGS, reason="real AV2 sensor logs not found")
def test_sensor_log_windows_read_no_future_sample(tmp_path):
    log = SENSOR_LOGS[0]
    cfg = WindowConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = cut_windows(read_sensor_log(log), cfg)
    assert base
    # The window with the fastest focal: where a central difference would show most.
    win = max(base, key=lambda s: np.linalg.norm(s.agents.velocity_mps[s.focal_index, s.current_step]))
    cur_ts = int(win.timestamps_ns[win.current_step])
    copy = tmp_path / log.name
    shutil.copytree(log, copy)
    ann = feather.read_table(copy / "annotations.feather")
    future = pc.greater(ann.column("timestamp_ns").cast(pa.int64()), pa.scalar(cur_ts, pa.int64()))
    for c, by in (("tx_m", 1.0), ("ty_m", -0.7)):
        ann = ann.set_column(ann.schema.get_field_index(c), c, _shift(ann.column(c), future, by))
    feather.write_feather(ann, copy / "annotations.feather")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        moved = {s.scenario_id: s for s in cut_windows(read_sensor_log(copy), cfg)}
    other = moved[win.scenario_id]
    assert_same_inputs(win, other)
    # The stored velocity at the current step is past-only as well (the log reader's own fix).
    f = win.focal_index
    np.testing.assert_array_equal(
        win.agents.velocity_mps[:, : win.num_observed], other.agents.velocity_mps[:, : win.num_observed]
    )
    assert not np.allclose(win.agents.position_m[f, -1], other.agents.position_m[f, -1])


@pytest.mark.skipif(not FORECASTING.is_dir(), reason="real AV2 forecasting scenario not found")
def test_forecasting_scenario_reads_no_future_sample(tmp_path):
    copy = tmp_path / FORECASTING.name
    shutil.copytree(FORECASTING, copy)
    parquet = next(copy.glob("scenario_*.parquet"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = read_scenario(copy)
        table = pq.read_table(parquet)
        future = pc.greater(table.column("timestep"), base.current_step)
        for c, by in (("position_x", 1.0), ("position_y", 0.5), ("velocity_x", 3.0), ("heading", 0.3)):
            table = table.set_column(table.schema.get_field_index(c), c, _shift(table.column(c), future, by))
        pq.write_table(table, parquet)
        moved = read_scenario(copy)
    assert_same_inputs(base, moved)
    assert_future_moved(base, moved)


def test_synthetic_scene_reads_no_future_sample():
    from pih.data import synth

    scene = synth.generate_scene(5, 0, behaviour="left_turn")
    ag = scene.agents
    fut = (np.arange(ag.num_timesteps) > scene.current_step)[None] & ag.valid
    moved = scene.replace(
        agents=dataclasses.replace(
            ag,
            position_m=np.where(fut[..., None], ag.position_m + 2.0, ag.position_m),
            velocity_mps=np.where(fut[..., None], 0.0, ag.velocity_mps),
        )
    )
    assert_same_inputs(scene, moved)
    assert_future_moved(scene, moved)


def test_packed_scene_reads_no_future_sample(tmp_path):
    """Perturb every sample after the current step in the raw .pihscene bytes (checksum redone): no input moves."""
    import json
    import zlib

    from pih.data import packed, synth

    path = packed.write(synth.generate_scene(5, 0, behaviour="left_turn"), tmp_path / "s.pihscene")
    base = packed.read(path)
    buf = bytearray(path.read_bytes())
    _magic, _version, hlen, hcrc, _dcrc = packed.PREAMBLE.unpack_from(buf, 0)
    header = json.loads(bytes(buf[packed.PREAMBLE.size : packed.PREAMBLE.size + hlen]))
    arrays = {
        key: np.frombuffer(buf, dtype=dtype, count=int(np.prod(shape)), offset=offset).reshape(shape)
        for key, dtype, shape, offset in header["arrays"]
    }
    fut = (np.arange(base.num_timesteps) > base.current_step)[None] & arrays["agents.valid"]
    arrays["agents.position_m"][fut] += np.array([1.0, 0.5])
    arrays["agents.velocity_mps"][fut] += 3.0
    arrays["agents.heading_rad"][fut] += 0.3
    start = packed._align(packed.PREAMBLE.size + hlen)
    packed.PREAMBLE.pack_into(buf, 0, packed.MAGIC, packed.VERSION, hlen, hcrc, zlib.crc32(buf[start:]))
    path.write_bytes(buf)
    moved = packed.read(path)
    assert_same_inputs(base, moved)
    assert_future_moved(base, moved)
