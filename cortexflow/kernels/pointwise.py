"""Pointwise geometry of the flows: projections, metrics and fluxes at one point.

These small functions are shared by the flow kernels (:mod:`.fused`) and by the
tests, which call them through the vectorised wrappers at the bottom of this module.
Scratch arrays are passed in so that nothing allocates per point.

Notation (see docs/math.md): G (n, k) holds the gradients of the level sets
psi_1..psi_k; X (n, m) the ambient gradients of the m data channels; Q an
orthonormal basis of span(G); J = P_G X; A = J^T J; gamma = det(I + beta^2 A).
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds


@nb.njit(inline="always", cache=True)
def orthonormalize(G, Q):
    """Modified Gram-Schmidt on the columns of G into Q; returns det(G^T G) (Lemma 1.1)."""
    n, k = G.shape
    g0 = 1.0
    for col in range(k):
        for a in range(n):
            Q[a, col] = G[a, col]
        for r in range(col):
            dot = 0.0
            for a in range(n):
                dot += Q[a, r] * Q[a, col]
            for a in range(n):
                Q[a, col] -= dot * Q[a, r]
        norm2 = 0.0
        for a in range(n):
            norm2 += Q[a, col] * Q[a, col]
        g0 *= norm2
        inv = 1.0 / np.sqrt(norm2) if norm2 > 0.0 else 0.0
        for a in range(n):
            Q[a, col] *= inv
    return g0


@nb.njit(inline="always", cache=True)
def project(Q, X, J):
    """J = (I - Q Q^T) X: the tangential part of every column of X."""
    n, m = X.shape
    k = Q.shape[1]
    for j in range(m):
        for a in range(n):
            J[a, j] = X[a, j]
        for col in range(k):
            dot = 0.0
            for a in range(n):
                dot += Q[a, col] * X[a, j]
            for a in range(n):
                J[a, j] -= dot * Q[a, col]


@nb.njit(inline="always", cache=True)
def beltrami_cholesky(J, beta, L):
    """Cholesky factor L of I + beta^2 J^T J; returns gamma = det(I + beta^2 J^T J)."""
    n, m = J.shape
    b2 = beta * beta
    gamma = 1.0
    for r in range(m):
        for c in range(r + 1):
            a_rc = 0.0
            for a in range(n):
                a_rc += J[a, r] * J[a, c]
            s = b2 * a_rc + (1.0 if r == c else 0.0)
            for t in range(c):
                s -= L[r, t] * L[c, t]
            if r == c:
                L[r, r] = np.sqrt(s)
                gamma *= s
            else:
                L[r, c] = s / L[c, c]
    return gamma


@nb.njit(inline="always", cache=True)
def cholesky_solve_row(L, J, row, y):
    """y = (L L^T)^-1 J[row, :]."""
    m = L.shape[0]
    for r in range(m):
        s = J[row, r]
        for t in range(r):
            s -= L[r, t] * y[t]
        y[r] = s / L[r, r]
    for r in range(m - 1, -1, -1):
        s = y[r]
        for t in range(r + 1, m):
            s -= L[t, r] * y[t]
        y[r] = s / L[r, r]


@nb.njit(inline="always", cache=True)
def beltrami_flux_closed(J, beta, sqrt_g0, row, L, y, out):
    """Row ``row`` of the Beltrami flux sqrt(g0 gamma) J (I + beta^2 A)^-1 into out (m,).

    Returns sqrt(g0 gamma), the graph's volume element (paper eq. 17 in closed form).
    """
    gamma = beltrami_cholesky(J, beta, L)
    cholesky_solve_row(L, J, row, y)
    scale = sqrt_g0 * np.sqrt(gamma)
    for j in range(y.size):
        out[j] = scale * y[j]
    return scale


@nb.njit(inline="always", cache=True)
def beltrami_flux_gram_schmidt(G, X, beta, row, W, out):
    """The same flux row through the paper's Gram-Schmidt construction (Lemma 1, eq. 7).

    For channel i the (n+m)-dimensional constraint gradients are ordered
    [grad psi_1..grad psi_k, grad f_j (j != i), grad f_i] with
    grad f_j = (-beta grad u_j, e_j). The last Gram-Schmidt vector v is
    P_G' grad f_i and the product of the norms is sqrt(det(G^T G)); the flux of
    channel i is -(1/beta) sqrt(det G^T G) v_x / |v|^2 (x: the spatial part).
    W is (n+m, k+m) scratch. Returns sqrt(det G^T G).
    """
    n, k = G.shape
    m = X.shape[1]
    dim = n + m
    sqrt_g = 1.0
    for i in range(m):
        col = 0
        for l in range(k):
            for a in range(n):
                W[a, col] = G[a, l]
            for a in range(m):
                W[n + a, col] = 0.0
            col += 1
        for step in range(m):
            j = step if step < i else step + 1
            if step == m - 1:
                j = i
            for a in range(n):
                W[a, col] = -beta * X[a, j]
            for a in range(m):
                W[n + a, col] = 1.0 if a == j else 0.0
            col += 1
        norms = 1.0
        last_norm2 = 1.0
        for c in range(k + m):
            for r in range(c):
                dot = 0.0
                nr = 0.0
                for a in range(dim):
                    dot += W[a, r] * W[a, c]
                    nr += W[a, r] * W[a, r]
                f = dot / nr
                for a in range(dim):
                    W[a, c] -= f * W[a, r]
            nc = 0.0
            for a in range(dim):
                nc += W[a, c] * W[a, c]
            norms *= np.sqrt(nc)
            last_norm2 = nc
        sqrt_g = norms
        out[i] = -norms * W[row, k + m - 1] / (beta * last_norm2)
    return sqrt_g


# --- vectorised wrappers (tests and diagnostics; the stencils inline the functions above) ---

@nb.njit(parallel=True, cache=True)
def beltrami_flux_batch(G, X, beta, gram_schmidt, out_flux, out_sqrt_g):
    """Full (n, m) Beltrami fluxes for a batch of points: G (P, n, k), X (P, n, m)."""
    n_pts, n, k = G.shape
    m = X.shape[2]
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        Q = np.empty((n, k))
        J = np.empty((n, m))
        L = np.empty((m, m))
        y = np.empty(m)
        W = np.empty((n + m, k + m))
        for q in range(c * size, min(n_pts, (c + 1) * size)):
            for row in range(n):
                if gram_schmidt:
                    s = beltrami_flux_gram_schmidt(G[q], X[q], beta, row, W, y)
                else:
                    g0 = orthonormalize(G[q], Q)
                    project(Q, X[q], J)
                    s = beltrami_flux_closed(J, beta, np.sqrt(g0), row, L, y, y)
                for j in range(m):
                    out_flux[q, row, j] = y[j]
                out_sqrt_g[q] = s


@nb.njit(parallel=True, cache=True)
def projected_gradient_batch(G, X, out_J, out_g0):
    """J = P_G X and g0 = det(G^T G) for a batch of points."""
    n_pts, n, k = G.shape
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        Q = np.empty((n, k))
        for q in range(c * size, min(n_pts, (c + 1) * size)):
            out_g0[q] = orthonormalize(G[q], Q)
            project(Q, X[q], out_J[q])
