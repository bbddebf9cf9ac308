"""The flows' velocity in one pass over the band: gradients, face fluxes, divergence, penalty.

Input is the extended data ``w`` (N, C) (and the state ``u`` for the penalty); nothing of
size (N, n, C) is stored. The band is cut into blocks of consecutive nodes; a block keeps
its nodes' central gradients and the fluxes through their -e_d faces in a scratch buffer
of about BLOCK_BYTES, so every face is computed once, except the faces between two blocks,
which both blocks compute (with the same arithmetic: results do not depend on the block
size or the thread count).

Channels come in groups of ``group`` consecutive columns, each with its own metric:
``group = C`` is one coupled vector (the paper's colour images, a recording in joint mode),
``group = 1`` a batch of scalar frames. Flux kinds (docs/math.md):

PHARMONIC
    sqrt(g0) J / |J|_eps^(2-p), |J| the Frobenius norm over the group (group 1: channel by
    channel, eq. 14); penalty coefficient |J|_eps^(p-2) per group.
BELTRAMI
    sqrt(g0 gamma) J (I + beta^2 J^T J)^-1 per group (eqs. 7, 13, 17); penalty coefficient
    per channel, [(I + beta^2 J^T J)^-1]_jj / sqrt(gamma).
BELTRAMI_JOINT
    the same flux, with one penalty coefficient per node built from invariants,
    1 / ((1 + beta^2 |J|_F^2) sqrt(gamma)), so that the velocity is equivariant under
    orthogonal mixing of the group's channels and under appending zero channels.
BELTRAMI_GRAM_SCHMIDT
    the BELTRAMI flux through the paper's Gram-Schmidt construction (Lemma 1).

For groups of two or more channels the Beltrami flux is evaluated in the tangent space:
with an orthonormal tangent basis T (n x (n-k), from Householder reflectors of the level-set
gradients) and W = T^T X, J = T W, and J (I_g + beta^2 J^T J)^-1 = T (I + beta^2 W W^T)^-1 W
(push-through): one (n-k) x (n-k) solve per face for the whole group, then n - k
multiply-adds per channel. Sums over the channels of a group run in LANES interleaved
partial sums (a fixed order written here, not a compiler's reassociation), which the
compiler can vectorise.
"""
import numba as nb
import numpy as np

from .pointwise import beltrami_flux_gram_schmidt, orthonormalize
from .sheets import FACE, FULL, INTERIOR

PHARMONIC = 0
BELTRAMI = 1
BELTRAMI_JOINT = 2
BELTRAMI_GRAM_SCHMIDT = 3

BLOCK_BYTES = 1 << 20  # per-block gradient and flux buffer: within a core's L2 cache
MIN_BLOCKS = 16  # enough blocks to keep every thread busy
LANES = 16


# --- gradients ------------------------------------------------------------------------

@nb.njit(inline="always", cache=True)
def _gradient(w, nbr, links, inv_2h, i, out):
    """Central differences of w at node i into out (n, C); one-sided towards the node's own sheet.

    Zero where the node lacks a neighbour, and on the rows past the stencil axes (the height
    axis of a graph domain).
    """
    _gradient_c(w, nbr, links, inv_2h, i, out, w.shape[1])


@nb.njit(inline="always", cache=True)
def _gradient_c(w, nbr, links, inv_2h, i, out, C):
    """:func:`_gradient` of the first C channels (C a compile-time constant where the caller fixes it)."""
    f = np.int64(links[i])
    first_zero = inv_2h.size if (f & FULL) != 0 else 0
    for a in range(first_zero, out.shape[0]):
        for j in range(C):
            out[a, j] = 0.0
    if first_zero == 0:
        return
    for d in range(inv_2h.size):
        lo = nbr[i, 2 * d]
        hi = nbr[i, 2 * d + 1]
        scale = inv_2h[d]
        if (f & (1 << (2 * d))) == 0:
            lo = i
            scale = 2.0 * inv_2h[d]
        if (f & (1 << (2 * d + 1))) == 0:
            hi = i
            scale = 0.0 if lo == i else 2.0 * inv_2h[d]
        for j in range(C):
            out[d, j] = (w[np.uint64(hi), j] - w[np.uint64(lo), j]) * scale  # unsigned: no wrap-around test


