"""Packed scenes: one ``.pihscene`` file per Scene that reads back in a fraction of a millisecond.

A fast, re-readable copy of a dataset (``pih pack``); the original files stay the source of truth.
Layout (all integers little-endian):

* bytes 0..23, the preamble: magic ``PIHSCENE``, version (uint32), header length H (uint32),
  CRC32 of the header (uint32), CRC32 of the data section (uint32);
* bytes 24..24+H: the header, ASCII JSON: ``arrays`` lists ``[name, dtype, shape, offset]`` for
  every array field ("agents.position_m", "timestamps_ns", ...; dtypes from :data:`DTYPES` only,
  offsets absolute and 64-byte aligned) and ``values`` holds every other field (scenario_id,
  city, num_observed, ..., extras) in a tagged JSON that keeps tuples, non-string dict keys and
  numpy scalars exact;
* from the first 64-byte boundary after the header to the end: the raw array bytes.

Reading is one ``readinto`` of the whole file and one ``np.frombuffer`` view per array (no copy,
no pickle); every size, offset, dtype and shape is checked against the buffer first, and the
Scene is built through its dataclasses, so their validation runs. Any defect is a one-line
:class:`DataFormatError`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import struct
import zlib
from pathlib import Path
from typing import Any, get_origin, get_type_hints

import numpy as np

from pih.errors import DataFormatError, SceneError
from pih.paths import atomic_write_bytes
from pih.scene import AgentTracks, LaneGraph, MapAreas, Scene

name = "packed"
SUFFIX = ".pihscene"
MAGIC = b"PIHSCENE"
VERSION = 1
#: magic, version, header length, header CRC32, data CRC32.
PREAMBLE = struct.Struct("<8sIIII")
ALIGN = 64
#: Largest file or header read (a scene is typically 0.1-1 MB; this only bounds a hostile file).
MAX_FILE_BYTES = 1 << 30
MAX_HEADER_BYTES = 64 << 20
MAX_NDIM = 4
MAX_UNICODE_WIDTH = 4096
#: Plain little-endian numeric and boolean dtypes an array field may have ('<U<n>' aside).
DTYPES = frozenset({"|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f2", "<f4", "<f8"})
_UNICODE = re.compile(r"<U([1-9][0-9]{0,3})")
#: The dtype kinds each array field may hold: b bool, i/u integers, f floats, U fixed-width text.
KINDS: dict[str, str] = {
    "timestamps_ns": "iu",
    "agents.track_id": "U",
    "agents.object_type": "U",
    "agents.object_category": "iu",
    "agents.position_m": "f",
    "agents.heading_rad": "f",
    "agents.velocity_mps": "f",
    "agents.valid": "b",
    "agents.size_m": "f",
    "lanes.lane_id": "iu",
    "lanes.centerline_m": "f",
    "lanes.left_boundary_m": "f",
    "lanes.left_boundary_valid": "b",
    "lanes.right_boundary_m": "f",
    "lanes.right_boundary_valid": "b",
    "lanes.is_intersection": "b",
    "lanes.lane_type": "U",
    "lanes.left_mark_type": "U",
    "lanes.right_mark_type": "U",
    "lanes.successors": "iu",
    "lanes.successors_valid": "b",
    "lanes.predecessors": "iu",
    "lanes.predecessors_valid": "b",
    "lanes.left_neighbor_id": "iu",
    "lanes.right_neighbor_id": "iu",
    "areas.drivable_area_id": "iu",
    "areas.drivable_area_m": "f",
    "areas.drivable_area_valid": "b",
    "areas.crosswalk_id": "iu",
    "areas.crosswalk_edge1_m": "f",
    "areas.crosswalk_edge1_valid": "b",
    "areas.crosswalk_edge2_m": "f",
    "areas.crosswalk_edge2_valid": "b",
}
_PLAIN = (str, int, float, bool, dict, list)


@dataclasses.dataclass(frozen=True)
class _Part:
    """One dataclass of a Scene: its array fields and its other (JSON) fields with their types."""

    prefix: str  # "" for Scene itself, else "agents." ...
    cls: type
    arrays: tuple[str, ...]
    values: dict[str, type]


def _schema() -> tuple[_Part, ...]:
    """The parts of a Scene, read from its dataclasses' type hints (a new field needs a new KINDS entry)."""
    parts: list[_Part] = []
    sub: list[str] = []
    for cls, prefix in ((Scene, ""), (AgentTracks, "agents."), (LaneGraph, "lanes."), (MapAreas, "areas.")):
        hints = get_type_hints(cls)
        arrays, values = [], {}
        for f in dataclasses.fields(cls):
            hint = hints[f.name]
            if hint is np.ndarray:
                arrays.append(f.name)
            elif dataclasses.is_dataclass(hint):
                sub.append(f.name)
            elif (get_origin(hint) or hint) in _PLAIN:
                values[f.name] = get_origin(hint) or hint
            else:
                raise TypeError(f"{cls.__name__}.{f.name}: a packed scene cannot hold a field of type {hint}")
        parts.append(_Part(prefix, cls, tuple(arrays), values))
    missing = {p.prefix + a for p in parts for a in p.arrays} ^ set(KINDS)
    if sorted(sub) != ["agents", "areas", "lanes"] or missing:
        raise TypeError(f"pih.data.packed is out of date with pih.scene: {sorted(missing) or sorted(sub)}")
    return tuple(parts)


