"""Kernels of the compact p-harmonic stencil and its frozen-coefficient (lagged-diffusivity) operator.

The compact stencil writes the p-harmonic flux through the face between node i and its
+e_d neighbour j as ``k_f (w_j - w_i) / h_d`` with the face coefficient
``k_f = |P X_f|_eps^(p-2)``, where X_f is the face gradient
(compact difference across the face, averaged central differences along it) and P the
projection onto the tangent space. For data constant along the normals (the closest-point
extension) the ambient flux is tangent, and its divergence on M is the intrinsic one (the
closest-point principle; with k = 1 this is the heat flow's Laplacian). The stabilising
penalty is the stencil's own diagonal ``D_i = sum_faces k_f / h_d^2`` (the operator of
Macdonald and Ruuth, diag L + (L - diag L) E), so

    A(k) u = sum_faces k_f (E u)_j / h_d^2 - D_i u_i,

whose weights on E u are all non-negative: with a bounded extension an explicit step with
``dt D_i <= 1`` and an implicit step are convex combinations (a discrete maximum principle).

The faces are those of the compact stencils' links (the heat Laplacian's): along an axis on which
a node meets the other bank of a fold both of its faces drop out of its row, as the heat
Laplacian's second difference does there (:func:`.sheets.drop_contact_axes`: the linear
extrapolation of the node's own sheet stands for the neighbour across, so the face fluxes of
that axis cancel, an error of order |d(k du)| instead of k |du| / h for the closed face). The
face coefficients themselves are computed on the band's links (0 on a face to another sheet).
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds
from .fused import _gradient
from .pointwise import orthonormalize, project
from .sheets import FACE


def face_coefficients(w, nbr, links, G, inv_h, inv_2h, p, eps, k, grad):
    """k[i, d, j] = |P X|_eps^(p-2) on the face between node i and its +e_d neighbour, 0 where
    the face is closed (a node lacks neighbours, or the nodes are on different sheets).

    w (N, m) extended data, links (N,) the band's link bits (:mod:`.sheets`), G (N, n, q)
    level-set gradients, grad (N, n, m) scratch (written: the nodes' central gradients, taken
    as the fused kernels take them, one-sided towards a node's own sheet, once per node rather
    than once per face end). Surfaces in R^3 (the cortex) take a kernel with the projection in
    scalars, in the general kernel's order of operations (the same bits, in less time: no small arrays).
    """
    _node_gradients(w, nbr, links, inv_2h, grad)
    faces = _surface_faces if inv_h.size == G.shape[1] == 3 and G.shape[2] == 1 else _general_faces
    faces(w, nbr, links, G, inv_h, float(p), float(eps), k, grad)


@nb.njit(parallel=True, cache=True)
def _node_gradients(w, nbr, links, inv_2h, grad):
    n_chunks, size = chunk_bounds(w.shape[0])
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(w.shape[0], (c + 1) * size)):
            _gradient(w, nbr, links, inv_2h, i, grad[i])


@nb.njit(inline="always", cache=True)
def _coefficient(norm2, p):
    # TV's power by the square root: a general power is several times its cost
    return 1.0 / np.sqrt(norm2) if p == 1.0 else norm2 ** (0.5 * p - 1.0)


@nb.njit(parallel=True, cache=True)
def _general_faces(w, nbr, links, G, inv_h, p, eps, k, grad):
    """The face coefficients of any dimension and codimension, from the nodes' gradients ``grad``."""
    n_pts, m = w.shape
    n_axes = inv_h.size
    n = G.shape[1]
    q = G.shape[2]
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        Gf = np.empty((n, q))
        Q = np.empty((n, q))
        X = np.empty((n, m))
        J = np.empty((n, m))
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for d in range(n_axes):
                jn = nbr[i, 2 * d + 1]
                if (np.int64(links[i]) & (1 << (FACE + 2 * d + 1))) == 0:
                    for j in range(m):
                        k[i, d, j] = 0.0
                    continue
                for a in range(n):
                    for l in range(q):
                        Gf[a, l] = 0.5 * (G[i, a, l] + G[jn, a, l])
                    for j in range(m):
                        if a == d:
                            X[a, j] = (w[jn, j] - w[i, j]) * inv_h[d]
                        else:
                            X[a, j] = 0.5 * (grad[i, a, j] + grad[jn, a, j])
                orthonormalize(Gf, Q)
                project(Q, X, J)
                for j in range(m):
                    norm2 = eps * eps
                    for a in range(n):
                        norm2 += J[a, j] * J[a, j]
                    k[i, d, j] = _coefficient(norm2, p)