@nb.njit(inline="always", cache=True)
def _project(Gn, X, Q, dots):
    """X <- P X, P the projection off span(Gn) (n, k); returns det(Gn^T Gn)."""
    n, k = Gn.shape
    C = X.shape[1]
    if k == 1:
        g0 = 0.0
        for a in range(n):
            g0 += Gn[a, 0] * Gn[a, 0]
        inv = 1.0 / g0
        for j in range(C):
            dots[0, j] = 0.0
        for a in range(n):
            for j in range(C):
                dots[0, j] += Gn[a, 0] * X[a, j]
        for j in range(C):
            dots[0, j] *= inv
        for a in range(n):
            for j in range(C):
                X[a, j] -= dots[0, j] * Gn[a, 0]
        return g0
    g0 = orthonormalize(Gn, Q)
    for col in range(k):
        for j in range(C):
            dots[col, j] = 0.0
        for a in range(n):
            for j in range(C):
                dots[col, j] += Q[a, col] * X[a, j]
    for col in range(k):
        for a in range(n):
            for j in range(C):
                X[a, j] -= dots[col, j] * Q[a, col]
    return g0


# --- tangent coordinates (groups of channels) -----------------------------------------------

@nb.njit(inline="always", cache=True)
def _householder(Gn, R, V, tau):
    """Reflectors H_l = I - tau_l v_l v_l^T (v_l in V[:, l]) with H_k .. H_1 Gn upper triangular.

    Q = H_1 .. H_k is orthogonal and its last n - k columns span the tangent space.
    Returns det(Gn^T Gn) (the product of the squared diagonal of R).
    """
    n, k = Gn.shape
    for a in range(n):
        for l in range(k):
            R[a, l] = Gn[a, l]
    g0 = 1.0
    for l in range(k):
        norm2 = 0.0
        for a in range(l, n):
            norm2 += R[a, l] * R[a, l]
        norm = np.sqrt(norm2)
        alpha = -norm if R[l, l] >= 0.0 else norm  # H x = alpha e_l, no cancellation in v_l
        for a in range(n):
            V[a, l] = R[a, l] if a > l else 0.0
        V[l, l] = R[l, l] - alpha
        vv = V[l, l] * V[l, l] + (norm2 - R[l, l] * R[l, l])
        tau[l] = 2.0 / vv if vv > 0.0 else 0.0
        for c in range(l, k):
            s = 0.0
            for a in range(l, n):
                s += V[a, l] * R[a, c]
            for a in range(l, n):
                R[a, c] -= tau[l] * s * V[a, l]
        g0 *= norm2
    return g0


@nb.njit(inline="always", cache=True)
def _reflect(V, tau, X, s):
    """X <- H_k .. H_1 X (rows k.. then hold the tangent coordinates W); s (C,) scratch."""
    n, k = V.shape
    C = X.shape[1]
    for l in range(k):
        for j in range(C):
            s[j] = 0.0
        for a in range(l, n):
            for j in range(C):
                s[j] += V[a, l] * X[a, j]
        for j in range(C):
            s[j] *= tau[l]
        for a in range(l, n):
            for j in range(C):
                X[a, j] -= s[j] * V[a, l]


@nb.njit(inline="always", cache=True)
def _tangent_row(V, tau, d, t, e):
    """t[c] = Q[d, k + c], row d of the tangent basis; e (n,) scratch."""
    n, k = V.shape
    for c in range(n - k):
        for a in range(n):
            e[a] = 1.0 if a == k + c else 0.0
        for l in range(k - 1, -1, -1):
            s = 0.0
            for a in range(l, n):
                s += V[a, l] * e[a]
            for a in range(l, n):
                e[a] -= tau[l] * s * V[a, l]
        t[c] = e[d]


@nb.njit(inline="always", cache=True)
def _channel_squares(X, n, C, start, scale, out):
    """out[j] = start + the sum over the n rows of scale X[a, j]^2 for the C channels (vectorised over channels)."""
    for j in range(C):
        out[j] = start
    for a in range(n):
        for j in range(C):
            out[j] += scale * X[a, j] * X[a, j]


