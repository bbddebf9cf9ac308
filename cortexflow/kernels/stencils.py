"""Pointwise combinations of band arrays for the time steppers.

The flows' own stencils live in :mod:`.fused` (any dimension) and :mod:`.fused3`
(three axes, one level set); the extension in :mod:`.extension`.
"""
import numba as nb

from ._parallel import chunk_bounds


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
