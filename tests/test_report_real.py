"""The real study's config: refused at load when wrong, recognised by its kind; its markdown."""

from __future__ import annotations

import pytest

from pih.errors import PiHError
from pih.report_real import RealReportConfig, is_real_config, load_real_config, render_real_markdown


def test_real_config_is_checked_at_load(tmp_path):
    p = tmp_path / "r.toml"
    with pytest.raises(PiHError, match="unknown recipe 'ft_mirrror'"):
        load_real_config({"kind": "real", "data": "x", "recipes": ["ft_mirrror"]}, p)
    with pytest.raises(PiHError, match="lolo_variant"):
        load_real_config({"kind": "real", "data": "x", "variants": ["road_only"]}, p)
    with pytest.raises(PiHError, match="data"):
        load_real_config({"kind": "real"}, p)
    with pytest.raises(PiHError, match="unknown RealReportConfig fields"):
        load_real_config({"kind": "real", "data": "x", "stepz": 3}, p)
    cfg = load_real_config({"kind": "real", "data": "x", "ft_steps": 7, "train": {"synth_n": 5, "seed": 4}}, p)
    assert cfg.recipe("ft_mirror").mirror_prob == 0.5 and cfg.recipe("ft").steps == 7 and cfg.train.synth_n == 5
    p.write_text('kind = "real"\ndata = "x"\n')
    assert is_real_config(p)
    p.write_text('name = "synthetic"\n')
    assert not is_real_config(p)


def _m(fde: float) -> dict:
    block = {"minADE": fde / 2, "minFDE": fde, "MR": 0.1, "brier_minFDE": fde + 0.5}
    return {"num_scenes": 10, "K6": block, "K1": dict(block, minFDE=2 * fde)}


def _raw(recipe: str, models: dict) -> dict:
    """A study's raw results with one fold and one recipe, as render_real_markdown reads them."""
    return {
        "machine": "test",
        "wall_s": 60.0,
        "real_set": {"logs": [{"name": "a", "source": "s", "city": "c", "windows": 10, "median_speed_mps": 3.0}]},
        "lolo": {
            "pooled": models,
            "folds": [{"log": "a", "num_windows": 10, "metrics": models}],
            "wall_s": {recipe: 6.0},
        },
        "speed_bins": {"edges": [0.0, 2.0, float("inf")], "count": [4, 6], "K1_minFDE": {recipe: [1.0, None]}},
        "synthetic": {recipe: _m(1.2)},
        "num_test_scenes": 3,
        "robustness_relative": {"near-future": {recipe: {f"{r:.2f}": 0.1 for r in (0, 0.02, 0.04, 0.06, 0.08, 0.1)}}},
        "route_pull": {
            recipe: {"num_scenes": 2, "mass_near_route_intact": 0.2, "mass_near_route_dropped": 0.1, "mean_pull": -0.1}
        },
        "pretraining": {"full": {"steps": 3, "batch_size": 2, "wall_s": 60.0}},
        "bundle": {"full": {"wall_s": 6.0}},
    }


def test_markdown_quotes_ratios_against_constant_velocity():
    cfg = RealReportConfig(data="x", recipes=("ft",))
    models = {"synthetic-only": _m(2.0), "ft": _m(1.0), "cv": _m(4.0), "cv-k6": _m(2.0)}
    md = render_real_markdown(cfg, _raw("ft", models))
    assert "| ft | 0.25 | 0.50 | 0.10 |" in md  # K1 2.0 / cv 8.0; K6 1.0 / cv-k6 2.0
    assert "| synthetic-only | 0.50 | 1.00 | 0.10 |" in md
    assert "**pooled**" in md and "+0.10x" in md and "-0.100" in md


def test_second_pretraining_phase_is_checked_and_shown():
    from pathlib import Path

    p_path = "r.toml"
    with pytest.raises(PiHError, match="future-blind"):
        load_real_config(
            {"kind": "real", "data": "x", "refine_steps": 5, "refine_drop_modes": ["near-future"]}, Path(p_path)
        )
    with pytest.raises(PiHError, match="refine_max_drop_rate"):
        load_real_config({"kind": "real", "data": "x", "refine_steps": 5, "refine_max_drop_rate": 0.0}, Path(p_path))
    cfg = RealReportConfig(data="x", recipes=("ft_route",), refine_steps=5, refine_drop_modes=("route",))
    r = cfg.refine_recipe()
    assert (r.steps, r.synthetic_share, r.drop_modes, r.max_drop_rate) == (5, 0.0, ("route",), 0.2)
    assert cfg.recipe("ft_route").drop_modes == ("route",) and cfg.recipe("ft_drop").drop_modes == ("random",)
    assert cfg.recipe("ft_route").drop_rate(0.1) == 0.2 and cfg.recipe("ft_drop").drop_rate(0.1) == 0.1
    models = {"synthetic-only": _m(2.0), "ft_route": _m(1.0), "cv": _m(4.0), "cv-k6": _m(2.0)}
    raw = _raw("ft_route", models)
    raw["pretraining"]["full"].update(refine_steps=5, refine_wall_s=30.0)
    md = render_real_markdown(cfg, raw)
    assert "ended with 5 steps on synthetic scenes" in md and "second pretraining phase `full`: 5 steps" in md