@nb.njit(inline="always", cache=True)
def _group_dot(X, r1, r2, j0, j1, part):
    """sum_{j0 <= j < j1} X[r1, j] X[r2, j]: LANES interleaved partial sums, then the rest in order."""
    n_full = (j1 - j0) // LANES
    total = 0.0
    if n_full > 0:
        for lane in range(LANES):
            part[lane] = 0.0
        for blk in range(n_full):
            base = j0 + blk * LANES
            for lane in range(LANES):
                part[lane] += X[r1, base + lane] * X[r2, base + lane]
        for lane in range(LANES):
            total += part[lane]
    for j in range(j0 + n_full * LANES, j1):
        total += X[r1, j] * X[r2, j]
    return total


@nb.njit(inline="always", cache=True)
def _tangent_metric(X, k, j0, j1, b2, M, part):
    """M = I + beta^2 W W^T over the group's channels j0..j1 (W = X[k:, j0:j1]); returns trace(W W^T)."""
    dt = M.shape[0]
    trace = 0.0
    for c1 in range(dt):
        for c2 in range(c1 + 1):
            s = _group_dot(X, k + c1, k + c2, j0, j1, part)
            M[c1, c2] = b2 * s + (1.0 if c1 == c2 else 0.0)
            M[c2, c1] = M[c1, c2]
            if c1 == c2:
                trace += s
    return trace


@nb.njit(inline="always", cache=True)
def _spd_solve(M, rhs, z, L):
    """z = M^-1 rhs for a small symmetric positive definite M; returns det(M). L scratch."""
    dt = M.shape[0]
    if dt == 1:
        z[0] = rhs[0] / M[0, 0]
        return M[0, 0]
    if dt == 2:
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[0, 1]
        inv = 1.0 / det
        z[0] = (M[1, 1] * rhs[0] - M[0, 1] * rhs[1]) * inv
        z[1] = (M[0, 0] * rhs[1] - M[0, 1] * rhs[0]) * inv
        return det
    det = 1.0
    for r in range(dt):
        for c in range(r + 1):
            s = M[r, c]
            for t in range(c):
                s -= L[r, t] * L[c, t]
            if r == c:
                L[r, r] = np.sqrt(s)
                det *= s
            else:
                L[r, c] = s / L[c, c]
    for r in range(dt):
        s = rhs[r]
        for t in range(r):
            s -= L[r, t] * z[t]
        z[r] = s / L[r, r]
    for r in range(dt - 1, -1, -1):
        s = z[r]
        for t in range(r + 1, dt):
            s -= L[t, r] * z[t]
        z[r] = s / L[r, r]
    return det


@nb.njit(inline="always", cache=True)
def _face_flux(w, G, lo, hi, d, glo, ghi, inv_h, kind, group, beta, p, eps,
               X, Gf, Q, dots, R, V, tau, e, t, M, L, z, part, Wgs, y, out):
    """Row d of the flux through the face between lo and its +e_d neighbour hi, every channel, into out (C,)."""
    n, k = Gf.shape
    C = w.shape[1]
    for a in range(n):
        for l in range(k):
            Gf[a, l] = 0.5 * (G[lo, a, l] + G[hi, a, l])
        if a == d:
            for j in range(C):
                X[a, j] = (w[hi, j] - w[lo, j]) * inv_h[d]
        else:
            for j in range(C):
                X[a, j] = 0.5 * (glo[a, j] + ghi[a, j])
    b2 = beta * beta
    if kind == BELTRAMI_GRAM_SCHMIDT:
        for j0 in range(0, C, group):
            beltrami_flux_gram_schmidt(Gf, X[:, j0:j0 + group], beta, d, Wgs, y)
            for j in range(group):
                out[j0 + j] = y[j]
        return
    if kind == PHARMONIC or group == 1:
        g0 = _project(Gf, X, Q, dots)
        if kind != PHARMONIC:
            # gamma_j = 1 + beta^2 |J_j|^2, channel by channel (vectorised over channels)
            _channel_squares(X, n, C, 1.0, b2, out)
            for j in range(C):
                out[j] = X[d, j] * np.sqrt(g0 / out[j])
            return
        root = np.sqrt(g0)
        if p == 2.0:
            for j in range(C):
                out[j] = root * X[d, j]
            return
        expo = 0.5 * p - 1.0
        if group == 1:
            _channel_squares(X, n, C, eps * eps, 1.0, out)
            for j in range(C):
                out[j] = root * X[d, j] * out[j] ** expo
            return
        for j0 in range(0, C, group):
            norm2 = eps * eps
            for a in range(n):
                norm2 += _group_dot(X, a, a, j0, j0 + group, part)
            factor = norm2 ** expo
            for j in range(j0, j0 + group):
                out[j] = root * X[d, j] * factor
        return
    # Beltrami, groups of two or more channels: tangent coordinates, push-through.
    g0 = _householder(Gf, R, V, tau)
    _reflect(V, tau, X, out)
    _tangent_row(V, tau, d, t, e)
    for j0 in range(0, C, group):
        _tangent_metric(X, k, j0, j0 + group, b2, M, part)
        gamma = _spd_solve(M, t, z, L)
        scale = np.sqrt(g0 * gamma)
        for c in range(n - k):
            z[c] *= scale
        for j in range(j0, j0 + group):
            out[j] = z[0] * X[k, j]
        for c in range(1, n - k):
            for j in range(j0, j0 + group):
                out[j] += z[c] * X[k + c, j]