@nb.njit(inline="always", cache=True)
def _face_gradient(w, grad, inv_h, i, jn, d, a, j):
    """Component a of the face gradient: the difference across the face along its axis d, else the mean."""
    return (w[jn, j] - w[i, j]) * inv_h[a] if a == d else 0.5 * (grad[i, a, j] + grad[jn, a, j])


@nb.njit(parallel=True, cache=True)
def _surface_faces(w, nbr, links, G, inv_h, p, eps, k, grad):
    """:func:`_general_faces` for surfaces in R^3 (n = 3, one level set): the same operations in the same order."""
    n_pts, m = w.shape
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for d in range(3):
                jn = nbr[i, 2 * d + 1]
                if (np.int64(links[i]) & (1 << (FACE + 2 * d + 1))) == 0:
                    for j in range(m):
                        k[i, d, j] = 0.0
                    continue
                # the face's unit normal (orthonormalize's steps)
                g0, g1, g2 = 0.5 * (G[i, 0, 0] + G[jn, 0, 0]), 0.5 * (G[i, 1, 0] + G[jn, 1, 0]), \
                    0.5 * (G[i, 2, 0] + G[jn, 2, 0])
                norm2 = ((0.0 + g0 * g0) + g1 * g1) + g2 * g2
                inv = 1.0 / np.sqrt(norm2) if norm2 > 0.0 else 0.0
                g0, g1, g2 = g0 * inv, g1 * inv, g2 * inv
                for j in range(m):
                    x0, x1, x2 = (_face_gradient(w, grad, inv_h, i, jn, d, 0, j),
                                  _face_gradient(w, grad, inv_h, i, jn, d, 1, j),
                                  _face_gradient(w, grad, inv_h, i, jn, d, 2, j))
                    dot = ((0.0 + g0 * x0) + g1 * x1) + g2 * x2  # project's steps
                    j0, j1, j2 = x0 - dot * g0, x1 - dot * g1, x2 - dot * g2
                    k[i, d, j] = _coefficient(((eps * eps + j0 * j0) + j1 * j1) + j2 * j2, p)


@nb.njit(inline="always", cache=True)
def _low_face(k, nbr, i, d, j):
    lo = nbr[i, 2 * d]
    return k[np.uint64(lo), d, j] if lo >= 0 else 0.0


@nb.njit(inline="always", cache=True)
def _faces(links, nbr, k, i, d, j):
    """(k of the +e_d face, k of the -e_d face) of node i as its own row takes them: 0 where node i's
    links close the face (an axis dropped at a contact, :func:`.sheets.drop_contact_axes`)."""
    li = np.int64(links[i])
    k_hi = k[i, d, j] if (li & (1 << (FACE + 2 * d + 1))) != 0 else 0.0
    k_lo = _low_face(k, nbr, i, d, j) if (li & (1 << (FACE + 2 * d))) != 0 else 0.0
    return k_hi, k_lo


def frozen_operator(w, u, nbr, links, inv_h2, k, out):
    """out = sum_faces k_f w_j / h^2 - D u with D = sum_faces k_f / h^2 (w = E u): the compact
    p-harmonic velocity with coefficients k frozen, stabilised by its own diagonal. Each row takes
    the faces its node's ``links`` open (the compact stencils' links: :func:`.sheets.drop_contact_axes`)."""
    _frozen(w, u, nbr, links, inv_h2, k, _NO_SCALE, out)


def frozen_coupling(w, nbr, links, inv_h2, k, tau, out):
    """out = tau_j sum_faces k_f w_j / h^2: :func:`frozen_operator`'s neighbour part alone, scaled per
    channel (tau (m,); out must not be w)."""
    _frozen(w, _NO_DATA, nbr, links, inv_h2, k, tau, out)


_NO_SCALE = np.zeros(0)
_NO_DATA = np.zeros((0, 0))


