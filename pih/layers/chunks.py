"""Inference in cache-sized chunks: the network's layers are thin (H = 64), so on a CPU their
elementwise passes are memory-bound; running a large batch of independent rows in slices of
~1 MB activations keeps each slice's temporaries in the L2 cache between passes."""

from __future__ import annotations

from collections.abc import Callable

import torch

#: Float32 elements per chunk activation (4096 states of H = 64, ~1 MB: half this core's 2 MB L2;
#: 2048 states ran 2 % slower, with twice the ops).
CHUNK_ELEMENTS = 4096 * 64


def rows_per_chunk(row_elements: int) -> int:
    """Rows per chunk when one row of the widest activation holds ``row_elements`` numbers
    (CHUNK_ELEMENTS per torch thread: each core splits an op's chunk and has its own L2)."""
    return max(1, CHUNK_ELEMENTS * torch.get_num_threads() // max(row_elements, 1))


def chunked(fn: Callable[..., torch.Tensor], per: int, *xs: torch.Tensor) -> torch.Tensor:
    """``fn(*xs)`` for a row-wise ``fn`` (dim 0 of every input and of the output), evaluated in
    slices of ``per`` rows when autograd is off; the same result, concatenated."""
    return chunked_tuple(lambda *c: (fn(*c),), per, *xs)[0]


def chunked_tuple(fn: Callable[..., tuple], per: int, *xs: torch.Tensor) -> tuple:
    """:func:`chunked` for an ``fn`` returning a tuple of row-wise tensors (or None)."""
    n = xs[0].shape[0]
    if torch.is_grad_enabled() or n <= per:
        return fn(*xs)
    parts = [fn(*(x[i : i + per] for x in xs)) for i in range(0, n, per)]
    return tuple(None if p[0] is None else torch.cat(list(p)) for p in zip(*parts))
