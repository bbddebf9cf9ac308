"""Which band nodes may be mixed: the one "same sheet" test behind every stencil and interpolation.

Two nodes belong to the same sheet unless their tags disagree (dot product below
``min_dot``: the two banks of a thin fold) or their labels differ (regions that must
never exchange values, such as a mask). Tags (N, q) with q = 0 and labels of size 0
mean "no tags" and "no labels".

The flow kernels do not repeat the test per channel: :func:`neighbour_links` packs, per
node, which axis neighbours are on its sheet, which faces a flux may cross, and the
node's stencil masks into one uint32, computed once per band.

A face cut by the test is one of two things: a contact of two sheets of one surface (tags
disagree, labels agree: the banks of a sulcus), or a border of a region (labels differ: a
mask's edge, where the flow's condition is Neumann, no flux). The heat Laplacian treats
them differently (:func:`drop_contact_axes`).
"""
import numba as nb
import numpy as np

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


@nb.njit(inline="always", cache=True)
def _axis_bits(d):
    """The link bits of axis d: both neighbour bits and both face bits."""
    axis = np.int64(3) << (2 * d)
    return axis | (axis << FACE)


@nb.njit(parallel=True, cache=True)
def drop_contact_axes(links, nbr, labels, normals, out, kept):
    """out = links with both neighbour bits (and face bits) of every axis cleared along which the node
    meets another sheet of its own label (a contact of two sheets, not a region's border); a node that
    would lose every axis keeps, of those with a neighbour on its sheet, the two closest to its normal,
    and is marked in ``kept`` (N,) bool.

    For the heat Laplacian: a closed face stands for the node's own value (a zero flux, the
    Neumann condition, right at a region's border). At a contact the surface goes on, and the
    linear extrapolation of the node's own sheet, 2 w_i - w_opposite, stands in for the
    neighbour: the second difference along that axis is then zero, so the axis drops out
    (an error of order |d2 w| instead of |grad w| / h).

    A node that meets another sheet along every axis with a neighbour (between the banks of a
    fold narrower than about two spacings) keeps the two axes closest to its normal, with their
    links as they were (closed faces to the other bank): with no axis left its value would follow
    only the penalty's pull toward its extension, whose least-squares rows there extrapolate
    (sums of |w| well above 1), and the closest-point operator of fsaverage5's pial surfaces at
    the whole cortex's default spacing then has a fast growing mode; with one axis kept a slow one
    remains on the right pial surface
    (tests/test_mesh_smoothing.py::test_no_growing_mode_on_fsaverage5_pial_at_its_default_spacing).
    The extended data are constant along the normal, so a closed face costs about
    |grad u| sin(angle) / h for the axis's angle to the normal, less on these axes than on the
    third, and their second differences damp what is off the manifold. Every flow replaces its
    divergence at the ``kept`` nodes by the tangent-plane form (:class:`cortexflow.flows.contacts.ContactClosure`);
    these links stay where that form cannot be taken. The other flows take these links as the heat
    Laplacian does (``flows.contacts.contact_links``).

    links (N,) from :func:`neighbour_links`, nbr (N, 2n), labels (N,) or (0,) int32: an existing
    neighbour off the node's sheet with the node's label is across a contact; normals (N, n, k).
    """
    n_pts, n_links = nbr.shape
    every = (1 << n_links) - 1
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            given = np.int64(links[i])
            f = given
            kept[i] = False
            for e in range(n_links):
                j = nbr[i, e]
                if j < 0 or (given & (1 << e)) != 0:
                    continue
                if labels.size != 0 and labels[i] != labels[j]:
                    continue  # a region's border: stays closed (Neumann)
                f &= ~_axis_bits(e // 2)
            if (f & every) == 0 and (given & every) != 0:
                best, second, weight, weight2 = 0, -1, -1.0, -1.0
                for d in range(n_links // 2):
                    if (given >> (2 * d)) & 3 == 0:
                        continue  # no neighbour on the node's sheet along this axis
                    w = 0.0
                    for k in range(normals.shape[2]):
                        w += normals[i, d, k] * normals[i, d, k]
                    if w > weight:
                        best, second, weight, weight2 = d, best, w, weight
                    elif w > weight2:
                        second, weight2 = d, w
                f |= given & _axis_bits(best)
                kept[i] = True
                if weight2 >= 0.0:  # a second axis with a neighbour on the sheet
                    f |= given & _axis_bits(second)
            out[i] = f
