"""Bounded interpolation and range clipping: the kernels of the maximum-principle limiter.

The tensor-product cubic of :mod:`cortexflow.kernels.interpolation` overshoots next to
a jump (up to 6% of the jump per axis, about 20% at a corner in 3-D) and the
edge-preserving flows keep such overshoots. Clipping the cubic value at a point to the
range of the 2^n nodes of the grid cell that contains it (Bermejo and Staniforth 1992,
the quasi-monotone semi-Lagrangian scheme) keeps every interpolated value inside the
range of the data; where the data are smooth the cubic already lies in that range,
except within a cell of a smooth extremum, where the clip changes it by O(h^2) on a
set of O(h) measure (measured: no loss of order, docs/math.md).
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds


def central_lines(ndim: int) -> np.ndarray:
    """Indices of the 2^(n-1) grid lines of a 4^n stencil that pass through its central cell
    (all digits but the last axis's in {1, 2}, ordered as ``line_start``)."""
    lines = [0]
    for _ in range(ndim - 1):
        lines = [4 * line + digit for line in lines for digit in (1, 2)]
    return np.asarray(lines, dtype=np.int64)


@nb.njit(inline="always", cache=True)
def _clamp(out, q, j, lo, hi):
    """out[q, j] clipped to [lo, hi] (NaN stays NaN)."""
    x = out[q, j]
    if x < lo:
        out[q, j] = lo
    elif x > hi:
        out[q, j] = hi


@nb.njit(parallel=True, cache=True)
def clip_to_cells(values, line_start, lines, skip, out):
    """Clip ``out[q]`` to the range of ``values`` over the central cell of q's stencil.

    values : (N, m), line_start : (Q, 4^(n-1)) int32, lines : central line indices
    (:func:`central_lines`), skip : (Q,) bool, targets left as they are (the rows of a tag
    fallback, clipped by :func:`clip_rows_to_cells`), out : (Q, m) (clipped in place).
    NaN stays NaN.
    """
    n_targets = line_start.shape[0]
    m = values.shape[1]
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        for q in range(c * size, min(n_targets, (c + 1) * size)):
            if skip[q]:
                continue
            for j in range(m):
                lo = np.inf
                hi = -np.inf
                for line in lines:
                    s = line_start[q, line]
                    for k in range(1, 3):
                        v = values[s + k, j]
                        lo = min(lo, v)
                        hi = max(hi, v)
                _clamp(out, q, j, lo, hi)


@nb.njit(parallel=True, cache=True)
def clip_rows_to_cells(values, targets, nodes, weights, cell_positions, out):
    """Clip the rows of a tag fallback (the least-squares rows of :mod:`cortexflow.kernels.extension`) to the
    range of their agreeing nodes (non-zero weight) in the central cell, or in the whole stencil
    where no node of the central cell agrees.

    cell_positions : the 2^n positions of the central cell in a row of ``nodes``.
    """
    n_rows, width = nodes.shape
    m = values.shape[1]
    every = np.arange(width).astype(cell_positions.dtype)
    n_chunks, size = chunk_bounds(n_rows)
    for c in nb.prange(n_chunks):
        for b in range(c * size, min(n_rows, (c + 1) * size)):
            q = targets[b]
            in_cell = False
            for k in cell_positions:
                if weights[b, k] != 0.0:
                    in_cell = True
            positions = cell_positions if in_cell else every
            for j in range(m):
                lo = np.inf
                hi = -np.inf
                for k in positions:
                    if weights[b, k] != 0.0:
                        lo = min(lo, values[nodes[b, k], j])
                        hi = max(hi, values[nodes[b, k], j])
                _clamp(out, q, j, lo, hi)


@nb.njit(parallel=True, cache=True)
def clip_channels(u, lo, hi):
    """Clip column j of u (N, m) to [lo[j], hi[j]] in place; returns the largest amount removed."""
    n_pts, m = u.shape
    n_chunks, size = chunk_bounds(n_pts)
    excess = np.zeros(n_chunks)
    for c in nb.prange(n_chunks):
        worst = 0.0
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for j in range(m):
                x = u[i, j]
                if x < lo[j]:
                    worst = max(worst, lo[j] - x)
                    u[i, j] = lo[j]
                elif x > hi[j]:
                    worst = max(worst, x - hi[j])
                    u[i, j] = hi[j]
        excess[c] = worst
    return excess.max()
