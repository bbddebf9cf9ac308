"""Which band nodes may be mixed: the one "same sheet" test behind every stencil and interpolation.

Two nodes belong to the same sheet unless their tags disagree (dot product below
``min_dot``: the two banks of a thin fold) or their labels differ (regions that must
never exchange values, such as a mask). Tags (N, q) with q = 0 and labels of size 0
mean "no tags" and "no labels".

The flow kernels do not repeat the test per channel: :func:`neighbour_links` packs, per
node, which axis neighbours are on its sheet, which faces a flux may cross, and the
node's stencil masks into one uint32, computed once per band.
"""
import numba as nb

from ._parallel import chunk_bounds

# Bit layout of the links (2n <= 14 neighbour bits, so up to 7 axes):
# bit e (e = 2d for -e_d, 2d + 1 for +e_d): that neighbour exists and is on the node's sheet;
# bit FACE + e: a flux may cross the face to it (same sheet, both nodes have all 2n neighbours);
# FULL: the node has all 2n neighbours (gradients are taken there); INTERIOR: also the
# second-neighbour nodes (the face-flux divergence is taken there).
FACE = 16
FULL = 1 << 30
INTERIOR = 1 << 31
MAX_AXES = 7


@nb.njit(inline="always", cache=True)
def same_sheet(tags_a, a, tags_b, b, labels_a, labels_b, min_dot):
    """Node a (of tags_a, labels_a) and node b (of tags_b, labels_b) may be mixed."""
    if labels_a.size != 0 and labels_a[a] != labels_b[b]:
        return False
    if tags_a.shape[1] == 0:
        return True
    dot = 0.0
    for t in range(tags_a.shape[1]):
        dot += tags_a[a, t] * tags_b[b, t]
    return dot >= min_dot


@nb.njit(parallel=True, cache=True)
def neighbour_links(nbr, full, interior, tags, labels, min_dot, out):
    """Per-node link bits (see the layout above) into out (N,) uint32.

    nbr : (N, 2n) int32 neighbour table, full / interior : (N,) bool stencil masks,
    tags : (N, q) float64, labels : (N,) or (0,) int32.
    """
    n_pts, n_links = nbr.shape
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            f = 0
            for e in range(n_links):
                j = nbr[i, e]
                if j >= 0 and same_sheet(tags, i, tags, j, labels, labels, min_dot):
                    f |= 1 << e
                    if full[i] and full[j]:
                        f |= 1 << (FACE + e)
            if full[i]:
                f |= FULL
            if interior[i]:
                f |= INTERIOR
            out[i] = f
