"""The stabilised velocity of the projected flows in plain numpy (tests only).

An independent statement of the discretisation of docs/math.md: central gradients
(one-sided towards the node's own sheet), face fluxes from the face-averaged level-set
gradients, divergence on interior nodes (without the axes dropped at contacts), the penalty with the flow's local coefficient.
Dense linear algebra (numpy.linalg) instead of the kernels' closed forms. Slow; for small
bands.
"""
import numpy as np

from cortexflow.flows.contacts import contact_links
from cortexflow.kernels.sheets import FACE

PHARMONIC, BELTRAMI, JOINT = "pharmonic", "beltrami", "joint"


def _same(bm, a, b):
    ok = np.ones(len(a), dtype=bool)
    if bm.tags is not None:
        ok &= np.einsum("ij,ij->i", bm.tags[a], bm.tags[b]) >= bm.tag_min_dot
    labels = getattr(bm, "labels", None)
    if labels is not None:
        ok &= labels[a] == labels[b]
    return ok


def _projection(G):
    """P = I - G (G^T G)^-1 G^T and g0 = det(G^T G) for G (F, n, k)."""
    gtg = np.einsum("fak,fal->fkl", G, G)
    P = np.eye(G.shape[1]) - np.einsum("fak,fkl,fbl->fab", G, np.linalg.inv(gtg), G)
    return P, np.linalg.det(gtg)


def _metric(J, kind, group, beta, p, eps):
    """Per group: gamma (F, B), (I + beta^2 A)^-1 (F, B, g, g), |J|^2 (F, B) of J (F, n, C)."""
    F, n, C = J.shape
    Jg = J.reshape(F, n, C // group, group).transpose(0, 2, 1, 3)  # (F, B, n, g)
    A = np.einsum("fbai,fbaj->fbij", Jg, Jg)
    M = np.eye(group) + beta ** 2 * A
    return Jg, np.linalg.det(M), np.linalg.inv(M), np.einsum("fbii->fb", A)


def velocity(bm, u, kind, group, beta=0.0, p=2.0, eps=0.0):
    """F(E u) - c (sum_d 2/h_d^2) (u - E u) for the given kind and channel group size."""
    u = np.asarray(u, dtype=float)
    N, C = u.shape
    B = C // group
    w = bm.extend(u)
    nbr = bm.band.neighbors
    h = bm.band.grid.spacing
    n_axes = h.size
    G = bm.normals
    n = G.shape[1]
    full = np.all(nbr >= 0, axis=1)
    interior = bm.band.has_full_stencil(2) if hasattr(bm.band, "has_full_stencil") else bm.active(2)
    idx = np.arange(N)
    grad = np.zeros((N, n, C))
    for d in range(n_axes):
        lo, hi = nbr[:, 2 * d], nbr[:, 2 * d + 1]
        lo_ok = (lo >= 0) & _same(bm, idx, np.maximum(lo, 0))
        hi_ok = (hi >= 0) & _same(bm, idx, np.maximum(hi, 0))
        lo_n, hi_n = np.where(lo_ok, lo, idx), np.where(hi_ok, hi, idx)
        scale = np.where(lo_ok & hi_ok, 0.5 / h[d], np.where(lo_ok | hi_ok, 1.0 / h[d], 0.0))
        grad[full, d] = ((w[hi_n] - w[lo_n]) * scale[:, None])[full]
    flux = np.zeros((N, n_axes, C))
    for d in range(n_axes):
        jn = nbr[:, 2 * d + 1]
        jj = np.maximum(jn, 0)
        face = (jn >= 0) & full & full[jj] & _same(bm, idx, jj)
        a, b = idx[face], jj[face]
        X = 0.5 * (grad[a] + grad[b])
        X[:, d] = (w[b] - w[a]) / h[d]
        P, g0 = _projection(0.5 * (G[a] + G[b]))
        J = np.einsum("fab,fbj->faj", P, X)
        Jg, gamma, Minv, norm2 = _metric(J, kind, group, beta, p, eps)
        if kind == PHARMONIC:
            factor = np.ones_like(norm2) if p == 2.0 else (norm2 + eps ** 2) ** (0.5 * p - 1)
            rows = np.sqrt(g0)[:, None, None] * Jg[:, :, d, :] * factor[:, :, None]
        else:
            rows = np.sqrt(g0[:, None] * gamma)[:, :, None] * np.einsum("fbi,fbij->fbj", Jg[:, :, d, :], Minv)
        flux[face, d] = rows.reshape(len(a), C)
    P, g0 = _projection(G[full])
    J = np.einsum("fab,fbj->faj", P, grad[full])
    Jg, gamma, Minv, norm2 = _metric(J, kind, group, beta, p, eps)
    sqrt_g = np.ones((N, B))
    coef = np.ones((N, B, group))
    if kind == PHARMONIC:
        sqrt_g[full] = np.sqrt(g0)[:, None]
        if p != 2.0:
            coef[full] = ((norm2 + eps ** 2) ** (0.5 * p - 1))[:, :, None]
    else:
        sqrt_g[full] = np.sqrt(g0[:, None] * gamma)
        if kind == BELTRAMI:
            coef[full] = np.einsum("fbii->fbi", Minv) / np.sqrt(gamma)[:, :, None]
        else:
            coef[full] = (1.0 / ((1.0 + beta ** 2 * norm2) * np.sqrt(gamma)))[:, :, None]
    # the faces each node's divergence takes: the package's contact links (both faces of an axis along
    # which the node meets another bank drop out; tests/test_core_flows.py checks that rule)
    taken = contact_links(bm).astype(np.int64)
    div = np.zeros((N, C))
    for d in range(n_axes):
        lo = np.maximum(nbr[:, 2 * d], 0)
        hi_on = ((taken >> (FACE + 2 * d + 1)) & 1).astype(float)[:, None]
        lo_on = ((taken >> (FACE + 2 * d)) & 1).astype(float)[:, None]
        div[interior] += ((hi_on * flux[:, d] - lo_on * flux[lo, d]) / h[d])[interior]
    div /= np.repeat(sqrt_g, group, axis=1)
    return div - np.sum(2.0 / h ** 2) * coef.reshape(N, C) * (u - w)
