"""Checkpoints are data, not code: a pickle that asks for anything beyond tensors and plain
containers is refused before it runs; what pih writes (optimiser, scheduler, numpy numbers in
the history) loads with weights_only; an interrupted write leaves no temporary file."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pih.checkpoint import (
    BUNDLED,
    FORMAT,
    VERSION,
    TrainConfig,
    bundled_checkpoint,
    load_model,
    read_checkpoint,
    save_checkpoint,
    variant_config,
)
from pih.errors import CheckpointError
from pih.model import PiH
from tests.conftest import SAMPLE_SCENES


class _WritesMarker:
    """Unpickling this runs ``touch <marker>`` (what a malicious checkpoint would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(path: Path, marker: Path) -> Path:
    torch.save(
        {"format": FORMAT, "version": VERSION, "train_config": {}, "state_dict": {}, "extra": _WritesMarker(marker)},
        path,
    )
    return path


def _small_model() -> tuple[PiH, TrainConfig]:
    cfg = TrainConfig(variant="road_only", model=variant_config("road_only"))
    return PiH(cfg.model, None), cfg


def test_crafted_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "marker"
    ckpt = _crafted(tmp_path / "evil.pt", marker)
    for load in (read_checkpoint, load_model):
        with pytest.raises(CheckpointError, match="refusing to load: the checkpoint holds Python objects") as e:
            load(ckpt)
        assert "\n" not in str(e.value) and "posix.system" in str(e.value)
    assert not marker.exists()


def test_pih_eval_refuses_a_crafted_checkpoint(tmp_path):
    marker = tmp_path / "marker"
    ckpt = _crafted(tmp_path / "evil.pt", marker)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pih.cli",
            "eval",
            "--data",
            str(SAMPLE_SCENES / "synth_101_000000"),
            "--checkpoint",
            str(ckpt),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("pih: warning")]
    assert len(lines) == 1 and lines[0].startswith("pih: error: ") and "refusing to load" in lines[0], r.stderr
    assert not marker.exists()


@pytest.mark.parametrize("variant", sorted(BUNDLED))
def test_bundled_checkpoints_load_weights_only(variant):
    path = bundled_checkpoint(variant)
    if not path.is_file():
        pytest.skip("bundled checkpoint not in this checkout")
    torch.load(path, map_location="cpu", weights_only=True)
    model, cfg, _ = load_model(path)
    assert cfg.variant == variant


def test_training_state_and_numpy_history_load_weights_only(tmp_path):
    model, cfg = _small_model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=10, eta_min=1e-5)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    sched.step()
    history = [
        {
            "step": np.int64(3),
            "loss": {"total": np.float32(1.5)},
            "val": {"K6": {"minADE": np.float64(2.0)}},
            "arr": np.arange(3),
        }
    ]
    save_checkpoint(tmp_path / "last.pt", model, cfg, 3, history, opt, sched)
    torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=True)
    payload = read_checkpoint(tmp_path / "last.pt")
    assert payload["history"] == [{"step": 3, "loss": {"total": 1.5}, "val": {"K6": {"minADE": 2.0}}, "arr": [0, 1, 2]}]
    opt2 = torch.optim.Adam(model.parameters(), lr=1e-3)
    opt2.load_state_dict(payload["optimizer"])
    sched2 = torch.optim.lr_scheduler.CosineAnnealingLR(opt2, T_max=10, eta_min=1e-5)
    sched2.load_state_dict(payload["scheduler"])
    assert sched2.last_epoch == 1


def test_interrupted_write_leaves_no_tmp(tmp_path, monkeypatch):
    model, cfg = _small_model()
    save_checkpoint(tmp_path / "model.pt", model, cfg, 0, [])
    before = (tmp_path / "model.pt").read_bytes()

    def interrupted(obj, f, *a, **k):
        Path(f).write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path / "model.pt", model, cfg, 1, [])
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]
    assert (tmp_path / "model.pt").read_bytes() == before
    # A temp file left by a killed process (no cleanup ran) is removed by a later save once stale.
    stale = tmp_path / ".model.pt.abc123.tmp"
    stale.write_bytes(b"half")
    old = time.time() - 7200
    os.utime(stale, (old, old))
    save_checkpoint(tmp_path / "model.pt", model, cfg, 2, [])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]
