"""Interpolation plans of the closest-point extension: cubic weights and least-squares rows.

Each target point carries the band positions where the 4^(n-1) grid lines of its
4^n-node stencil start (nodes along the last axis are consecutive in a band
sorted by flat index) and its fractional position in the stencil's central cell.
Weights are computed on the fly from that position, so the kernels move
4 * 4^(n-1) + 8 n bytes of plan per point instead of 12 * 4^n.

Where tags or labels say that some nodes of a stencil belong to another sheet (the
opposite bank of a thin fold, the far side of a sharp crown, another region), the target
instead takes a weighted least-squares quadratic over the nodes of its own sheet: its
weights depend on the geometry alone, so they are computed once
(:func:`quadratic_fit_weights`) and applied as explicit rows by the extension kernels of
:mod:`.extension`, which also evaluate the cubic.
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds
from .pointwise import cholesky_solve_row
from .sheets import same_sheet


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
def stencil_tags_agree(line_start, node_tags, target_tags, node_labels, target_labels, min_dot, out):
    """``out[q]``: every node of q's stencil is on q's sheet (:func:`.sheets.same_sheet`).

    line_start : (Q, 4^(n-1)) int32, node_tags : (N, t), target_tags : (Q, t), node_labels : (N,)
    and target_labels : (Q,) int32, or both empty; out : (Q,) bool (written).
    """
    n_targets, n_lines = line_start.shape
    n_chunks, size = chunk_bounds(n_targets)
    for c in nb.prange(n_chunks):
        for q in range(c * size, min(n_targets, (c + 1) * size)):
            agree = True
            for line in range(n_lines):
                s = line_start[q, line]
                for k in range(4):
                    if not same_sheet(node_tags, s + k, target_tags, q, node_labels, target_labels, min_dot):
                        agree = False
            out[q] = agree


@nb.njit(inline="always", cache=True)
def _quadratic_basis(off, phi):
    """Monomials of total degree <= 2 of the offset ``off`` (n,): 1, x_a, x_a x_b (a <= b)."""
    n = off.size
    phi[0] = 1.0
    for a in range(n):
        phi[1 + a] = off[a]
    col = 1 + n
    for a in range(n):
        for b in range(a, n):
            phi[col] = off[a] * off[b]
            col += 1


@nb.njit(parallel=True, cache=True)
def quadratic_fit_weights(line_start, frac, targets, node_tags, target_tags, node_labels, target_labels, min_dot,
                          width, weights):
    """Interpolation weights of a weighted least-squares quadratic over the agreeing nodes of a stencil.

    For each listed target q = targets[b], the nodes of its 4^n stencil on q's sheet
    (:func:`.sheets.same_sheet`: tags with dot >= min_dot, equal labels) get the weights
    of the value at q of the quadratic that fits them best under Gaussian weights
    exp(-|offset|^2 / width^2) (offsets in grid spacings); the other nodes get zero. The fit
    reproduces quadratics exactly and uses no value from a disagreeing node. Where the
    agreeing nodes do not determine a quadratic (two layers of them, or one), a ridge makes
    the fit linear (or flat) in the undetermined directions. ``weights[b]`` sums to 1 (all zero if no node agrees).

    targets : (B,) int64 positions in the plan, weights : (B, 4^n) float64 (written),
    ordered like :meth:`cortexflow.core.interpolation.InterpolationPlan.nodes`.
    """
    n_fit = targets.size
    n_lines = line_start.shape[1]
    n = frac.shape[1]
    P = 1 + n + n * (n + 1) // 2
    n_chunks, size = chunk_bounds(n_fit)
    for c in nb.prange(n_chunks):
        off = np.empty(n)
        phis = np.empty((4 * n_lines, P))
        fit_w = np.empty(4 * n_lines)
        M = np.empty((P, P))
        coef = np.empty(P)
        e0 = np.zeros((1, P))
        e0[0, 0] = 1.0
        digits = np.empty(n, dtype=np.int64)
        for b in range(c * size, min(n_fit, (c + 1) * size)):
            q = targets[b]
            for i in range(P):
                for j in range(P):
                    M[i, j] = 0.0
            for line in range(n_lines):
                rest = line
                for d in range(n - 2, -1, -1):
                    digits[d] = rest & 3
                    rest >>= 2
                s = line_start[q, line]
                for k in range(4):
                    digits[n - 1] = k
                    node = 4 * line + k
                    agree = same_sheet(node_tags, s + k, target_tags, q, node_labels, target_labels, min_dot)
                    r2 = 0.0
                    for d in range(n):
                        off[d] = digits[d] - 1 - frac[q, d]
                        r2 += off[d] * off[d]
                    fit_w[node] = np.exp(-r2 / (width * width)) if agree else 0.0
                    _quadratic_basis(off, phis[node])
                    wk = fit_w[node]
                    if wk > 0.0:
                        for i in range(P):
                            for j in range(i + 1):
                                M[i, j] += wk * phis[node, i] * phis[node, j]
            total = M[0, 0]
            if total <= 0.0:
                for node in range(4 * n_lines):
                    weights[b, node] = 0.0
                continue
            # Where the quadratic terms are undetermined they go to zero, not the linear ones:
            # a ridge a million times stronger on them; the tiny one on the linear terms
            # only keeps the factorisation defined on a single layer of nodes.
            for i in range(1, 1 + n):
                M[i, i] += 1e-12 * total
            for i in range(1 + n, P):
                M[i, i] += 1e-6 * total
            # Cholesky (lower triangle, in place), then M coef = e_0
            for j in range(P):
                acc = M[j, j]
                for k in range(j):
                    acc -= M[j, k] * M[j, k]
                M[j, j] = np.sqrt(acc)
                for i in range(j + 1, P):
                    acc = M[i, j]
                    for k in range(j):
                        acc -= M[i, k] * M[j, k]
                    M[i, j] = acc / M[j, j]
            cholesky_solve_row(M, e0, 0, coef)
            for node in range(4 * n_lines):
                acc = 0.0
                if fit_w[node] > 0.0:
                    for i in range(P):
                        acc += coef[i] * phis[node, i]
                weights[b, node] = fit_w[node] * acc
