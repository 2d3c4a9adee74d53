"""Names from data never choose where a file goes: pih.paths.safe_name / inside, and the
writers that use them."""

from __future__ import annotations

import os

import pytest

from pih.errors import DataFormatError, PiHError
from pih.paths import MAX_NAME, inside, is_safe_name, safe_name
from tests.helpers import straight_scene

EVIL = ["../../x", "/abs/x", "a\x00b", "", "..", ".", "...", "..\\..\\x", "a/../../b", " ", "\x00", "é/ü"]


@pytest.mark.parametrize("text", EVIL)
def test_safe_name_is_one_harmless_component(text, tmp_path):
    name = safe_name(text)
    assert name and name not in (".", "..") and ".." not in name and not name.startswith(".")
    assert all(c.isascii() and (c.isalnum() or c in "_.-") for c in name)
    assert os.path.basename(name) == name and len(name) <= MAX_NAME
    assert (tmp_path / name).resolve().parent == tmp_path.resolve()
    assert not is_safe_name(text)


def test_safe_name_keeps_safe_ids_and_bounds_long_ones():
    for ok in ("synth_101_000000", "0a1b2c3d-4e5f-6789-abcd-ef0123456789", "scene.v2"):
        assert safe_name(ok) == ok and is_safe_name(ok)
    a, b = safe_name("x" * 500 + "a"), safe_name("x" * 500 + "b")
    assert len(a) <= MAX_NAME and len(b) <= MAX_NAME and a != b


def test_inside_refuses_paths_outside_the_folder(tmp_path):
    root = tmp_path / "rec"
    root.mkdir()
    assert inside(root, root / "a.rrd") == (root / "a.rrd").resolve()
    assert inside(root, "sub/a.rrd") == (root / "sub" / "a.rrd").resolve()
    for bad in (root / ".." / "x", "/etc/passwd", "../../x"):
        with pytest.raises(PiHError, match="outside"):
            inside(root, bad)
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(PiHError, match="outside"):
        inside(root, root / "link" / "x")
    with pytest.raises(PiHError):
        inside(root, root / "a\x00b")


@pytest.mark.parametrize("sid", ["../../x", "/abs/x", "a\x00b", ""])
def test_write_scenario_refuses_unsafe_ids(sid, tmp_path):
    from pih.data.av2 import write_scenario

    out = tmp_path / "deep" / "out"
    with pytest.raises(DataFormatError, match="not a safe file name"):
        write_scenario(straight_scene(speed_mps=5.0).replace(scenario_id=sid), out)
    assert not (tmp_path / "x").exists() and not (tmp_path / "deep" / "x").exists()
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
