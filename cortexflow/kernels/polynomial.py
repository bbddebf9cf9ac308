"""The three-term recurrence of the Chebyshev approximation of exp(t A) (flows.exponential)."""
import numba as nb

from ._parallel import chunk_bounds


@nb.njit(parallel=True, cache=True)
def chebyshev_step(scale, av, t_k, t_km1, coefficient, t_next, acc):
    """t_next = scale * av + 2 t_k - t_km1 (av = A t_k, scale = 4 / rho: T_{k+1} of X = 2 A / rho + I),
    and acc += coefficient * t_next; flat arrays of one shape."""
    a = av.reshape(-1)
    x = t_k.reshape(-1)
    y = t_km1.reshape(-1)
    z = t_next.reshape(-1)
    s = acc.reshape(-1)
    n_items = a.size
    n_chunks, size = chunk_bounds(n_items)
    for c in nb.prange(n_chunks):
        for i in range(c * size, min(n_items, (c + 1) * size)):
            v = scale * a[i] + 2.0 * x[i] - y[i]
            z[i] = v
            s[i] += coefficient * v
