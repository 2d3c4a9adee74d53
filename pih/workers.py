"""Forked worker processes for the command-line scorers (`pih eval`, `pih robustness`).

:func:`forked_map` runs ``fn(job, item)`` for each item in ``workers`` forked processes, each with
one torch thread, and yields the results in order. The job (models, scenes, settings) is set
just before the fork and inherited copy-on-write, so it is never pickled; only the items and the
results cross between processes. Never fork a process that runs threads (such as the viewer).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from pih.errors import PiHError

#: What the forked workers run: set by :func:`forked_map` just before the fork.
_JOB: dict[str, Any] = {}


def can_fork() -> bool:
    return hasattr(os, "fork")


def _start_worker() -> None:
    """A forked worker leaves everything it inherited (the model, every imported module) out of
    garbage collection: the collector's passes over those ~200,000 objects took ~6 % of its time."""
    gc.freeze()


def _run_item(item: Any) -> Any:
    return _JOB["fn"](_JOB["job"], item)


def forked_map(
    fn: Callable[[Any, Any], Any],
    items: Sequence[Any],
    job: Any,
    workers: int,
    what: str = "scoring",
    size: Callable[[Any], int] = len,
) -> Iterator[Any]:
    """``fn(job, item)`` for every item, in order, computed by ``workers`` forked processes with
    one torch thread each (the parent's thread count is put back afterwards). A worker that dies
    (a crash in a native reader, the OOM killer) ends the run with a one-line PiHError instead of
    leaving it waiting, which says how many scenes (``size(item)`` each) were done; an exception
    raised by ``fn`` is raised here as it was."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    import torch

    threads = torch.get_num_threads()
    # One thread per worker: the workers are the parallelism (and a fork must not inherit a
    # running thread pool).
    torch.set_num_threads(1)
    _JOB.update(fn=fn, job=job)
    done = 0  # scenes of the items already returned
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_start_worker)
    try:
        for i, result in enumerate(pool.map(_run_item, items)):
            done += size(items[i])
            yield result
    except BrokenProcessPool:
        raise PiHError(
            f"a {what} worker process died after {done} of {sum(size(x) for x in items)} scenes; "
            "rerun with --workers 1 to see which scene ends it"
        ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        _JOB.clear()
        torch.set_num_threads(threads)
