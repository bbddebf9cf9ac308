"""Band-vector kernels of the Krylov solves: per-channel inner products and scaled subtractions.

The inner products sum each channel over the fixed chunks of :func:`._parallel.chunk_bounds`
(rows in order within a chunk, then the chunks' sums in order): the bits depend neither on the
thread count nor on which other channels are summed beside it. Both kernels work in place on
(N, m) arrays, so an iteration's Gram-Schmidt allocates nothing per basis vector.
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds


@nb.njit(parallel=True, cache=True)
def dots(a, b, out):
    """out[j] = sum_i a[i, j] b[i, j] for (N, m) arrays a and b."""
    n, m = a.shape
    n_chunks, size = chunk_bounds(n)
    partial = np.zeros((max(n_chunks, 1), m))
    for c in nb.prange(n_chunks):
        lo, hi = c * size, min(n, (c + 1) * size)
        if m == 1:  # a register (the common case: a frame's channel)
            s = 0.0
            for i in range(lo, hi):
                s += a[i, 0] * b[i, 0]
            partial[c, 0] = s
        else:  # the chunk's own sums, row by row: one pass over the rows
            sums = np.zeros(m)
            for i in range(lo, hi):
                for j in range(m):
                    sums[j] += a[i, j] * b[i, j]
            partial[c] = sums
    for j in range(m):
        s = 0.0
        for c in range(n_chunks):
            s += partial[c, j]
        out[j] = s
    return out


@nb.njit(parallel=True, cache=True)
def subtract_scaled(w, h, v):
    """w[i, j] -= h[j] v[i, j] in place (h (m,): one factor per channel)."""
    n, m = w.shape
    n_chunks, size = chunk_bounds(n)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n, (c + 1) * size)):
            for j in range(m):
                w[i, j] -= h[j] * v[i, j]
