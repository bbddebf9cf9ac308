"""The multigrid V-cycle's sweeps on a CSR matrix: Gauss-Seidel, the restricted residual and the
prolonged correction.

Sequential: each Gauss-Seidel update reads the ones before it, and the restriction adds each
row's residual to its block in row order, so the bits do not depend on the thread count (the
prolongation, one addition per node, is parallel: the same bits). The
indices are read as unsigned: numba then skips the wrap-around test of negative indices, which
made these loops 1.5 times slower than the same loops in C++.
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds

_ONE = np.uint64(1)


@nb.njit(cache=True)
def gauss_seidel(indptr, indices, data, x, b, forward):
    """One sweep of ``x_i = (b_i - sum_{j != i} a_ij x_j) / a_ii`` over the rows, in order (forward)
    or in reverse; a row without a diagonal entry keeps its x_i."""
    n = b.shape[0]
    for step in range(n):
        i = np.uint64(step if forward else n - 1 - step)
        rest = 0.0
        diag = 0.0
        for e in range(np.uint64(indptr[i]), np.uint64(indptr[i + _ONE])):
            col = np.uint64(indices[e])
            if col == i:
                diag = data[e]
            else:
                rest += data[e] * x[col]
        if diag != 0.0:
            x[i] = (b[i] - rest) / diag


@nb.njit(cache=True)
def restrict_residual(indptr, indices, data, x, b, block, out):
    """out[c] = sum over the rows i of block c of (b - A x)_i (out, of the blocks' count, is written)."""
    out[:] = 0.0
    for step in range(b.shape[0]):
        i = np.uint64(step)
        r = b[i]
        for e in range(np.uint64(indptr[i]), np.uint64(indptr[i + _ONE])):
            r -= data[e] * x[np.uint64(indices[e])]
        out[np.uint64(block[i])] += r


@nb.njit(parallel=True, cache=True)
def prolong_add(x, coarse, block):
    """x[i] += coarse[block[i]]: a coarse correction, piecewise constant over the blocks, added in place."""
    n = x.shape[0]
    n_chunks, size = chunk_bounds(n)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n, (c + 1) * size)):
            x[i] += coarse[block[i]]