@nb.njit(inline="always", cache=True)
def _node_metric(Gi, grad, kind, group, beta, p, eps, X, Q, dots, R, V, tau, M, Mj, L, z, rhs, zero, part,
                 inv_sg, coef):
    """At a node with all its neighbours: 1 / the volume element (inv_sg) and the penalty
    coefficient (coef) of every channel (C,), from the node's central gradients grad (n, C)."""
    n, k = Gi.shape
    C = grad.shape[1]
    for a in range(n):
        for j in range(C):
            X[a, j] = grad[a, j]
    b2 = beta * beta
    if kind == PHARMONIC or group == 1:
        g0 = _project(Gi, X, Q, dots)
        if kind != PHARMONIC:
            _channel_squares(X, n, C, 0.0, 1.0, coef)
            for j in range(C):
                gamma = b2 * coef[j] + 1.0
                inv_sg[j] = 1.0 / np.sqrt(g0 * gamma)
                coef[j] = 1.0 / (gamma * np.sqrt(gamma))
            return
        inv = 1.0 / np.sqrt(g0)
        for j in range(C):
            inv_sg[j] = inv
        if p == 2.0:
            for j in range(C):
                coef[j] = 1.0
            return
        expo = 0.5 * p - 1.0
        if group == 1:
            _channel_squares(X, n, C, eps * eps, 1.0, coef)
            for j in range(C):
                coef[j] = coef[j] ** expo
            return
        for j0 in range(0, C, group):
            norm2 = eps * eps
            for a in range(n):
                norm2 += _group_dot(X, a, a, j0, j0 + group, part)
            factor = norm2 ** expo
            for j in range(j0, j0 + group):
                coef[j] = factor
        return
    g0 = _householder(Gi, R, V, tau)
    _reflect(V, tau, X, coef)
    dt = n - k
    for j0 in range(0, C, group):
        trace = _tangent_metric(X, k, j0, j0 + group, b2, M, part)
        gamma = _spd_solve(M, zero, z, L)
        root = np.sqrt(gamma)
        inv = 1.0 / np.sqrt(g0 * gamma)
        for j in range(j0, j0 + group):
            inv_sg[j] = inv
        if kind == BELTRAMI_JOINT:
            c_node = 1.0 / ((1.0 + b2 * trace) * root)
            for j in range(j0, j0 + group):
                coef[j] = c_node
            continue
        # [(I + beta^2 A)^-1]_jj = 1 / (1 + beta^2 W_j^T (I + beta^2 (K - W_j W_j^T))^-1 W_j)
        # (Sherman-Morrison): a sum of positive terms, no cancellation for large beta.
        for j in range(j0, j0 + group):
            for c1 in range(dt):
                rhs[c1] = X[k + c1, j]
                for c2 in range(dt):
                    Mj[c1, c2] = M[c1, c2] - b2 * X[k + c1, j] * X[k + c2, j]
            _spd_solve(Mj, rhs, z, L)
            q = 0.0
            for c in range(dt):
                q += rhs[c] * z[c]
            coef[j] = 1.0 / ((1.0 + b2 * q) * root)


