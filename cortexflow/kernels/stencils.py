"""Finite-difference stencils on band arrays: the hot loops of every flow.

All functions take plain arrays: values ``w`` (N, m), the neighbour table
``nbr`` (N, 2n) of :class:`cortexflow.grid.Band`, level-set gradients ``G``
(N, n, k), masks, and write into preallocated outputs.

Gradients and fluxes are vectors of the ambient dimension ``G.shape[1]``; the
stencil runs over ``inv_h.size`` axes, which is smaller for graph domains (the
parameter grid of z = phi(x, y)), where the last ambient gradient row is zero.

Face fluxes live on the faces between a node and its ``+e_d`` neighbour: the
normal derivative is the compact difference across the face and the other
components average the central differences of the two nodes, so the divergence
is second order and has no odd-even decoupling. Optional node tags (N, q) cut
the faces between nodes whose tags disagree (dot < min_dot): no flux crosses
between the two banks of a thin fold.
"""
import numba as nb
import numpy as np

from ._parallel import chunk_bounds
from .pointwise import (
    beltrami_cholesky,
    beltrami_flux_closed,
    beltrami_flux_gram_schmidt,
    orthonormalize,
    pharmonic_flux,
    project,
)

PHARMONIC = 0
BELTRAMI = 1
BELTRAMI_GRAM_SCHMIDT = 2


@nb.njit(inline="always", cache=True)
def _tags_agree(tags, a, b, min_dot):
    q_dim = tags.shape[1]
    if q_dim == 0:
        return True
    dot = 0.0
    for t in range(q_dim):
        dot += tags[a, t] * tags[b, t]
    return dot >= min_dot


@nb.njit(parallel=True, cache=True)
def laplacian(w, u, nbr, inv_h2, active, tags, min_dot, penalty, out):
    """(2n+1)-point Laplacian of w on active nodes, minus penalty (u - w) everywhere.

    The heat flow's whole stabilised velocity in one pass (its diffusion coefficient is 1).
    """
    n_pts, m = w.shape
    n = inv_h2.size
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for j in range(m):
                s = -penalty * (u[i, j] - w[i, j])
                if active[i]:
                    for d in range(n):
                        lo = nbr[i, 2 * d]
                        hi = nbr[i, 2 * d + 1]
                        if not _tags_agree(tags, i, lo, min_dot):
                            lo = i
                        if not _tags_agree(tags, i, hi, min_dot):
                            hi = i
                        s += (w[lo, j] + w[hi, j] - 2.0 * w[i, j]) * inv_h2[d]
                out[i, j] = s


@nb.njit(parallel=True, cache=True)
def central_gradient(w, nbr, inv_2h, full, tags, min_dot, out):
    """Central-difference gradients (N, n, m) where the 2n neighbours exist, 0 elsewhere.

    Across a cut face the one-sided difference towards the agreeing neighbour is used.
    """
    n_pts, m = w.shape
    n = inv_2h.size
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            for d in range(n):
                if not full[i]:
                    for j in range(m):
                        out[i, d, j] = 0.0
                    continue
                lo = nbr[i, 2 * d]
                hi = nbr[i, 2 * d + 1]
                scale = inv_2h[d]
                if not _tags_agree(tags, i, lo, min_dot):
                    lo = i
                    scale = 2.0 * inv_2h[d]
                if not _tags_agree(tags, i, hi, min_dot):
                    hi = i
                    scale = 0.0 if lo == i else 2.0 * inv_2h[d]
                for j in range(m):
                    out[i, d, j] = (w[hi, j] - w[lo, j]) * scale