_PARTS = _schema()


def _align(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


def _field_dtype_ok(key: str, dt: np.dtype) -> bool:
    """True if array field ``key`` may hold ``dt``: a kind of :data:`KINDS`, and floats of at least
    32 bits (no reader makes half floats, which would quietly round positions to metres far out)."""
    return dt.kind in KINDS[key] and (dt.kind != "f" or dt.itemsize >= 4)


def _dtype_ok(dtype: object) -> bool:
    """True for a dtype string of :data:`DTYPES` or '<U<n>' (n <= MAX_UNICODE_WIDTH)."""
    if type(dtype) is not str:
        return False
    m = _UNICODE.fullmatch(dtype)
    return dtype in DTYPES or (m is not None and int(m.group(1)) <= MAX_UNICODE_WIDTH)


_DTYPE_CACHE: dict[str, np.dtype] = {}


def _dtype(dtype: object) -> np.dtype | None:
    """The numpy dtype of a whitelisted dtype string, else None (memoised; the whitelist bounds the memo)."""
    dt = _DTYPE_CACHE.get(dtype) if type(dtype) is str else None
    if dt is None and _dtype_ok(dtype):
        dt = _DTYPE_CACHE[str(dtype)] = np.dtype(str(dtype))
    return dt


# ------------------------------------------------------------------- tagged JSON of plain values


def _encode(v: Any, where: str) -> Any:
    """A JSON value that :func:`_decode` turns back into ``v`` exactly (types included).

    Lists are JSON arrays; every other container is a one-key object: {"tuple": [...]},
    {"dict": [[key, value], ...]} (keys of any type), {"scalar": [dtype, value]} and
    {"array": [dtype, shape, flat values]} for numpy values of a whitelisted dtype.
    """
    if v is None or type(v) in (bool, int, float, str):
        return v
    if type(v) is list:
        return [_encode(x, where) for x in v]
    if type(v) is tuple:
        return {"tuple": [_encode(x, where) for x in v]}
    if type(v) is dict:
        return {"dict": [[_encode(k, where), _encode(x, where)] for k, x in v.items()]}
    if isinstance(v, (np.generic, np.ndarray)) and _dtype_ok(v.dtype.str):
        if isinstance(v, np.generic):
            return {"scalar": [v.dtype.str, v.item()]}
        return {"array": [v.dtype.str, list(v.shape), v.ravel().tolist()]}
    raise DataFormatError(where, f"cannot pack a value of type {type(v).__name__}")


def _decode(j: Any) -> Any:
    """Inverse of :func:`_encode`; raises ValueError / TypeError on anything it did not write."""
    if j is None or type(j) in (bool, int, float, str):
        return j
    if type(j) is list:
        return [_decode(x) for x in j]
    if type(j) is not dict or len(j) != 1:
        raise ValueError("a tagged value is not a one-key object")
    ((tag, body),) = j.items()
    if tag == "tuple" and type(body) is list:
        return tuple(_decode(x) for x in body)
    if tag == "dict" and type(body) is list:
        out = {}
        for pair in body:
            if type(pair) is not list or len(pair) != 2:
                raise ValueError("a dict item is not a [key, value] pair")
            out[_decode(pair[0])] = _decode(pair[1])  # TypeError if the key is unhashable
        return out
    if tag == "scalar" and type(body) is list and len(body) == 2 and _dtype_ok(body[0]):
        _check_plain(body[1])
        return np.array(body[1], dtype=body[0])[()]
    if tag == "array" and type(body) is list and len(body) == 3 and _dtype_ok(body[0]):
        shape = _shape(body[1])
        if type(body[2]) is not list or len(body[2]) != math.prod(shape):
            raise ValueError("an array's values do not match its shape")
        for x in body[2]:
            _check_plain(x)
        return np.array(body[2], dtype=body[0]).reshape(shape)
    raise ValueError(f"unknown tagged value {tag!r}")


def _check_plain(x: Any) -> None:
    if type(x) not in (bool, int, float, str):
        raise ValueError("a numpy value holds a non-scalar")


def _shape(s: Any) -> tuple[int, ...]:
    if type(s) is not list or len(s) > MAX_NDIM:
        raise ValueError(f"bad shape {s!r}")
    for d in s:  # a loop, not all(genexpr): ~33 calls per scene read
        if type(d) is not int or d < 0:
            raise ValueError(f"bad shape {s!r}")
    return tuple(s)


# ------------------------------------------------------------------------------------- writing


def to_bytes(scene: Scene, where: object = "<scene>") -> bytes:
    """The ``.pihscene`` bytes of ``scene`` (DataFormatError, naming ``where``, if a field cannot be packed)."""
    arrays: list[tuple[str, np.ndarray]] = []
    values: dict[str, Any] = {}
    for part in _PARTS:
        obj = scene if not part.prefix else getattr(scene, part.prefix[:-1])
        for a in part.arrays:
            arr = getattr(obj, a)
            key = part.prefix + a
            if not isinstance(arr, np.ndarray):
                raise DataFormatError(where, f"cannot pack {key}: not a numpy array")
            if not _dtype_ok(arr.dtype.str) or not _field_dtype_ok(key, arr.dtype) or arr.ndim > MAX_NDIM:
                raise DataFormatError(where, f"cannot pack {key}: dtype {arr.dtype.str} with {arr.ndim} dims")
            arrays.append((key, np.ascontiguousarray(arr)))
        for v in part.values:
            values[part.prefix + v] = _encode(getattr(obj, v), f"{where}: {part.prefix}{v}")
    layout: list[tuple[str, np.ndarray, int]] = []  # (name, array, offset in the data section)
    size = 0
    for key, arr in arrays:
        layout.append((key, arr, size))
        size = _align(size + arr.nbytes)
    data_start = _align(PREAMBLE.size)
    while True:  # the header holds absolute offsets, so its length moves the data: grow until it fits
        entries = [[key, arr.dtype.str, list(arr.shape), data_start + r] for key, arr, r in layout]
        header = json.dumps({"arrays": entries, "values": values}, separators=(",", ":")).encode("ascii")
        if _align(PREAMBLE.size + len(header)) <= data_start:
            break
        data_start = _align(PREAMBLE.size + len(header))
    header = header.ljust(data_start - PREAMBLE.size)  # JSON allows trailing spaces; the data starts here
    data = bytearray(size)
    for _key, arr, r in layout:
        data[r : r + arr.nbytes] = arr.tobytes()
    out = bytearray(data_start)
    PREAMBLE.pack_into(out, 0, MAGIC, VERSION, len(header), zlib.crc32(header), zlib.crc32(data))
    out[PREAMBLE.size : PREAMBLE.size + len(header)] = header
    return bytes(out + data)


def write(scene: Scene, path: Path | str) -> Path:
    """Write ``scene`` to ``path`` atomically (:func:`pih.paths.atomic_write`)."""
    path = Path(path)
    return atomic_write_bytes(path, to_bytes(scene, path))


# ------------------------------------------------------------------------------------- reading


def from_bytes(buf: bytearray | bytes, path: object = "<bytes>") -> Scene:
    """The Scene held by ``.pihscene`` bytes; a DataFormatError naming ``path`` for any defect.

    A bytearray gives writable arrays (as the other readers give) with no copy; bytes give read-only ones.
    """
    size = len(buf)
    if size < PREAMBLE.size:
        raise DataFormatError(path, f"truncated packed scene ({size} bytes, shorter than its preamble)")
    magic, version, header_len, header_crc, data_crc = PREAMBLE.unpack_from(buf, 0)
    if magic != MAGIC:
        raise DataFormatError(path, "not a packed scene (bad magic bytes)")
    if version != VERSION:
        raise DataFormatError(
            path, f"packed scene version {version}; this PiH reads version {VERSION} (re-run pih pack)"
        )
    if header_len > MAX_HEADER_BYTES or PREAMBLE.size + header_len > size:
        raise DataFormatError(path, f"truncated packed scene (header of {header_len} bytes, file of {size})")
    view = memoryview(buf)
    header_bytes = view[PREAMBLE.size : PREAMBLE.size + header_len]
    if zlib.crc32(header_bytes) != header_crc:
        raise DataFormatError(path, "packed scene header is corrupted (checksum mismatch)")
    data_start = _align(PREAMBLE.size + header_len)
    if data_start > size or zlib.crc32(view[data_start:]) != data_crc:
        raise DataFormatError(path, "packed scene data is truncated or corrupted (checksum mismatch)")
    try:
        header = json.loads(bytes(header_bytes))
    except (ValueError, RecursionError):
        raise DataFormatError(path, "packed scene header is not valid JSON") from None
    try:
        fields = _arrays(header, buf, data_start, size)
        values = header["values"]
        if type(values) is not dict or set(values) != {p.prefix + v for p in _PARTS for v in p.values}:
            raise ValueError("the header's values are not the Scene's fields")
        decoded = {k: _decode(j) for k, j in values.items()}
    except (ValueError, TypeError, KeyError, RecursionError, OverflowError) as e:
        raise DataFormatError(path, f"bad packed scene: {e}") from None
    kwargs: dict[str, dict[str, Any]] = {p.prefix: {} for p in _PARTS}
    for part in _PARTS:
        for v, typ in part.values.items():
            x = decoded[part.prefix + v]
            if type(x) is not typ:
                raise DataFormatError(
                    path, f"packed field {part.prefix}{v} is a {type(x).__name__}, not {typ.__name__}"
                )
            kwargs[part.prefix][v] = x
        for a in part.arrays:
            kwargs[part.prefix][a] = fields[part.prefix + a]
    try:
        agents = AgentTracks(**kwargs["agents."])
        lanes = LaneGraph(**kwargs["lanes."])
        areas = MapAreas(**kwargs["areas."])
        return Scene(agents=agents, lanes=lanes, areas=areas, **kwargs[""])
    except SceneError as e:
        raise DataFormatError(path, str(e)) from None
    except (ValueError, TypeError, IndexError) as e:  # a consistency no check above foresaw
        raise DataFormatError(path, f"inconsistent packed scene ({type(e).__name__}: {e})") from None


def _arrays(header: Any, buf: bytearray | bytes, data_start: int, size: int) -> dict[str, np.ndarray]:
    """Every array of the header, viewed in ``buf`` after its dtype, shape and bytes are checked."""
    if type(header) is not dict or set(header) != {"arrays", "values"} or type(header["arrays"]) is not list:
        raise ValueError("the header is not {arrays, values}")
    out: dict[str, np.ndarray] = {}
    spans: list[tuple[int, int, str]] = []
    for entry in header["arrays"]:
        if type(entry) is not list or len(entry) != 4:
            raise ValueError("an array entry is not [name, dtype, shape, offset]")
        key, dtype, shape, offset = entry
        if key not in KINDS or key in out:
            raise ValueError(f"unexpected or repeated array {key!r}")
        dt = _dtype(dtype)
        if dt is None or not _field_dtype_ok(key, dt):
            raise ValueError(f"{key} has dtype {dtype!r}, not one a packed scene may hold")
        shape = _shape(shape)
        count = math.prod(shape)
        nbytes = count * dt.itemsize
        if type(offset) is not int or offset < data_start or offset % ALIGN or offset + nbytes > size:
            raise ValueError(f"{key} ({nbytes} bytes at {offset}) lies outside the file's {size} bytes")
        arr = np.ndarray(shape, dtype=dt, buffer=buf, offset=offset)  # np.frombuffer + reshape in one call
        if count and dt.kind == "b" and arr.view(np.uint8).max() > 1:
            raise ValueError(f"{key} holds bytes that are not booleans")
        if count and dt.kind == "U" and arr.view(np.uint32).max() > 0x10FFFF:
            raise ValueError(f"{key} holds characters outside Unicode")
        out[key] = arr
        spans.append((offset, offset + nbytes, key))
    if len(out) != len(KINDS):
        raise ValueError(f"missing arrays {sorted(set(KINDS) - set(out))[:3]}")
    spans.sort()
    for (_, end, a), (start, _, b) in zip(spans, spans[1:]):
        if start < end:
            raise ValueError(f"arrays {a} and {b} overlap")
    return out


def read(path: Path | str) -> Scene:
    """Read one ``.pihscene`` file (the registry's reader)."""
    try:
        with open(path, "rb", buffering=0) as f:  # unbuffered: one read() straight into buf
            size = os.fstat(f.fileno()).st_size
            if size > MAX_FILE_BYTES:
                raise DataFormatError(path, f"packed scene of {size} bytes is larger than {MAX_FILE_BYTES}")
            buf = bytearray(size)
            view, got = memoryview(buf), 0
            while got < size:  # a raw read may return less than asked
                n = f.readinto(view[got:])
                if not n:
                    break
                got += n
            view.release()
    except IsADirectoryError:
        raise DataFormatError(path, "a folder of packed scenes: read one file (see pih.data.find_scenes)") from None
    except OSError as e:
        raise DataFormatError(path, f"cannot read ({e.strerror or e})") from None
    if got != size:
        raise DataFormatError(path, f"file changed while read ({got} of {size} bytes)")
    return from_bytes(buf, path)


# ------------------------------------------------------------------------ the format's registry API


def is_packed_file(p: str) -> bool:
    """Whether the file name ``p`` is a packed scene's (the suffix, not a hidden temp file)."""
    return p.endswith(SUFFIX) and not os.path.basename(p).startswith(".")


def detect(path: Path | str) -> bool:
    """A ``.pihscene`` file, or a folder holding some directly."""
    path = Path(path)
    if path.is_file():
        return is_packed_file(str(path))
    if not path.is_dir():
        return False
    with os.scandir(path) as it:
        return any(e.is_file() and is_packed_file(e.name) for e in it)


def find(root: Path | str) -> list[Path]:
    """Every packed scene at or below ``root`` (sorted)."""
    root = Path(root)
    if root.is_file():
        return [root] if is_packed_file(str(root)) else []
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob(f"*{SUFFIX}") if p.is_file() and is_packed_file(p.name))