@nb.njit(parallel=True, cache=True)
def _frozen(w, u, nbr, links, inv_h2, k, tau, out):
    """:func:`frozen_operator`, or :func:`frozen_coupling` where u is empty (0 rows)."""
    n_pts, m = w.shape
    n = inv_h2.size
    coupling = u.shape[0] == 0
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for j in range(m):
                s = 0.0
                diag = 0.0
                for d in range(n):
                    k_hi, k_lo = _faces(links, nbr, k, i, d, j)
                    if k_hi != 0.0:  # (the neighbours at unsigned indices: no wrap-around test)
                        s += k_hi * w[np.uint64(nbr[i, 2 * d + 1]), j] * inv_h2[d]
                    if k_lo != 0.0:
                        s += k_lo * w[np.uint64(nbr[i, 2 * d]), j] * inv_h2[d]
                    diag += (k_hi + k_lo) * inv_h2[d]
                out[i, j] = tau[j] * s if coupling else s - diag * u[i, j]


@nb.njit(inline="always", cache=True)
def _matrix_row(nbr, inv_h2, k, j, tau, i, cols, vals):
    """Row i of :func:`frozen_matrix` into cols, vals, sorted by column; returns its entries."""
    count = 0
    diag = 0.0
    for d in range(inv_h2.size):
        k_hi = k[i, d, j]
        k_lo = _low_face(k, nbr, i, d, j)
        if k_hi != 0.0:
            cols[count] = nbr[i, 2 * d + 1]
            vals[count] = -tau * k_hi * inv_h2[d]
            count += 1
        if k_lo != 0.0:
            cols[count] = nbr[i, 2 * d]
            vals[count] = -tau * k_lo * inv_h2[d]
            count += 1
        diag += (k_hi + k_lo) * inv_h2[d]
    cols[count] = i
    vals[count] = 1.0 + tau * diag
    count += 1
    for a in range(1, count):  # insertion sort of the row by column
        c, v = cols[a], vals[a]
        b = a - 1
        while b >= 0 and cols[b] > c:
            cols[b + 1] = cols[b]
            vals[b + 1] = vals[b]
            b -= 1
        cols[b + 1] = c
        vals[b + 1] = v
    return count


@nb.njit(parallel=True, cache=True)
def frozen_matrix(nbr, inv_h2, k, j, tau, indptr, indices, data):
    """CSR rows of ``I + tau (D - K)`` for channel j: the frozen operator with the extension
    replaced by the identity (a symmetric M-matrix: a face's coefficient serves both its nodes). It
    keeps the faces of the axes that the operator's rows drop at contacts (dropping them at one
    node of a face only would break the symmetry): a preconditioner, not the operator.

    indptr (N + 1,), indices and data (N (2n + 1),) are filled; returns the number of entries.
    Columns are sorted within a row. The rows' sizes first, then each row in its place: the
    entries and their order (which fixes the multigrid setup's sums) do not depend on the threads.
    """
    n_pts = nbr.shape[0]
    width = 2 * inv_h2.size + 1
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            count = 1
            for d in range(inv_h2.size):
                count += (k[i, d, j] != 0.0) + (_low_face(k, nbr, i, d, j) != 0.0)
            indptr[i + 1] = count
    indptr[0] = 0
    for i in range(n_pts):
        indptr[i + 1] += indptr[i]
    for c in nb.prange(n_chunks):
        cols = np.empty(width, dtype=indices.dtype)
        vals = np.empty(width)
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            count = _matrix_row(nbr, inv_h2, k, j, tau, i, cols, vals)
            start = indptr[i]
            for a in range(count):
                indices[start + a] = cols[a]
                data[start + a] = vals[a]
    return indptr[n_pts]


@nb.njit(parallel=True, cache=True)
def frozen_diagonal(nbr, links, inv_h2, k, out):
    """out[i, j] = D_i = sum of the face coefficients node i's links open / h^2 (the Jacobi
    preconditioner's part)."""
    n_pts, n, m = k.shape
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for j in range(m):
                diag = 0.0
                for d in range(inv_h2.size):
                    k_hi, k_lo = _faces(links, nbr, k, i, d, j)
                    diag += (k_hi + k_lo) * inv_h2[d]
                out[i, j] = diag
