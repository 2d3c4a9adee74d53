"""Worker processes for the scenes table: the fill scores catalog entries on every core, and a
click in the viewer does not wait behind it (in-process, the fill's Python work shares the
interpreter lock with the viewer's handlers: clicks took twice as long while it ran).

The viewer runs threads (viser's server, the fill, recordings), so it must not fork itself:
workers come from a forkserver, a fresh single-threaded process that imports torch and PiH once
and forks each worker from itself. Each worker loads the models from their checkpoint files,
runs one torch thread at a lower priority (nice +10: on a busy machine the viewer's own work
comes first), reads its scenes with the catalog's reader and returns every model's
:mod:`pih.results` rows, the same rows the in-process fill computes.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from pih.errors import PiHError

#: Priority increment of the workers (os.nice): the viewer's clicks run first on a busy machine.
WORKER_NICE = 10

#: (path, name, refusal) of one catalog entry: refusal is "" for an entry the worker may read,
#: else the row's error (the catalog refused it before the worker saw it).
Item = tuple[str, str, str]

_MODELS: dict = {}  # tag -> Predictor, in each worker


def _init_worker(checkpoints: Sequence[tuple[str, str]], nice: int) -> None:
    """Worker start: lower priority, one torch thread, the models loaded from their files.
    Ctrl-C in the terminal reaches the whole process group: the viewer stops its workers itself."""
    import gc
    import signal

    import torch

    from pih.predictor import Predictor

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    torch.set_num_threads(1)
    for tag, path in checkpoints:
        _MODELS[tag] = Predictor.from_checkpoint(path)
    gc.freeze()  # the collector need not walk the models' and torch's objects again


def _score(items: Sequence[Item], root: str, sel) -> tuple[dict[str, list[dict]], list[str]]:
    """Rows by model tag for ``items``, and the read error of each ("" where it was read or was
    refused before)."""
    from pih import results
    from viewer.catalog import read_entry_scene

    scenes: list = []
    errors: list[str] = []
    for path, name, refusal in items:
        if refusal:
            scenes.append((path, refusal))
            errors.append("")
            continue
        try:
            scenes.append((path, read_entry_scene(Path(path), Path(root))))
            errors.append("")
        except PiHError as e:
            scenes.append((path, f"{name}: {e}"))
            errors.append(str(e))
    return results.score_scenes_by_model(scenes, _MODELS, sel=sel), errors


_MAIN_LOCK = threading.Lock()


@contextmanager
def _main_unnamed() -> Iterator[None]:
    """While a worker starts: the parent's ``__main__`` without its file and spec. multiprocessing
    would otherwise run the parent's script again in every worker (a script without a
    ``__name__ == "__main__"`` guard would open a second viewer there); the workers need only
    this module."""
    main = sys.modules.get("__main__")
    with _MAIN_LOCK:
        keys: tuple[str, ...] = ("__file__", "__spec__")
        saved: dict[str, object] = {k: main.__dict__[k] for k in keys if main is not None and k in main.__dict__}
        try:
            if main is not None:
                main.__dict__.pop("__file__", None)
                main.__dict__["__spec__"] = None
            yield
        finally:
            if main is not None:
                main.__dict__.pop("__spec__", None)
                main.__dict__.update(saved)


class TableFillPool:
    """``workers`` processes that score table rows with the models of ``checkpoints``
    ((tag, checkpoint file) pairs), reading scenes under the catalog folder ``root``."""

    def __init__(self, checkpoints: Sequence[tuple[str, str]], root: Path, workers: int, sel) -> None:
        if workers < 1:
            raise ValueError(f"a pool needs at least one worker, got {workers}")
        ctx = multiprocessing.get_context("forkserver")
        # What the forkserver imports once, so that each worker forks with torch already loaded.
        ctx.set_forkserver_preload(["torch", "pih.results", "pih.predictor", "viewer.fill_pool"])
        self.workers, self.root, self.sel = int(workers), str(root), sel
        self.tags = [tag for tag, _ in checkpoints]
        self._ex = ProcessPoolExecutor(
            self.workers, mp_context=ctx, initializer=_init_worker, initargs=(list(checkpoints), WORKER_NICE)
        )

    def score(self, items: Sequence[Item]) -> tuple[dict[str, list[dict]], list[str]]:
        """Rows by tag and read errors for ``items``, in their order; the items are split into one
        contiguous part per worker. Raises what a worker raised (BrokenProcessPool if one died)."""
        n = len(items)
        if n == 0:
            return {tag: [] for tag in self.tags}, []
        per = -(-n // self.workers)
        parts = [list(items[i : i + per]) for i in range(0, n, per)]
        futures: list[Future] = []
        for p in parts:
            with _main_unnamed():  # a submit may start a worker
                futures.append(self._ex.submit(_score, p, self.root, self.sel))
        rows: dict[str, list[dict]] = {tag: [] for tag in self.tags}
        errors: list[str] = []
        for f in futures:
            got, errs = f.result()
            for tag in self.tags:
                rows[tag].extend(got[tag])
            errors.extend(errs)
        return rows, errors

    def pids(self) -> list[int]:
        """Process ids of the running workers (for memory readings)."""
        procs = getattr(self._ex, "_processes", None) or {}
        return [p.pid for p in procs.values() if p.pid is not None]

    def close(self) -> None:
        """Stop the workers now (work in flight is dropped)."""
        procs = list((getattr(self._ex, "_processes", None) or {}).values())
        self._ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(5)
        _stop_forkserver()


def _stop_forkserver() -> None:
    """Stop the forkserver too, so that its memory (torch imported: ~230 MB resident) goes back;
    a later pool starts a new one. CPython's stop is private: where it is missing, it stays."""
    from multiprocessing import forkserver

    stop = getattr(getattr(forkserver, "_forkserver", None), "_stop", None)
    if stop is not None:
        try:
            stop()
        except OSError:
            pass
