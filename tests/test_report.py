"""`pih report` end to end on a tiny synthetic study: data, caches, training, tables, figures."""

from __future__ import annotations

import json

import pytest

from pih.errors import PiHError
from pih.report import DataSpec, ReportConfig, load_config, run_report
from tests.conftest import ROOT, SHARED


def test_shipped_configs_parse():
    cpu = load_config(ROOT / "configs" / "report_synthetic.toml")
    gpu = load_config(ROOT / "configs" / "report_argoverse_gpu.toml")
    assert cpu.nproc == 1 and cpu.train.synth_n > 0
    assert (gpu.nproc, gpu.batch_size, gpu.steps, gpu.lr) == (4, 16, 50000, 1e-4)
    assert {"full", "road_only", "goal_only", "goal_only_temporal", "fm28", "fm38", "fm48"} <= set(cpu.variants)


def test_bad_config(tmp_path):
    (tmp_path / "c.toml").write_text("steps = [")
    with pytest.raises(PiHError, match="not valid TOML"):
        load_config(tmp_path / "c.toml")
    (tmp_path / "c.toml").write_text("stepz = 3")
    with pytest.raises(PiHError, match="unknown ReportConfig fields"):
        load_config(tmp_path / "c.toml")
    (tmp_path / "c.toml").write_text('augment_variants = ["ful"]')
    with pytest.raises(PiHError, match=r"c.toml: augment_variants: unknown variant 'ful'"):
        load_config(tmp_path / "c.toml")
    (tmp_path / "c.toml").write_text('augment_variants = ["full"]\nmap_drop_augment = 0.0')
    with pytest.raises(PiHError, match=r"map_drop_augment = 0.0 is outside"):
        load_config(tmp_path / "c.toml")


@pytest.mark.slow
def test_tiny_report_end_to_end(tmp_path):
    cfg = ReportConfig(
        name="tiny",
        work_dir=str(tmp_path / "work"),
        variants=("full", "road_only", "goal_only"),
        train=DataSpec(name="train", synth_n=90, seed=11),
        val=DataSpec(name="val", synth_n=8, seed=12),
        test=DataSpec(name="test", synth_n=10, seed=13),
        real_data=str(SHARED) if SHARED.is_dir() else "",
        steps=2,
        batch_size=4,
        val_every=2,
        workers=1,
        threads=1,
        augment_variants=("road_only",),
    )
    raw = run_report(cfg, tmp_path / "out", progress=False)
    md = (tmp_path / "out" / "report.md").read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "Table 4", "Figure 4"):
        assert heading in md
    assert (tmp_path / "out" / "robustness.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert set(saved["results"]) == {"full", "road_only", "goal_only", "road_only_aug", "cv", "cv-k6"}
    assert saved["num_test_scenes"] == 10 and set(saved["robustness"]) == {"full", "road_only", "goal_only", "cv-k6"}
    # The augmented run reads the map-dropped cache and is reported beside its paper-trained twin.
    assert set(saved["robustness_augmented"]) == {"road_only", "road_only_aug"}
    assert "map-drop augmentation" in md and (tmp_path / "out" / "robustness_augmented.png").is_file()
    aug_meta = json.loads((tmp_path / "work" / "cache" / "train_seed11_n90_mapdrop" / "meta.json").read_text())
    assert aug_meta["max_drop_rate"] == 0.1 and aug_meta["drop_seed"] == 1
    assert saved["runs"]["road_only_aug"]["checkpoint"].endswith("runs_aug/road_only/model.pt")
    if SHARED.is_dir():
        assert "Real data" in md and saved["real"]["_num_scenes"] > 100
    # A second run reuses data, caches and the trained runs.
    raw2 = run_report(cfg, tmp_path / "out2", progress=False)
    assert raw2["runs"]["full"]["wall_s"] == raw["runs"]["full"]["wall_s"]
