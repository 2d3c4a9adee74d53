"""pih.workers.forked_map: results in order, the job inherited (not pickled), errors as raised,
a dead worker a one-line error, the parent's torch threads put back."""

from __future__ import annotations

import os
import threading

import pytest
import torch

from pih.errors import DataFormatError, PiHError
from pih.workers import can_fork, forked_map

pytestmark = pytest.mark.skipif(not can_fork(), reason="needs fork")


def test_results_come_back_in_order_computed_from_the_inherited_job():
    lock = threading.Lock()  # a job that cannot be pickled: it must be inherited
    job = {"lock": lock, "offset": 100}
    threads = torch.get_num_threads()
    out = list(
        forked_map(
            lambda j, x: (x + j["offset"], os.getpid(), torch.get_num_threads()),
            list(range(20)),
            job,
            2,
            size=lambda x: 1,
        )
    )
    assert [v for v, _, _ in out] == list(range(100, 120))
    assert all(pid != os.getpid() for _, pid, _ in out) and all(t == 1 for _, _, t in out)
    assert torch.get_num_threads() == threads


def test_an_error_in_a_job_is_raised_as_it_was():
    def fn(job, x):
        if x == 3:
            raise DataFormatError(f"scene_{x}", "no future")
        return x

    with pytest.raises(DataFormatError, match="scene_3: no future"):
        list(forked_map(fn, [0, 1, 2, 3, 4], None, 2, size=lambda x: 1))


def test_a_dead_worker_ends_the_run_with_the_scenes_done():
    def fn(job, batch):
        if batch[0] == "dies":
            os._exit(3)
        return len(batch)

    items = [["a", "b"], ["c"], ["dies", "x", "y"]]
    with pytest.raises(PiHError, match=r"sweep worker process died after \d of 6 scenes"):
        list(forked_map(fn, items, None, 2, what="sweep"))
