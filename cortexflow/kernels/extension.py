"""The closest-point extension in one pass: cubic interpolation, or a target's least-squares row.

Each target q either takes the tensor-product cubic interpolant of its 4^n stencil
(weights from its fractional position, :mod:`.interpolation`) or, where ``rows[q] >= 0``,
the precomputed least-squares row ``weights[rows[q]]`` over the same stencil nodes
(:func:`.interpolation.quadratic_fit_weights`, for stencils that hold nodes of another
sheet). One pass, each target written once.

The cubic sums axis by axis, the last first (each grid line, then each plane, then the
planes), in the same order for one channel as for many: a target's value does not depend
on how many channels are interpolated together. Many channels run channel-innermost, which the
compiler vectorises.

The kernels read the values at unsigned indices (``np.uint64``): numba then skips the wrap-around
test of negative indices at every read, which made the cubic of one and of three channels 1.5 to
2.5 times as slow (docs/benchmarks.md, "Unsigned indices").
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds
from .interpolation import _line_weights


@nb.njit(inline="always", cache=True)
def _cubic(s):
    """Lagrange weights for nodes at -1, 0, 1, 2 evaluated at s in [0, 1)."""
    return (-s * (s - 1.0) * (s - 2.0) / 6.0, (s + 1.0) * (s - 1.0) * (s - 2.0) / 2.0,
            -(s + 1.0) * s * (s - 2.0) / 2.0, (s + 1.0) * s * (s - 1.0) / 6.0)


@nb.njit(inline="always", cache=True)
def _row(values, line_start, q, weights, r, out):
    """out[q] = sum_k weights[r, k] values[node k of q's stencil]; NaN if the row is all zero."""
    n_lines = line_start.shape[1]
    C = values.shape[1]
    empty = True
    for kk in range(4 * n_lines):
        if weights[r, kk] != 0.0:
            empty = False
    if C < 4:  # a few channels: each summed in a register (out may alias values as far as the compiler
        # knows, so summing into out[q, j] stores and reloads it at every term), in the same order
        for j in range(C):
            total = 0.0
            for line in range(n_lines):
                s = line_start[q, line]
                for kk in range(4):
                    total += weights[r, 4 * line + kk] * values[np.uint64(s + kk), j]
            out[q, j] = total
    else:
        for j in range(C):
            out[q, j] = 0.0
        for line in range(n_lines):
            s = line_start[q, line]
            for kk in range(4):
                wt = weights[r, 4 * line + kk]
                for j in range(C):
                    out[q, j] += wt * values[np.uint64(s + kk), j]
    if empty:
        for j in range(C):
            out[q, j] = np.nan


@nb.njit(parallel=True, cache=True, fastmath={"contract"})
def extend_3d(values, line_start, frac, rows, weights, out):
    """``out[q]`` = cubic interpolant at target q (n = 3), or its least-squares row where rows[q] >= 0.

    values : (N, C), line_start : (Q, 16) int32, frac : (Q, 3), rows : (Q,) int32 or (0,)
    (no rows), weights : (B, 64), out : (Q, C) (written).
    """
    n_targets = line_start.shape[0]
    C = values.shape[1]
    has_rows = rows.size != 0
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        acc = np.empty(C)
        plane = np.empty(C)  # one plane's sum per channel
        for t in range(c * size, min(n_targets, (c + 1) * size)):
            q = np.uint64(t)
            if has_rows and rows[q] >= 0:
                _row(values, line_start, q, weights, rows[q], out)
                continue
            x = _cubic(frac[q, 0])
            y = _cubic(frac[q, 1])
            z0, z1, z2, z3 = _cubic(frac[q, 2])
            # Axis by axis (last first): 16 independent line sums, 4 plane sums, one total.
            if C < 4:  # a few channels: one at a time, in registers
                for j in range(C):
                    total = 0.0
                    for a in range(4):
                        inner = 0.0
                        for b in range(4):
                            s = line_start[q, 4 * a + b]
                            inner += y[b] * (z0 * values[np.uint64(s), j] + z1 * values[np.uint64(s + 1), j]
                                             + z2 * values[np.uint64(s + 2), j] + z3 * values[np.uint64(s + 3), j])
                        total += x[a] * inner
                    out[q, j] = total
                continue
            for j in range(C):
                acc[j] = 0.0
            for a in range(4):
                for j in range(C):
                    plane[j] = 0.0
                for b in range(4):
                    s = line_start[q, 4 * a + b]
                    yb = y[b]
                    for j in range(C):
                        plane[j] += yb * (z0 * values[np.uint64(s), j] + z1 * values[np.uint64(s + 1), j]
                                          + z2 * values[np.uint64(s + 2), j] + z3 * values[np.uint64(s + 3), j])
                xa = x[a]
                for j in range(C):
                    acc[j] += xa * plane[j]
            for j in range(C):
                out[q, j] = acc[j]


@nb.njit(parallel=True, cache=True, fastmath={"contract"})
def extend(values, line_start, frac, rows, weights, out):
    """:func:`extend_3d` for any dimension n (line_start (Q, 4^(n-1)), frac (Q, n), weights (B, 4^n))."""
    n_targets = line_start.shape[0]
    n_lines = line_start.shape[1]
    n = frac.shape[1]
    C = values.shape[1]
    has_rows = rows.size != 0
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        w = np.empty((n, 4))
        wl = np.empty(n_lines)
        for q in range(c * size, min(n_targets, (c + 1) * size)):
            if has_rows and rows[q] >= 0:
                _row(values, line_start, q, weights, rows[q], out)
                continue
            _line_weights(frac, q, n, w, wl)
            z0, z1, z2, z3 = w[n - 1, 0], w[n - 1, 1], w[n - 1, 2], w[n - 1, 3]
            for j in range(C):
                out[q, j] = 0.0
            for line in range(n_lines):
                s = line_start[q, line]
                for j in range(C):
                    out[q, j] += wl[line] * (z0 * values[s, j] + z1 * values[s + 1, j]
                                             + z2 * values[s + 2, j] + z3 * values[s + 3, j])


@nb.njit(parallel=True, cache=True, fastmath={"contract"})
def extend_multilinear(values, line_start, frac, lines, rows, weights, out):
    """``out[q]`` = the multilinear interpolant over the central cell of q's stencil (its 2^n nodes), or
    its least-squares row where rows[q] >= 0: exact on multilinear data, second order, for preconditioners.

    lines : the central lines (:func:`cortexflow.kernels.bounded.central_lines`); the rest as
    :func:`extend`.
    """
    n_targets = line_start.shape[0]
    n = frac.shape[1]
    C = values.shape[1]
    has_rows = rows.size != 0
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        for t in range(c * size, min(n_targets, (c + 1) * size)):
            q = np.uint64(t)
            if has_rows and rows[q] >= 0:
                _row(values, line_start, q, weights, rows[q], out)
                continue
            fz = frac[q, n - 1]
            if n == 3:  # the 4 central lines (digits 11, 12, 21, 22) in registers
                fx, fy = frac[q, 0], frac[q, 1]
                # each central line's second node (the cell's first on it)
                n11, n12 = np.uint64(line_start[q, lines[0]] + 1), np.uint64(line_start[q, lines[1]] + 1)
                n21, n22 = np.uint64(line_start[q, lines[2]] + 1), np.uint64(line_start[q, lines[3]] + 1)
                one = np.uint64(1)
                for j in range(C):
                    out[q, j] = ((1.0 - fx) * ((1.0 - fy) * ((1.0 - fz) * values[n11, j] + fz * values[n11 + one, j])
                                               + fy * ((1.0 - fz) * values[n12, j] + fz * values[n12 + one, j]))
                                 + fx * ((1.0 - fy) * ((1.0 - fz) * values[n21, j] + fz * values[n21 + one, j])
                                         + fy * ((1.0 - fz) * values[n22, j] + fz * values[n22 + one, j])))
                continue
            for j in range(C):
                out[q, j] = 0.0
            for line in lines:
                wl = 1.0
                digits = line
                for d in range(n - 2, -1, -1):  # the line's digit on axis d: 1 (weight 1 - f) or 2 (f)
                    wl *= frac[q, d] if digits % 4 == 2 else 1.0 - frac[q, d]
                    digits //= 4
                s = line_start[q, line]
                for j in range(C):
                    out[q, j] += wl * ((1.0 - fz) * values[np.uint64(s + 1), j] + fz * values[np.uint64(s + 2), j])