@nb.njit(inline="always", cache=True)
def _metric3_adjugate(X, beta, adj):
    """For three channels: adj = adjugate of I + beta^2 X^T X (3 x 3); returns its determinant gamma."""
    n = X.shape[0]
    b2 = beta * beta
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for a in range(n):
        x0, x1, x2 = X[a, 0], X[a, 1], X[a, 2]
        a00 += x0 * x0
        a01 += x0 * x1
        a02 += x0 * x2
        a11 += x1 * x1
        a12 += x1 * x2
        a22 += x2 * x2
    m00, m01, m02 = 1.0 + b2 * a00, b2 * a01, b2 * a02
    m11, m12, m22 = 1.0 + b2 * a11, b2 * a12, 1.0 + b2 * a22
    adj[0, 0] = m11 * m22 - m12 * m12
    adj[0, 1] = m02 * m12 - m01 * m22
    adj[0, 2] = m01 * m12 - m02 * m11
    adj[1, 1] = m00 * m22 - m02 * m02
    adj[1, 2] = m01 * m02 - m00 * m12
    adj[2, 2] = m00 * m11 - m01 * m01
    adj[1, 0], adj[2, 0], adj[2, 1] = adj[0, 1], adj[0, 2], adj[1, 2]
    return m00 * adj[0, 0] + m01 * adj[0, 1] + m02 * adj[0, 2]


@nb.njit(inline="always", cache=True)
def _node_metric(J, g0, kind, beta, p, eps, L, y, coef, i):
    """Volume element at a node from its projected gradients J, and the channels' diffusion
    coefficients (coef[i, :]) that scale the stabilising penalty."""
    n, m = J.shape
    if kind == PHARMONIC:
        for j in range(m):
            norm2 = eps * eps
            for a in range(n):
                norm2 += J[a, j] * J[a, j]
            coef[i, j] = 1.0 if p == 2.0 else norm2 ** (0.5 * p - 1.0)
        return np.sqrt(g0)
    if m == 3:
        gamma = _metric3_adjugate(J, beta, L)
        root = np.sqrt(gamma)
        for j in range(3):
            coef[i, j] = L[j, j] / (gamma * root)
        return np.sqrt(g0) * root
    gamma = beltrami_cholesky(J, beta, L)
    for j in range(m):
        # Diagonal entry j of (L L^T)^-1: forward-solve with e_j, take the squared norm.
        for r in range(m):
            acc = 1.0 if r == j else 0.0
            for t in range(r):
                acc -= L[r, t] * y[t]
            y[r] = acc / L[r, r]
        diag = 0.0
        for r in range(m):
            diag += y[r] * y[r]
        coef[i, j] = diag / np.sqrt(gamma)
    return np.sqrt(g0 * gamma)


@nb.njit(inline="always", cache=True)
def _open_face(nbr, full, tags, min_dot, i, d):
    """The +e_d neighbour of node i if a flux may cross that face, else -1."""
    jn = nbr[i, 2 * d + 1]
    if jn < 0 or not full[i] or not full[jn] or not _tags_agree(tags, i, jn, min_dot):
        return -1
    return jn


@nb.njit(parallel=True, cache=True)
def face_fluxes(w, grad, nbr, G, inv_h, full, kind, beta, p, eps, tags, min_dot,
                flux, sqrt_g, coef):
    """Fluxes through the +e_d faces of every node and the volume element at nodes.

    flux[i, d, :] is row d of the flow's flux at the face between node i and its
    +e_d neighbour (0 where the face is cut or a node lacks neighbours);
    sqrt_g[i] is the volume element the divergence is divided by: sqrt(g0 gamma)
    for Beltrami, sqrt(g0) for the p-harmonic flows; coef[i, j] is channel j's
    diffusion coefficient at the node (p-harmonic: |Du_j|_eps^(p-2); Beltrami:
    [(I + beta^2 A)^-1]_jj / sqrt(gamma)), which scales the stabilising penalty.
    """
    n_pts, m = w.shape
    n_axes = inv_h.size  # stencil axes; the ambient dimension n may be larger (graph domains)
    n = G.shape[1]
    k = G.shape[2]
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        Gf = np.empty((n, k))
        Q = np.empty((n, k))
        X = np.empty((n, m))
        J = np.empty((n, m))
        L = np.empty((m, m))
        y = np.empty(m)
        W = np.empty((n + m, k + m))
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            if full[i]:
                g0 = orthonormalize(G[i], Q)
                project(Q, grad[i], J)
                sqrt_g[i] = _node_metric(J, g0, kind, beta, p, eps, L, y, coef, i)
            else:
                sqrt_g[i] = 1.0
                for j in range(m):
                    coef[i, j] = 1.0
            for d in range(n_axes):
                jn = _open_face(nbr, full, tags, min_dot, i, d)
                if jn < 0:
                    for j in range(m):
                        flux[i, d, j] = 0.0
                    continue
                for a in range(n):
                    for l in range(k):
                        Gf[a, l] = 0.5 * (G[i, a, l] + G[jn, a, l])
                    for j in range(m):
                        if a == d:
                            X[a, j] = (w[jn, j] - w[i, j]) * inv_h[d]
                        else:
                            X[a, j] = 0.5 * (grad[i, a, j] + grad[jn, a, j])
                if kind == BELTRAMI_GRAM_SCHMIDT:
                    beltrami_flux_gram_schmidt(Gf, X, beta, d, W, y)
                else:
                    g0f = orthonormalize(Gf, Q)
                    project(Q, X, J)
                    if kind == BELTRAMI:
                        beltrami_flux_closed(J, beta, np.sqrt(g0f), d, L, y, y)
                    else:
                        pharmonic_flux(J, p, eps, np.sqrt(g0f), d, y)
                for j in range(m):
                    flux[i, d, j] = y[j]


