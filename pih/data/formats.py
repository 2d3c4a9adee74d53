"""The registry of scene formats: one reader interface over every dataset PiH reads.

A format is one module (or object) with ``name``, ``detect(path) -> bool`` (a file or folder),
``find(root) -> list[Path]`` (its scene sources at or below ``root``), ``select(files) ->
list[str]`` (its scene sources among the path strings of one walk of a tree, so that a folder of
25,000 scenes is listed in one pass for every format) and ``read(path) -> Scene``.
Adding a dataset: write the module, add one line to :data:`FORMATS`, add its tests (README, "Adding a dataset format").
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pih.data import av1, av2, packed, scenarionet
from pih.errors import DataFormatError
from pih.scene import Scene


@dataclass(frozen=True)
class SceneFormat:
    """One entry of the registry."""

    name: str
    detect: Callable[[Path], bool]
    find: Callable[[Path], list[Path]]
    read: Callable[[Path], Scene]
    select: Callable[[list[str]], list[str]]

    @staticmethod
    def of(module) -> SceneFormat:
        """The entry of a format module (module-level ``name``, ``detect``, ``find``, ``read``, ``select``)."""
        return SceneFormat(module.name, module.detect, module.find, module.read, module.select)


#: Threads that list the rest of a tree when its folders come slowly (a first listing reads
#: every folder from disk: 2.0 s for 25,000 scenario folders in one thread, 0.9-1.3 s in four),
#: decided after WALK_PROBE_DIRS folders: listing cached folders in threads is slower (0.14 s in
#: one thread, 0.4-0.7 s in four, as they contend for the interpreter).
WALK_THREADS = 4
WALK_PROBE_DIRS = 256
#: Seconds per folder, over the second half of the first WALK_PROBE_DIRS (past the top levels,
#: whose large folders read in bulk), above which the listing counts as slow: ~6 us with the
#: folders cached, ~80 us from disk here.
WALK_SLOW_DIR_S = 25e-6


def _walk_trees(dirs: list[str]) -> list[str]:
    out: list[str] = []
    for d in dirs:
        for dirpath, _dirs, files in os.walk(d):
            out += [os.path.join(dirpath, f) for f in files]
    return out


def walk_files(
    root: Path | str,
    threads: int = WALK_THREADS,
    probe_dirs: int = WALK_PROBE_DIRS,
    slow_dir_s: float = WALK_SLOW_DIR_S,
) -> list[str]:
    """Every file at or below the folder ``root`` as a path string, in no particular order, as
    ``os.walk`` lists them (symlinked folders are listed, not entered, as ``Path.rglob`` does;
    unreadable folders are skipped). Folders are read breadth first; once ``probe_dirs`` have
    been read, if the second half of them took more than ``slow_dir_s`` each, the subtrees still
    to read are split among ``threads`` threads. Strings, not Paths: a tree of 50,000 files is
    listed in a fraction of the time."""
    from collections import deque
    from time import perf_counter

    out: list[str] = []
    queue = deque([str(root)])
    n, half, t_half = 0, probe_dirs // 2, perf_counter()
    while queue:
        if n == half:
            t_half = perf_counter()
        if (
            threads > 1
            and n == probe_dirs
            and len(queue) >= threads
            and perf_counter() - t_half > slow_dir_s * (probe_dirs - half)
        ):
            from concurrent.futures import ThreadPoolExecutor

            rest = list(queue)
            with ThreadPoolExecutor(threads) as ex:
                for got in ex.map(_walk_trees, [rest[i::threads] for i in range(threads)]):
                    out += got
            break
        d = queue.popleft()
        n += 1
        try:
            with os.scandir(d) as it:
                for e in it:
                    try:
                        is_dir = e.is_dir()
                    except OSError:
                        is_dir = False
                    if not is_dir:
                        out.append(e.path)
                    elif not e.is_symlink():
                        queue.append(e.path)
        except OSError:
            continue
    return out


def sorted_paths(paths) -> list[Path]:
    """Path strings as sorted Paths, in the order ``sorted(Path(p) for p in paths)`` gives."""
    return [Path(p) for p in sorted(set(paths), key=lambda p: p.split(os.sep))]


def _av2_find(root: Path) -> list[Path]:
    root = Path(root)
    return av2.find_scenario_dirs(root) if root.is_dir() else []


def _av2_select(files: list[str]) -> list[str]:
    return list(
        {os.path.dirname(p) for p in files if os.path.basename(p).startswith("scenario_") and p.endswith(".parquet")}
    )


#: Every format PiH reads, tried in this order by :func:`detect_format`.
FORMATS: tuple[SceneFormat, ...] = (
    SceneFormat("av2", av2.is_scenario_dir, _av2_find, av2.read_scenario, _av2_select),
    SceneFormat.of(scenarionet),
    SceneFormat.of(av1),
    SceneFormat.of(packed),
)


def format_names() -> list[str]:
    return [f.name for f in FORMATS]


def get_format(name: str) -> SceneFormat:
    for f in FORMATS:
        if f.name == name:
            return f
    raise DataFormatError(name, f"unknown scene format (known: {', '.join(format_names())})")


def detect_format(path: Path | str) -> str:
    """The name of the format of the scene source ``path`` (a file or a folder)."""
    path = Path(path)
    if not path.exists():
        raise DataFormatError(path, "no such file or directory")
    for f in FORMATS:
        if f.detect(path):
            return f.name
    raise DataFormatError(path, f"not a scene of any known format ({', '.join(format_names())})")


def find_scenes(root: Path | str) -> list[Path]:
    """Every scene source of every format at or below ``root`` (sorted); a single scene source
    (an AV2 scenario folder, a ScenarioNet file, an Argoverse 1 CSV) gives [root]."""
    root = Path(root)
    if not root.exists():
        raise DataFormatError(root, "no such file or directory")
    if root.is_file() or av2.is_scenario_dir(root):
        return [root] if any(f.detect(root) for f in FORMATS) else []
    files = walk_files(root)
    found: list[str] = []
    for f in FORMATS:
        found += f.select(files)
    return sorted_paths(found)


def _with_format(scene: Scene, name: str) -> Scene:
    """``scene`` with ``extras["format"] = name``."""
    return scene.replace(extras={**scene.extras, "format": name})


def read_scene(path: Path | str) -> Scene:
    """Read the scene at ``path`` in whatever format it is; ``extras["format"]`` names it.

    A folder that no format recognises goes to the AV2 reader, which says what it lacks.
    """
    path = Path(path)
    if packed.is_packed_file(str(path)) and path.is_file():
        # No format before packed claims a .pihscene file (av2 wants a folder, scenarionet a .pkl,
        # av1 a .csv): skip their detect calls, a few stat()s each, on the hot path of ``pih eval``.
        return _with_format(packed.read(path), packed.name)
    for f in FORMATS:
        if path.exists() and f.detect(path):
            return _with_format(f.read(path), f.name)
    if path.is_dir() or not path.exists():
        return _with_format(av2.read_scenario(path), "av2")  # raises: says which file the folder lacks
    raise DataFormatError(path, f"not a scene of any known format ({', '.join(format_names())})")


def read_or_reason(path: Path | str) -> Scene | str:
    """:func:`read_scene`, or the one-line reason it failed (warnings silenced): what the batch
    tools (``pih eval``, per-scene results) hold for a scene, so one bad file never ends a run."""
    import warnings

    from pih.errors import PiHError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return read_scene(path)
    except Exception as e:  # noqa: BLE001 - a reader bug is that scene's error, too
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        return msg if isinstance(e, PiHError) and msg else (f"{type(e).__name__}: {msg}" if msg else type(e).__name__)
