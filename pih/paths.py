"""Where files come from and go: names read from data never choose where a file goes.

:func:`safe_name` turns any text into one harmless path component; :func:`inside` checks that a
path that is about to be written lies under its folder. Use both for every name that comes from
a scene, an index file or the UI before it becomes part of a path.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from pih.errors import PiHError

#: Longest name :func:`safe_name` returns (file systems allow 255 bytes; leave room for suffixes).
MAX_NAME = 96
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_name(text: object, max_len: int = MAX_NAME, empty: str = "unnamed") -> str:
    """One path component made of ``[A-Za-z0-9_.-]`` only.

    Runs of other characters (``/``, ``\\``, NUL, spaces, non-ASCII) become one ``_``; leading
    dots and dashes are dropped (no ``..``, no hidden files, no option-like names); an empty result
    becomes ``empty``; names
    longer than ``max_len`` are cut and end with a short hash of the full text (so distinct
    long ids stay distinct). Names that are already safe come back unchanged.
    """
    raw = str(text)
    name = _UNSAFE.sub("_", raw).lstrip(".-")
    name = re.sub(r"\.{2,}", ".", name)  # no ".." anywhere
    if not name or (not name.strip("_") and name != raw):
        name = empty
    if len(name) > max_len:
        digest = hashlib.sha1(raw.encode("utf-8", "surrogatepass")).hexdigest()[:10]
        name = name[: max_len - 11].rstrip(".") + "_" + digest
    return name


def is_safe_name(text: object, max_len: int = 200) -> bool:
    """True if ``text`` is already a safe path component (what :func:`safe_name` keeps as is)."""
    return safe_name(text, max_len=max_len) == str(text)


def inside(root: Path | str, path: Path | str) -> Path:
    """``path`` resolved, if it lies under ``root`` (resolved); otherwise a PiHError.

    Symlinks are followed for the parts that exist, so a link in ``root`` that points elsewhere
    does not pass.
    """
    r = Path(root).resolve()
    p = Path(path)
    if not p.is_absolute():
        p = r / p
    try:
        resolved = p.resolve()
    except (OSError, RuntimeError, ValueError) as e:
        raise PiHError(f"{path}: cannot resolve the path ({e.__class__.__name__})") from None
    if resolved != r and not resolved.is_relative_to(r):
        raise PiHError(f"{path}: refused, it lies outside {r}")
    return resolved


def sample_scenes_dir() -> Path:
    """The bundled sample scenes: ./sample_scenes of a checkout (or $PIH_SAMPLE_SCENES)."""
    import os

    env = os.environ.get("PIH_SAMPLE_SCENES")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent.parent / "sample_scenes"
    if here.is_dir():
        return here
    return Path("sample_scenes")
