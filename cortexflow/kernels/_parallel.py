"""Work splitting shared by the kernels: a few chunks per thread so that
per-thread scratch arrays are allocated once per chunk, not once per point."""
import numba as nb


@nb.njit(cache=True)
def chunk_bounds(n_items):
    n_chunks = max(1, min(n_items, 8 * nb.get_num_threads()))
    size = (n_items + n_chunks - 1) // n_chunks
    n_chunks = (n_items + size - 1) // size if n_items > 0 else 0
    return n_chunks, size
