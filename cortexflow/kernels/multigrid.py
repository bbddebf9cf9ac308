"""The multigrid V-cycle on CSR matrices: Gauss-Seidel, the residual and its block sums (the
restriction), the prolonged correction, and the Galerkin sums of the coarse matrices.

Every kernel is parallel with bits that do not depend on the thread count: the Gauss-Seidel
sweeps colour the rows red and black (a 7-point stencil couples the two colours only, so a colour's
updates are independent), the residual is one value per row, the block sums and the Galerkin sums
take each block's rows in order, and the prolongation is one addition per node. The residual is
computed row by row in the matrix's order and then summed block by block: summed as it is computed,
in the blocks' order, its rows were read scattered (docs/benchmarks.md, "A cheaper V-cycle"). The
indices are read as unsigned: numba then skips the wrap-around test of negative indices, which
made these loops 1.5 times slower than the same loops in C++.
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds

_ONE = np.uint64(1)


@nb.njit(inline="always", cache=True)
def _update(indptr, indices, data, x, b, i):
    """x_i = (b_i - sum_{j != i} a_ij x_j) / a_ii; a row without a diagonal entry keeps its x_i."""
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


@nb.njit(inline="always", cache=True)
def _solve_alone(indptr, indices, data, x, b, i):
    """x_i = b_i / a_ii: the update of a row whose neighbours are zero (the bits of :func:`_update`
    there), without reading them; a row without a diagonal entry keeps its x_i."""
    for e in range(np.uint64(indptr[i]), np.uint64(indptr[i + _ONE])):
        if np.uint64(indices[e]) == i and data[e] != 0.0:
            x[i] = b[i] / data[e]


@nb.njit(parallel=True, cache=True)
def gauss_seidel(indptr, indices, data, x, b, rows, split, forward, from_zero=False):
    """One Gauss-Seidel sweep over the rows in the order of ``rows`` (forward) or its reverse.

    ``rows[:split]`` and ``rows[split:]`` are two colours: no entry may couple two rows of one colour
    (the band's 7-point stencils, coloured by the parity of each node's grid index, level by level).
    The updates of a colour then read the other colour alone, so they run in parallel and give the
    bits of the sequential sweep in that order, whatever the threads. ``from_zero``: x is zero on
    entry, so the first colour's updates read no neighbour (the same bits)."""
    for half in range(2):
        lo, hi = (0, split) if (half == 0) == forward else (split, rows.shape[0])
        alone = from_zero and half == 0
        n_chunks, size = chunk_bounds(hi - lo)
        for c in nb.prange(n_chunks):
            for t in range(lo + c * size, min(hi, lo + (c + 1) * size)):
                if alone:
                    _solve_alone(indptr, indices, data, x, b, np.uint64(rows[t]))
                else:
                    _update(indptr, indices, data, x, b, np.uint64(rows[t]))


@nb.njit(parallel=True, cache=True)
def residual(indptr, indices, data, x, b, rows, out):
    """out[i] = (b - A x)_i for the rows i in ``rows`` (increasing: read in the matrix's order), each
    row's entries subtracted in order; the other rows of out are left."""
    n = rows.shape[0]
    n_chunks, size = chunk_bounds(n)
    for c in nb.prange(n_chunks):
        for t in range(c * size, min(n, (c + 1) * size)):
            i = np.uint64(rows[t])
            r = b[i]
            for e in range(np.uint64(indptr[i]), np.uint64(indptr[i + _ONE])):
                r -= data[e] * x[np.uint64(indices[e])]
            out[i] = r


@nb.njit(parallel=True, cache=True)
def block_sums(values, members, starts, out):
    """out[c] = the sum of values[i] over the rows i of block c (``members[starts[c]:starts[c + 1]]``,
    in increasing order: the bits of the sum in row order), the blocks in parallel."""
    n_blocks = starts.shape[0] - 1
    n_chunks, size = chunk_bounds(n_blocks)
    for c in nb.prange(n_chunks):
        for block in range(c * size, min(n_blocks, (c + 1) * size)):
            total = 0.0
            for a in range(starts[block], starts[block + 1]):
                total += values[np.uint64(members[a])]
            out[block] = total


@nb.njit(parallel=True, cache=True)
def prolong_add(x, coarse, block):
    """x[i] += coarse[block[i]]: a coarse correction, piecewise constant over the blocks, added in place."""
    n = x.shape[0]
    n_chunks, size = chunk_bounds(n)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n, (c + 1) * size)):
            x[i] += coarse[block[i]]


@nb.njit(parallel=True, cache=True)
def galerkin_sum(indptr, data, entry, members, starts, out):
    """out[c] = the sum of data[e] over the entries e of A with entry[e] == c, in increasing e: the
    coarse matrix's entries of a piecewise-constant prolongation (as ``np.bincount(entry, data)``,
    the same bits). A coarse row's entries come from the rows of its block alone (``members[starts[b]:
    starts[b + 1]]``, in increasing order), so the coarse rows are summed in parallel."""
    n_blocks = starts.shape[0] - 1
    n_chunks, size = chunk_bounds(n_blocks)
    out[:] = 0.0
    for c in nb.prange(n_chunks):
        for b in range(c * size, min(n_blocks, (c + 1) * size)):
            for a in range(starts[b], starts[b + 1]):
                i = np.uint64(members[a])
                for e in range(np.uint64(indptr[i]), np.uint64(indptr[i + _ONE])):
                    out[np.uint64(entry[e])] += data[e]
