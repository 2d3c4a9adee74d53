"""Where files come from and go: names read from data never choose where a file goes.

:func:`safe_name` turns any text into one harmless path component; :func:`inside` checks that a
path that is about to be written lies under its folder. Use both for every name that comes from
a scene, an index file or the UI before it becomes part of a path.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import os
import re
import tempfile
import time
from collections.abc import Callable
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


#: Mode of files written by :func:`atomic_write` (mkstemp's 0600 would hide a shared checkpoint).
FILE_MODE = 0o644
#: A temporary file of :func:`atomic_write` older than this was left by a killed process.
STALE_TMP_S = 3600.0


def atomic_write(path: Path | str, write: Callable[[Path], object]) -> Path:
    """Write ``path`` as a whole or not at all: ``write(tmp)`` fills a ``.<name>.*.tmp`` file in
    the same folder, which is then renamed over ``path`` (a reader never sees half a file).

    A failed or interrupted write (any exception, Ctrl-C included) removes its temporary file and
    leaves an existing ``path`` as it was; temporary files of ``path`` that a killed process left
    behind (SIGKILL skips cleanup) are removed once older than :data:`STALE_TMP_S`.
    """
    path = Path(path)
    remove_stale_tmp(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """:func:`atomic_write` of ``data``."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def remove_stale_tmp(path: Path, older_than_s: float = STALE_TMP_S) -> None:
    """Remove the temporary files of ``path`` (:func:`atomic_write`'s names) older than ``older_than_s``."""
    now = time.time()
    for old in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        with contextlib.suppress(OSError):
            if now - old.stat().st_mtime > older_than_s:
                old.unlink()


def sample_scenes_dir() -> Path:
    """The bundled sample scenes: ./sample_scenes of a checkout (or $PIH_SAMPLE_SCENES)."""
    env = os.environ.get("PIH_SAMPLE_SCENES")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent.parent / "sample_scenes"
    if here.is_dir():
        return here
    return Path("sample_scenes")
