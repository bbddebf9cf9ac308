"""Tensor-product cubic interpolation of band values (the closest-point extension).

Each target point carries the band positions where the 4^(n-1) grid lines of its
4^n-node stencil start (nodes along the last axis are consecutive in a band
sorted by flat index) and its fractional position in the stencil's central cell.
Weights are computed on the fly from that position, so the kernel moves
4 * 4^(n-1) + 8 n bytes of plan per point instead of 12 * 4^n.
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds


@nb.njit(inline="always", cache=True)
def _cubic_weights(s, out, row):
    # Lagrange weights for nodes at -1, 0, 1, 2 evaluated at s in [0, 1).
    out[row, 0] = -s * (s - 1.0) * (s - 2.0) / 6.0
    out[row, 1] = (s + 1.0) * (s - 1.0) * (s - 2.0) / 2.0
    out[row, 2] = -(s + 1.0) * s * (s - 2.0) / 2.0
    out[row, 3] = (s + 1.0) * s * (s - 1.0) / 6.0


@nb.njit(inline="always", cache=True)
def _line_weights(frac, q, n, w, wl):
    """Per-axis cubic weights w (n, 4) and the product weight of every grid line wl (4^(n-1),)."""
    for d in range(n):
        _cubic_weights(frac[q, d], w, d)
    for line in range(wl.size):
        prod = 1.0
        rest = line
        for d in range(n - 2, -1, -1):
            prod *= w[d, rest & 3]
            rest >>= 2
        wl[line] = prod


@nb.njit(parallel=True, cache=True)
def cubic_interpolate(values, line_start, frac, out):
    """``out[q] = sum_nodes w(frac[q]) * values[node]`` for every target q.

    values : (N, m) float64, line_start : (Q, 4^(n-1)) int32, frac : (Q, n) float64,
    out : (Q, m) float64 (written).
    """
    n_targets = line_start.shape[0]
    n_lines = line_start.shape[1]
    n = frac.shape[1]
    m = values.shape[1]
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        w = np.empty((n, 4))
        wl = np.empty(n_lines)
        for q in range(c * size, min(n_targets, (c + 1) * size)):
            _line_weights(frac, q, n, w, wl)
            w0, w1, w2, w3 = w[n - 1, 0], w[n - 1, 1], w[n - 1, 2], w[n - 1, 3]
            for j in range(m):
                acc = 0.0
                for line in range(n_lines):
                    s = line_start[q, line]
                    acc += wl[line] * (w0 * values[s, j] + w1 * values[s + 1, j]
                                       + w2 * values[s + 2, j] + w3 * values[s + 3, j])
                out[q, j] = acc


# fastmath only here: it lets the 16-line sum vectorise (about 20% of a heat step). On the flux
# kernel it made freshly compiled and cached code differ in the last bits, which broke the
# bit-identical results across backends (tests/test_pipeline_backends.py, cold numba cache).
@nb.njit(parallel=True, cache=True, fastmath=True)
def cubic_interpolate_3d(values, line_start, frac, out):
    """:func:`cubic_interpolate` unrolled for n = 3 (the cortex case): same result to rounding, about twice as fast."""
    n_targets = line_start.shape[0]
    m = values.shape[1]
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        w = np.empty((3, 4))
        wab = np.empty(16)
        for q in range(c * size, min(n_targets, (c + 1) * size)):
            for d in range(3):
                _cubic_weights(frac[q, d], w, d)
            for a in range(4):
                for b in range(4):
                    wab[4 * a + b] = w[0, a] * w[1, b]
            c0, c1, c2, c3 = w[2, 0], w[2, 1], w[2, 2], w[2, 3]
            for j in range(m):
                acc = 0.0
                for line in range(16):
                    s = line_start[q, line]
                    acc += wab[line] * (c0 * values[s, j] + c1 * values[s + 1, j]
                                        + c2 * values[s + 2, j] + c3 * values[s + 3, j])
                out[q, j] = acc


@nb.njit(parallel=True, cache=True)
def cubic_interpolate_tagged(values, line_start, frac, node_tags, target_tags, min_dot, out):
    """As :func:`cubic_interpolate`, but nodes whose tag has a dot product below
    ``min_dot`` with the target's tag are excluded.

    Where any node of a cubic stencil is excluded, the target falls back to
    multilinear interpolation over the valid nodes of the central cell
    (renormalised, all weights positive) so that values from the other side of a
    thin fold never enter; where none is valid, to the nearest valid stencil node.
    """
    n_targets = line_start.shape[0]
    n_lines = line_start.shape[1]
    n = frac.shape[1]
    m = values.shape[1]
    q_dim = node_tags.shape[1]
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        w = np.empty((n, 4))
        wl = np.empty(n_lines)
        acc = np.empty(m)
        digits = np.empty(n, dtype=np.int64)
        for q in range(c * size, min(n_targets, (c + 1) * size)):
            all_valid = True
            for line in range(n_lines):
                s = line_start[q, line]
                for k in range(4):
                    dot = 0.0
                    for t in range(q_dim):
                        dot += node_tags[s + k, t] * target_tags[q, t]
                    if dot < min_dot:
                        all_valid = False
            for j in range(m):
                acc[j] = 0.0
            if all_valid:
                _line_weights(frac, q, n, w, wl)
                for line in range(n_lines):
                    s = line_start[q, line]
                    for k in range(4):
                        wk = wl[line] * w[n - 1, k]
                        for j in range(m):
                            acc[j] += wk * values[s + k, j]
                for j in range(m):
                    out[q, j] = acc[j]
                continue
            # Multilinear over the central cell (stencil digits 1 and 2 on every axis).
            total = 0.0
            best = -1
            best_dist = 1e300
            for line in range(n_lines):
                rest = line
                for d in range(n - 2, -1, -1):
                    digits[d] = rest % 4
                    rest //= 4
                s = line_start[q, line]
                for k in range(4):
                    digits[n - 1] = k
                    node = s + k
                    dot = 0.0
                    for t in range(q_dim):
                        dot += node_tags[node, t] * target_tags[q, t]
                    if dot < min_dot:
                        continue
                    dist = 0.0
                    inner = True
                    wk = 1.0
                    for d in range(n):
                        off = digits[d] - 1 - frac[q, d]
                        dist += off * off
                        if digits[d] == 1:
                            wk *= 1.0 - frac[q, d]
                        elif digits[d] == 2:
                            wk *= frac[q, d]
                        else:
                            inner = False
                    if dist < best_dist:
                        best_dist = dist
                        best = node
                    if inner:
                        total += wk
                        for j in range(m):
                            acc[j] += wk * values[node, j]
            if total > 1e-12:
                for j in range(m):
                    out[q, j] = acc[j] / total
            elif best >= 0:
                for j in range(m):
                    out[q, j] = values[best, j]
            else:
                for j in range(m):
                    out[q, j] = np.nan