def select(files: list[str]) -> list[str]:
    """The packed scenes among ``files`` (one walk of a tree, see pih.data.formats)."""
    return [p for p in files if is_packed_file(p)]


# ------------------------------------------------------------------------------- pih pack


@dataclasses.dataclass(frozen=True)
class PackResult:
    """What :func:`pack_scenes` did: the files written, the sources it skipped (with why), stale files removed."""

    written: list[Path]
    skipped: list[str]  # "<source>: <reason>"
    removed: int


def _pack_one(job: tuple[str, str]) -> tuple[str | None, str | None]:
    """Read the scene at ``job[0]`` (any format) and pack it into the temporary file ``job[1]``:
    (scenario id, None), or (None, the one-line reason it was skipped)."""
    from pih.data.formats import read_or_reason

    src, tmp = job
    scene = read_or_reason(src)
    if isinstance(scene, str):
        return None, scene if scene.startswith(src) else f"{src}: {scene}"
    try:
        payload = to_bytes(scene, src)
        with open(tmp, "wb") as f:
            f.write(payload)
    except DataFormatError as e:
        return None, str(e)
    return scene.scenario_id, None


def _inside(path: Path, root: Path) -> bool:
    return path == root or path.is_relative_to(root)


def pack_scenes(
    data: Path | str, out: Path | str, workers: int = 2, overwrite: bool = False, progress: bool = True
) -> PackResult:
    """Pack every scene at or below ``data`` (any format) into ``out/<safe scenario id>.pihscene``.

    Unreadable scenes are skipped and listed. ``out`` must be empty unless ``overwrite``: then its
    packed scenes are replaced and those of no packed source are removed (nothing else is touched).
    Each file is written under a temporary name and renamed into place, so a reader never sees half a file.
    """
    import multiprocessing as mp

    from tqdm import tqdm

    from pih.data.formats import find_scenes
    from pih.paths import safe_name

    data, out = Path(data), Path(out)
    if out.exists() and not out.is_dir():
        raise DataFormatError(out, "exists and is not a folder")
    if _inside(out.resolve(), data.resolve()):
        raise DataFormatError(out, f"lies inside --data {data}: pack into a folder of its own")
    if _inside(data.resolve(), out.resolve()):  # --overwrite would sweep the sources away as stale
        raise DataFormatError(data, f"lies inside --out {out}: pack into a folder of its own")
    old = sorted(p for p in out.iterdir()) if out.is_dir() else []
    if old and not overwrite:
        raise DataFormatError(out, "is not empty (pass --overwrite to replace the packed scenes in it)")
    sources = [str(p) for p in find_scenes(data)]
    if not sources:
        raise DataFormatError(data, "no scenes found")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(src, str(out / f".pack-{i:08d}.{os.getpid()}.tmp")) for i, src in enumerate(sources)]
    written: list[Path] = []
    skipped: list[str] = []
    used: set[str] = set()
    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context()
    pool = ctx.Pool(workers) if workers > 1 and len(jobs) > 1 else None
    results = pool.imap(_pack_one, jobs, chunksize=8) if pool else map(_pack_one, jobs)
    try:
        for (_src, tmp), (sid, reason) in tqdm(
            zip(jobs, results), total=len(jobs), desc="pack", unit="scene", disable=not progress
        ):
            if sid is None:
                skipped.append(str(reason))
                continue
            stem, k = safe_name(sid), 1
            while stem.lower() in used:  # the same id twice (or twice but for case): number the later ones
                k += 1
                stem = safe_name(f"{sid}_{k}")
            used.add(stem.lower())
            dest = out / f"{stem}{SUFFIX}"
            os.replace(tmp, dest)
            written.append(dest)
    finally:
        if pool:
            pool.terminate()
            pool.join()
        for _src, tmp in jobs:
            Path(tmp).unlink(missing_ok=True)
    kept = set(written)
    stale = [p for p in old if p.is_file() and is_packed_file(p.name) and p not in kept]
    for p in stale:
        p.unlink()
    return PackResult(written, skipped, len(stale))