@nb.njit(inline="always", cache=True)
def _block_size(n_pts, bytes_per_node):
    return max(1, min((n_pts + MIN_BLOCKS - 1) // MIN_BLOCKS, BLOCK_BYTES // max(1, bytes_per_node)))


N_VECTORS = 8  # channel-length scratch vectors of a block


@nb.njit(cache=True)
def block_size(floats, n, n_axes, C):
    """Nodes per block that fit a scratch row of ``floats`` (see :func:`scratch_shape`)."""
    return max(1, (floats - N_VECTORS * max(C, LANES) - n * C) // ((n + 2 * n_axes) * C))


def scratch_shape(n_pts, C, n, n_axes, threads):
    """Shape of the per-thread scratch of :func:`velocity`: one row per thread, reused by every
    evaluation (fresh buffers per call would page-fault on every evaluation).

    A block holds the gradients (n rows) and the fluxes through both faces of each axis of its
    nodes, within about BLOCK_BYTES, and at least MIN_BLOCKS blocks share the band.
    """
    size = max(1, min(-(-n_pts // MIN_BLOCKS), BLOCK_BYTES // (8 * C * (n + 2 * n_axes))))
    return threads, (size + 1) * n * C + size * 2 * n_axes * C + N_VECTORS * max(C, LANES)


@nb.njit(inline="always", cache=True)
def _carve(row, count, n, n_axes, C):
    """Views of a scratch row: gradients (count + 1, n, C), face fluxes (count, 2, n_axes, C), vectors."""
    g_end = (count + 1) * n * C
    f_end = g_end + count * 2 * n_axes * C
    width = max(C, LANES)
    return (row[:g_end].reshape((count + 1, n, C)), row[g_end:f_end].reshape((count, 2, n_axes, C)),
            row[f_end:f_end + N_VECTORS * width].reshape((N_VECTORS, width)))


@nb.njit(cache=True, fastmath={"contract"}, error_model="numpy", _nrt=False)
def _velocity_body(a0, a1, u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, out,
                   gbuf, fbuf, X, Gf, Q, dots, R, V, tau, e, t, M, Mj, L, z, rhs, zero, part, Wgs, y,
                   inv_sg, coef):
    # No reference counting here (_nrt=False, scratch allocated by the caller): the array
    # arguments of the inlined helpers otherwise cost atomic increments per face.
    C = w.shape[1]
    n_axes = inv_h.size
    count = a1 - a0  # gbuf row `count` holds a gradient recomputed for a node outside the block
    # 1. gradients of the block's nodes; 2. fbuf[l, 0, d]: the flux through the -e_d face of node
    #    a0 + l, fbuf[l, 1, d]: through its +e_d face where that neighbour lies outside the block
    #    (else it is the neighbour's -e_d face; on a periodic grid it may lie before the block)
    for i in range(a0, a1):
        _gradient(w, nbr, links, inv_2h, i, gbuf[i - a0])
    for i in range(a0, a1):
        l = i - a0
        f = np.int64(links[i])
        for d in range(n_axes):
            for side in range(2):
                e_bit = 2 * d + side
                other = np.int64(nbr[i, e_bit])
                inside = a0 <= other < a1
                if (f & (1 << (FACE + e_bit))) == 0 or (side == 1 and inside):
                    for j in range(C):
                        fbuf[l, side, d, j] = 0.0
                    continue
                r_other = other - a0
                if not inside:
                    _gradient(w, nbr, links, inv_2h, other, gbuf[count])
                    r_other = count
                lo, hi, r_lo, r_hi = (other, i, r_other, l) if side == 0 else (i, other, l, r_other)
                _face_flux(w, G, lo, hi, d, gbuf[r_lo], gbuf[r_hi], inv_h, kind, group, beta, p, eps,
                           X, Gf, Q, dots, R, V, tau, e, t, M, L, z, part, Wgs, y, fbuf[l, side, d])
    # 3. metric, divergence and penalty at the block's nodes
    for i in range(a0, a1):
        l = i - a0
        f = np.int64(links[i])
        if (f & FULL) != 0:
            _node_metric(G[i], gbuf[l], kind, group, beta, p, eps, X, Q, dots, R, V, tau, M, Mj, L, z,
                         rhs, zero, part, inv_sg, coef)
        else:
            for j in range(C):
                inv_sg[j] = 1.0
                coef[j] = 1.0
        if (f & INTERIOR) == 0:
            for j in range(C):
                out[i, j] = 0.0 - penalty * coef[j] * (u[i, j] - w[i, j])
            continue
        for j in range(C):
            X[0, j] = 0.0
        for d in range(n_axes):
            r, side = _plus_face(nbr, i, d, a0, a1, l)
            s_hi, s_lo = _face_signs(div_links, i, d)
            for j in range(C):
                X[0, j] += (s_hi * fbuf[r, side, d, j] - s_lo * fbuf[l, 0, d, j]) * inv_h[d]
        for j in range(C):
            out[i, j] = X[0, j] * inv_sg[j] - penalty * coef[j] * (u[i, j] - w[i, j])


@nb.njit(inline="always", cache=True)
def _face_signs(div_links, i, d):
    """(1.0 or 0.0 for the +e_d face, the same for the -e_d face): whether node i's divergence takes
    the face's flux. The compact links (:func:`.sheets.drop_contact_axes`) drop both faces of an axis
    at a contact of two banks; a face the band's links close carries no flux either way."""
    f = np.int64(div_links[i])
    return (1.0 if (f & (1 << (FACE + 2 * d + 1))) != 0 else 0.0,
            1.0 if (f & (1 << (FACE + 2 * d))) != 0 else 0.0)


@nb.njit(inline="always", cache=True)
def _plus_face(nbr, i, d, a0, a1, l):
    """(row, side) of the block's face buffer holding the flux through the +e_d face of node i = a0 + l."""
    hi = np.int64(nbr[i, 2 * d + 1])
    if a0 <= hi < a1:
        return hi - a0, 0
    return l, 1


@nb.njit(parallel=True, cache=True)
def velocity(u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, scratch, out):
    """out = div-form flow of w - penalty coef (u - w): the stabilised closest-point velocity.

    u, w : (N, C) state and its extension; nbr : (N, 2n) int32; links : (N,) uint32
    (:func:`cortexflow.kernels.sheets.neighbour_links`; the gradients and face fluxes); div_links :
    (N,) uint32, the faces each node's divergence takes (``links`` with the axes at contacts
    dropped, :func:`cortexflow.kernels.sheets.drop_contact_axes`); G : (N, n', k) level-set gradients
    (n' >= n stencil axes: a graph domain's height axis has no stencil); inv_h, inv_2h :
    (n,) 1/h and 1/(2h); kind, group, beta, p, eps: the flux (module docstring); scratch :
    (threads, floats) from :func:`scratch_shape`; out : (N, C).
    The divergence is taken on INTERIOR nodes (zero elsewhere), the penalty everywhere.
    """
    n_pts, C = w.shape
    n = G.shape[1]
    k = G.shape[2]
    n_axes = inv_h.size
    dt = n - k
    size = block_size(scratch.shape[1], n, n_axes, C)
    n_blocks = (n_pts + size - 1) // size
    for blk in nb.prange(n_blocks):
        a0 = blk * size
        a1 = min(n_pts, a0 + size)
        gbuf, fbuf, vectors = _carve(scratch[nb.get_thread_id()], a1 - a0, n, n_axes, C)
        _velocity_body(a0, a1, u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, out,
                       gbuf, fbuf, np.empty((n, C)), np.empty((n, k)), np.empty((n, k)), np.empty((k, C)),
                       np.empty((n, k)), np.empty((n, k)), np.empty(k), np.empty(n), np.empty(dt),
                       np.empty((dt, dt)), np.empty((dt, dt)), np.empty((dt, dt)), np.empty(dt), np.empty(dt),
                       np.zeros(dt), vectors[0, :LANES], np.empty((n + group, k + group)), np.empty(group),
                       vectors[1], vectors[2])


@nb.njit(cache=True, fastmath={"contract"}, error_model="numpy", _nrt=False)
def _energy_body(a0, a1, w, nbr, links, G, inv_2h, kind, group, beta, p, eps, out,
                 grad, X, Q, dots, R, V, tau, M, L, z, zero, part, s):
    C = w.shape[1]
    n = G.shape[1]
    k = G.shape[2]
    b2 = beta * beta
    for i in range(a0, a1):
        if (np.int64(links[i]) & FULL) == 0:
            out[i] = 0.0
            continue
        _gradient(w, nbr, links, inv_2h, i, grad)
        for a in range(n):
            for j in range(C):
                X[a, j] = grad[a, j]
        energy = 0.0
        if kind == PHARMONIC or group == 1:
            _project(G[i], X, Q, dots)
            for j0 in range(0, C, group):
                norm2 = 0.0
                for a in range(n):
                    norm2 += _group_dot(X, a, a, j0, j0 + group, part)
                if kind == PHARMONIC:
                    energy += ((norm2 + eps * eps) ** (0.5 * p) - eps ** p) / p
                else:
                    energy += (np.sqrt(b2 * norm2 + 1.0) - 1.0) / b2
        else:
            _householder(G[i], R, V, tau)
            _reflect(V, tau, X, s)
            for j0 in range(0, C, group):
                _tangent_metric(X, k, j0, j0 + group, b2, M, part)
                energy += (np.sqrt(_spd_solve(M, zero, z, L)) - 1.0) / b2
        out[i] = energy


@nb.njit(parallel=True, cache=True)
def energy_density(w, nbr, links, G, inv_2h, kind, group, beta, p, eps, out):
    """Energy per unit area at nodes (N,), from central gradients, summed over the channel groups.

    Beltrami kinds: (sqrt(gamma) - 1) / beta^2 (the graph's excess area, -> |Du|^2 / 2 as
    beta -> 0); PHARMONIC: ((|J|^2 + eps^2)^(p/2) - eps^p) / p, |J| over the group.
    """
    n_pts, C = w.shape
    n = G.shape[1]
    k = G.shape[2]
    dt = n - k
    size = _block_size(n_pts, 0)
    n_blocks = (n_pts + size - 1) // size
    for blk in nb.prange(n_blocks):
        _energy_body(blk * size, min(n_pts, (blk + 1) * size), w, nbr, links, G, inv_2h, kind, group, beta, p,
                     eps, out, np.zeros((n, C)), np.empty((n, C)), np.empty((n, k)), np.empty((k, C)),
                     np.empty((n, k)), np.empty((n, k)), np.empty(k), np.empty((dt, dt)), np.empty((dt, dt)),
                     np.empty(dt), np.zeros(dt), np.empty(LANES), np.empty(C))


@nb.njit(parallel=True, cache=True, fastmath={"contract"})
def heat_velocity(u, w, nbr, links, inv_h2, penalty, out):
    """(2n+1)-point Laplacian of w on FULL nodes, minus penalty (u - w) everywhere.

    The heat flow's whole stabilised velocity in one pass; a neighbour on another sheet
    counts as the node itself (no flux crosses).
    """
    n_pts, C = w.shape
    n = inv_h2.size
    size = _block_size(n_pts, 0)
    n_blocks = (n_pts + size - 1) // size
    for blk in nb.prange(n_blocks):
        for i in range(blk * size, min(n_pts, (blk + 1) * size)):
            for j in range(C):
                out[i, j] = -penalty * (u[i, j] - w[i, j])
            f = np.int64(links[i])
            if (f & FULL) == 0:
                continue
            for d in range(n):
                lo = nbr[i, 2 * d] if (f & (1 << (2 * d))) != 0 else i
                hi = nbr[i, 2 * d + 1] if (f & (1 << (2 * d + 1))) != 0 else i
                for j in range(C):
                    out[i, j] += (w[lo, j] + w[hi, j] - 2.0 * w[i, j]) * inv_h2[d]


@nb.njit(parallel=True, cache=True, fastmath={"contract"})
def tangent_flux_batch(G, X, beta, out):
    """Full (n, g) Beltrami fluxes sqrt(g0 gamma) J (I + beta^2 J^T J)^-1 of one group at a batch of
    points, in the tangent form the velocity kernels use (tests and diagnostics): G (P, n, k), X (P, n, g)."""
    n_pts, n, k = G.shape
    g = X.shape[2]
    dt = n - k
    for q in nb.prange(n_pts):
        Xq = np.empty((n, g))
        R = np.empty((n, k))
        V = np.empty((n, k))
        tau = np.empty(k)
        e = np.empty(n)
        t = np.empty(dt)
        M = np.empty((dt, dt))
        L = np.empty((dt, dt))
        z = np.empty(dt)
        s = np.empty(g)
        part = np.empty(LANES)
        for a in range(n):
            for j in range(g):
                Xq[a, j] = X[q, a, j]
        g0 = _householder(G[q], R, V, tau)
        _reflect(V, tau, Xq, s)
        _tangent_metric(Xq, k, 0, g, beta * beta, M, part)
        for d in range(n):
            _tangent_row(V, tau, d, t, e)
            gamma = _spd_solve(M, t, z, L)
            scale = np.sqrt(g0 * gamma)
            for j in range(g):
                acc = 0.0
                for c in range(dt):
                    acc += z[c] * Xq[k + c, j]
                out[q, d, j] = scale * acc
