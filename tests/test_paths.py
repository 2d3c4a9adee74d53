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


# ------------------------------------------------------------------------------ atomic writes


def test_atomic_write_replaces_whole_files_and_sets_a_readable_mode(tmp_path):
    from pih.paths import FILE_MODE, atomic_write, atomic_write_bytes

    target = tmp_path / "out.bin"
    atomic_write_bytes(target, b"first")
    atomic_write(target, lambda tmp: tmp.write_bytes(b"second"))
    assert target.read_bytes() == b"second"
    assert (target.stat().st_mode & 0o777) == FILE_MODE
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()])
def test_a_failed_atomic_write_keeps_the_old_file_and_no_temp(tmp_path, error):
    from pih.paths import atomic_write, atomic_write_bytes

    target = tmp_path / "out.bin"
    atomic_write_bytes(target, b"old")

    def half_then_fail(tmp):
        tmp.write_bytes(b"half")
        raise error

    with pytest.raises(type(error)):
        atomic_write(target, half_then_fail)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_atomic_write_sweeps_only_stale_temps_of_its_own_file(tmp_path):
    from pih.paths import STALE_TMP_S, atomic_write_bytes

    old = os.path.getmtime(tmp_path) - STALE_TMP_S - 60
    stale = tmp_path / ".out.bin.killed.tmp"  # a writer killed an hour ago
    fresh = tmp_path / ".out.bin.running.tmp"  # a writer still at work
    other = tmp_path / ".other.bin.killed.tmp"  # another file's
    for p in (stale, fresh, other):
        p.write_bytes(b"half")
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    atomic_write_bytes(tmp_path / "out.bin", b"x")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([fresh.name, other.name, "out.bin"])
