"""The scenes a viewer serves: every scenario folder under one root, read once and cached.

Unreadable folders stay in the list with their one-line error and are skipped by prev/next;
a path coming from the UI can only name a folder under the root.
"""

from __future__ import annotations

import json
import os
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from pih.data import find_scenes, read_scene
from pih.errors import DataFormatError, PiHError
from pih.scene import Scene

#: A folder of at most this many scenes is read at start-up, so that broken ones are listed as
#: broken at once; a larger one is read on demand (the scenes table finds its broken scenes in the
#: background) so that the first scene shows within seconds even for 25,000 scenes.
EAGER_LIMIT = 64
CACHE_SIZE = 256
LINKED_OUT = "refused: a symlink to somewhere outside the scenes folder"


def one_line(err: BaseException) -> str:
    """A one-line message for any error (PiHErrors already are one line)."""
    msg = str(err).strip().splitlines()[0] if str(err).strip() else ""
    if isinstance(err, PiHError):
        return msg or err.__class__.__name__
    return f"{err.__class__.__name__}: {msg}" if msg else err.__class__.__name__


def read_entry_scene(path: Path, root: Path) -> Scene:
    """``read_scene(path)`` with its warnings silenced; any failure (a reader bug included: it
    must not take the app down) is a PiHError with a one-line message, ``root`` stripped from its
    paths. The catalog and the scenes table's worker processes read with it."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return read_scene(path)
    except Exception as e:
        raise PiHError(one_line(e).replace(str(root) + "/", "")) from None


@dataclass
class SceneEntry:
    path: Path  # resolved
    name: str  # relative to the root (posix)
    title: str = ""
    description: str = ""
    behaviour: str = ""
    error: str | None = None

    @property
    def label(self) -> str:
        if self.error:
            return f"⚠ {self.name} — {self.error}"
        return f"{self.title} — {self.name}" if self.title else self.name


def _resolved_under(root: Path, path: Path) -> Path:
    """``path.resolve()`` for a path found under the resolved ``root``, with one lstat per
    component below the root instead of a full realpath (25,000 scenes list in a fraction of
    the time); any symlink among those components falls back to the full resolve."""
    base, full = str(root), str(path)
    p = base
    for part in full[len(base) :].strip(os.sep).split(os.sep):
        p = os.path.join(p, part)
        if os.path.islink(p):
            return path.resolve()
    return path


class SceneCatalog:
    """Scenario folders under ``root`` with their index.json metadata; ``scene(i)`` is cached."""

    def __init__(self, root: Path | str, eager: bool = True) -> None:
        self.root = Path(root).expanduser().resolve()
        if not self.root.exists():
            raise DataFormatError(root, "no such file or directory")
        if not self.root.is_dir():
            raise DataFormatError(root, "not a directory")
        found = find_scenes(self.root)
        real = {d: _resolved_under(self.root, d) for d in found}
        root_s = str(self.root)
        inside = {d: str(r) == root_s or str(r).startswith(root_s + os.sep) for d, r in real.items()}
        dirs = [r for d, r in real.items() if inside[d]]
        # A scene that is a symlink to somewhere outside the root is listed, refused, never read.
        linked_out = sorted({d for d in real if not inside[d]})
        broken = self._broken_looking_dirs(set(dirs))
        if broken or len(set(dirs)) != len(dirs) or any(r != d for d, r in real.items()):
            dirs = sorted(set(dirs) | set(broken))  # else: already sorted, as find_scenes returns them
        if not dirs and not linked_out:
            raise DataFormatError(root, "no scenario folders found")
        self.index_note = ""
        meta = self._read_index()
        self.entries: list[SceneEntry] = []
        prefix = len(str(self.root)) + 1
        for d in dirs:
            name = str(d)[prefix:].replace(os.sep, "/") if d != self.root else d.name
            m = meta.get(d.name, {})
            self.entries.append(
                SceneEntry(
                    d,
                    name,
                    str(m.get("title", "") or ""),
                    str(m.get("description", "") or ""),
                    str(m.get("behaviour", "") or ""),
                )
            )
        for d in linked_out:
            self.entries.append(SceneEntry(d, d.relative_to(self.root).as_posix(), error=LINKED_OUT))
        self._cache: OrderedDict[int, Scene] = OrderedDict()
        self._lock = threading.Lock()
        if eager and len(self.entries) <= EAGER_LIMIT:
            for i in range(len(self.entries)):
                try:
                    self.scene(i)
                except PiHError:
                    pass

    def _broken_looking_dirs(self, known: set[Path]) -> list[Path]:
        """Children of the root that hold AV2 scenario files but no readable layout (e.g. only
        a map, or a misnamed parquet): listed so that the user sees why they are skipped."""
        out: list[Path] = []
        if self.root in known:
            return out
        known_s = {str(k) for k in known}
        with os.scandir(self.root) as it:
            children = sorted((e.name, e.path) for e in it if e.path not in known_s and not e.name.startswith("."))
        for _, child_s in children:
            child = Path(child_s)
            if not child.is_dir():
                continue
            c = child.resolve()
            if c in known or any(k.is_relative_to(c) for k in known):
                continue
            if not c.is_relative_to(self.root):
                continue  # a symlink pointing out of the root
            if any(child.glob("log_map_archive_*.json")) or any(child.glob("*.parquet")):
                out.append(c)
        return out

    def _read_index(self) -> dict[str, dict]:
        path = self.root / "index.json"
        if not path.is_file():
            return {}
        try:
            rows = json.loads(path.read_text())
            return {str(r["scenario_id"]): r for r in rows if isinstance(r, dict) and "scenario_id" in r}
        except (OSError, ValueError, TypeError) as e:
            self.index_note = f"{path.name} ignored: {one_line(e)}"
            return {}

    # ------------------------------------------------------------------ access

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def labels(self) -> list[str]:
        return [e.label for e in self.entries]

    def index_of_label(self, label: str) -> int | None:
        for i, e in enumerate(self.entries):
            if e.label == label:
                return i
        return None

    def refusal(self, i: int) -> str:
        """ "" if entry ``i`` may be read, else why not as the error :meth:`scene` raises ("name:
        reason"; the entry is marked). What the table's worker processes check before reading."""
        entry = self.entries[i]
        outside = self._linked_out(entry)
        if outside:
            entry.error = outside
            return f"{entry.name}: {entry.error}"
        return ""

    def mark_failed(self, i: int, error: str) -> None:
        """Entry ``i`` failed to read elsewhere (a table worker) with ``error``: marked as
        :meth:`scene` marks it."""
        if error and not self.entries[i].error:
            self.entries[i].error = error

    def scene(self, i: int) -> Scene:
        """The Scene of entry ``i`` (read once, cached); raises PiHError and marks the entry."""
        if not 0 <= i < len(self.entries):
            raise PiHError(f"scene index {i} outside 0..{len(self.entries) - 1}")
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
        entry = self.entries[i]
        outside = self._linked_out(entry)
        if outside:
            entry.error = outside
            raise PiHError(f"{entry.name}: {entry.error}")
        try:
            s = read_entry_scene(entry.path, self.root)
        except PiHError as e:
            entry.error = str(e)
            raise PiHError(f"{entry.name}: {entry.error}") from None
        with self._lock:
            self._cache[i] = s
            while len(self._cache) > CACHE_SIZE:
                self._cache.popitem(last=False)
        if not entry.title and s.description:
            entry.description = entry.description or s.description
        return s

    def _linked_out(self, entry: SceneEntry) -> str:
        """Why ``entry`` must not be read: it, or a file in its folder, is a symlink that points
        out of the root ("" if none does)."""
        if entry.error == LINKED_OUT:
            return LINKED_OUT
        try:
            if not entry.path.resolve().is_relative_to(self.root):
                return LINKED_OUT
            children = sorted(entry.path.iterdir()) if entry.path.is_dir() else []
            for f in children:
                if f.is_symlink() and not f.resolve().is_relative_to(self.root):
                    return f"refused: {f.name} is a symlink to a file outside the scenes folder"
        except (OSError, RuntimeError) as e:
            return f"cannot check the folder ({one_line(e)})"
        return ""

    def readable(self, i: int) -> bool:
        if self.entries[i].error:
            return False
        try:
            self.scene(i)
            return True
        except PiHError:
            return False

    def step(self, i: int, direction: int) -> int:
        """The next readable entry after ``i`` in ``direction`` (+1/-1), wrapping; ``i`` if none."""
        n = len(self.entries)
        for k in range(1, n + 1):
            j = (i + direction * k) % n
            if self.readable(j):
                return j
        return i

    def first_readable(self) -> int | None:
        for i in range(len(self.entries)):
            if self.readable(i):
                return i
        return None

    def resolve(self, path: str | Path) -> int:
        """The entry that ``path`` (absolute, or relative to the root) names; refuses anything
        outside the root or not listed."""
        if "\x00" in str(path):
            raise PiHError(f"{str(path).replace(chr(0), '')!r}: refused, the path holds a NUL byte")
        try:
            p = Path(path).expanduser()
            if not p.is_absolute():
                p = self.root / p
            r = p.resolve()
        except (OSError, RuntimeError, ValueError) as e:
            raise PiHError(f"{path}: cannot resolve the path ({one_line(e)})") from None
        if not r.is_relative_to(self.root):
            raise PiHError(f"{path}: refused, the viewer only opens folders under {self.root}")
        for i, entry in enumerate(self.entries):
            if entry.path == r:
                return i
        raise PiHError(f"{path}: not a scenario folder under {self.root}")