@nb.njit(parallel=True, cache=True)
def face_fluxes_codim1(w, grad, nbr, G, inv_h, full, kind, beta, p, eps, tags, min_dot,
                       flux, sqrt_g, coef):
    """:func:`face_fluxes` for one level set (k = 1), closed forms only: the same result
    with P = I - g g^T / |g|^2 written out and one square root per face."""
    n_pts, m = w.shape
    n_axes = inv_h.size
    n = G.shape[1]
    b2 = beta * beta
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        g = np.empty(n)
        X = np.empty((n, m))
        L = np.empty((m, m))
        y = np.empty(m)
        J = np.empty((n, m))
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            if full[i]:
                g0 = 0.0
                for a in range(n):
                    g0 += G[i, a, 0] * G[i, a, 0]
                inv_g0 = 1.0 / g0
                for j in range(m):
                    dot = 0.0
                    for a in range(n):
                        dot += G[i, a, 0] * grad[i, a, j]
                    for a in range(n):
                        J[a, j] = grad[i, a, j] - dot * inv_g0 * G[i, a, 0]
                sqrt_g[i] = _node_metric(J, g0, kind, beta, p, eps, L, y, coef, i)
            else:
                sqrt_g[i] = 1.0
                for j in range(m):
                    coef[i, j] = 1.0
            for d in range(n_axes):
                jn = _open_face(nbr, full, tags, min_dot, i, d)
                if jn < 0:
                    for j in range(m):
                        flux[i, d, j] = 0.0
                    continue
                g0f = 0.0
                for a in range(n):
                    g[a] = 0.5 * (G[i, a, 0] + G[jn, a, 0])
                    g0f += g[a] * g[a]
                inv_g0f = 1.0 / g0f
                for j in range(m):
                    dot = 0.0
                    for a in range(n):
                        if a == d:
                            X[a, j] = (w[jn, j] - w[i, j]) * inv_h[d]
                        else:
                            X[a, j] = 0.5 * (grad[i, a, j] + grad[jn, a, j])
                        dot += g[a] * X[a, j]
                    dot *= inv_g0f
                    for a in range(n):
                        X[a, j] -= dot * g[a]
                if kind == PHARMONIC:
                    root = np.sqrt(g0f)
                    for j in range(m):
                        if p == 2.0:
                            flux[i, d, j] = root * X[d, j]
                        else:
                            norm2 = eps * eps
                            for a in range(n):
                                norm2 += X[a, j] * X[a, j]
                            flux[i, d, j] = root * X[d, j] * norm2 ** (0.5 * p - 1.0)
                elif m == 1:
                    gamma = 1.0
                    for a in range(n):
                        gamma += b2 * X[a, 0] * X[a, 0]
                    flux[i, d, 0] = X[d, 0] * np.sqrt(g0f / gamma)
                elif m == 3:
                    gamma = _metric3_adjugate(X, beta, L)
                    scale = np.sqrt(g0f / gamma)
                    for j in range(3):
                        flux[i, d, j] = scale * (L[j, 0] * X[d, 0] + L[j, 1] * X[d, 1] + L[j, 2] * X[d, 2])
                else:
                    beltrami_flux_closed(X, beta, np.sqrt(g0f), d, L, y, y)
                    for j in range(m):
                        flux[i, d, j] = y[j]


