"""Work splitting shared by the kernels.

A fixed number of chunks (several per thread on any common machine) so that
per-thread scratch arrays are allocated once per chunk, not once per point,
and so that the kernels stay cacheable (no thread-count global in them).
"""
import numba as nb

N_CHUNKS = 64


@nb.njit(cache=True)
def chunk_bounds(n_items):
    n_chunks = max(1, min(n_items, N_CHUNKS))
    size = (n_items + n_chunks - 1) // n_chunks
    n_chunks = (n_items + size - 1) // size if n_items > 0 else 0
    return n_chunks, size