@nb.njit(parallel=True, cache=True)
def divergence(flux, sqrt_g, nbr, inv_h, active, out):
    """out[i] = sqrt_g[i]^-1 sum_d (flux[i, d] - flux[i - e_d, d]) / h_d on active nodes."""
    n_pts, _, m = flux.shape
    n = inv_h.size
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            if not active[i]:
                for j in range(m):
                    out[i, j] = 0.0
                continue
            inv_g = 1.0 / sqrt_g[i]
            for j in range(m):
                s = 0.0
                for d in range(n):
                    s += (flux[i, d, j] - flux[nbr[i, 2 * d], d, j]) * inv_h[d]
                out[i, j] = s * inv_g


@nb.njit(parallel=True, cache=True)
def energy_density(grad, G, full, kind, beta, p, eps, out):
    """Energy per unit area at nodes, from central gradients.

    Beltrami: (sqrt(gamma) - 1) / beta^2 (the graph's excess area, -> |Du|^2/2 as
    beta -> 0); p-harmonic: sum_i ((|Du_i|^2 + eps^2)^(p/2) - eps^p) / p.
    """
    n_pts, n, m = grad.shape
    k = G.shape[2]
    n_chunks, size = chunk_bounds(n_pts)
    for c in nb.prange(n_chunks):
        Q = np.empty((n, k))
        J = np.empty((n, m))
        L = np.empty((m, m))
        for i in range(c * size, min(n_pts, (c + 1) * size)):
            if not full[i]:
                out[i] = 0.0
                continue
            orthonormalize(G[i], Q)
            project(Q, grad[i], J)
            if kind != PHARMONIC:
                out[i] = (np.sqrt(beltrami_cholesky(J, beta, L)) - 1.0) / (beta * beta)
                continue
            e = 0.0
            for j in range(m):
                norm2 = 0.0
                for a in range(n):
                    norm2 += J[a, j] * J[a, j]
                e += ((norm2 + eps * eps) ** (0.5 * p) - eps ** p) / p
            out[i] = e


@nb.njit(parallel=True, cache=True)
def axpby(a, x, b, y, out):
    """out = a x + b y over flat arrays (the time steppers' combinations)."""
    xf = x.reshape(-1)
    yf = y.reshape(-1)
    of = out.reshape(-1)
    n_items = xf.size
    n_chunks, size = chunk_bounds(n_items)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_items, (c + 1) * size)):
            of[i] = a * xf[i] + b * yf[i]


@nb.njit(parallel=True, cache=True)
def penalized_velocity(fw, u, w, penalty, coef, out):
    """out = F(E u) - penalty coef (u - E u): the stabilised closest-point velocity."""
    ff = fw.reshape(-1)
    uf = u.reshape(-1)
    wf = w.reshape(-1)
    cf = coef.reshape(-1)
    of = out.reshape(-1)
    n_items = uf.size
    n_chunks, size = chunk_bounds(n_items)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_items, (c + 1) * size)):
            of[i] = ff[i] - penalty * cf[i] * (uf[i] - wf[i])


@nb.njit(parallel=True, cache=True)
def rkl2_combine(mu, nu, mu_tilde, gamma_tilde, tau, y1, y2, y0, ly1, ly0, out):
    """One RKL2 stage: mu Y_{j-1} + nu Y_{j-2} + (1-mu-nu) Y_0 + tau (mu~ L(Y_{j-1}) + gamma~ L(Y_0))."""
    a = y1.reshape(-1)
    b = y2.reshape(-1)
    z = y0.reshape(-1)
    la = ly1.reshape(-1)
    lz = ly0.reshape(-1)
    of = out.reshape(-1)
    rest = 1.0 - mu - nu
    n_items = a.size
    n_chunks, size = chunk_bounds(n_items)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_items, (c + 1) * size)):
            of[i] = (mu * a[i] + nu * b[i] + rest * z[i]
                     + tau * (mu_tilde * la[i] + gamma_tilde * lz[i]))
