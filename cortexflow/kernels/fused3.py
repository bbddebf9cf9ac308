""":mod:`.fused` for the common case: three axes, one level set (surfaces in R^3, graph domains).

The same velocity and energy, with the spatial components written out so that every step
is one loop over the channels: one scalar pass for a single channel, a vectorised loop for
many. Kinds and groups as in :mod:`.fused`; the Gram-Schmidt form is only there.
"""
import numba as nb
import numpy as np

from .fused import BELTRAMI_JOINT, LANES, PHARMONIC, _block_size, _carve, _gradient, block_size
from .sheets import FACE, FULL, INTERIOR


@nb.njit(inline="always", cache=True)
def _lane_sum(x, j0, j1, part):
    """sum of x[j0:j1]: LANES interleaved partial sums, then the rest in order (a fixed order)."""
    n_full = (j1 - j0) // LANES
    total = 0.0
    if n_full > 0:
        for lane in range(LANES):
            part[lane] = 0.0
        for blk in range(n_full):
            base = j0 + blk * LANES
            for lane in range(LANES):
                part[lane] += x[base + lane]
        for lane in range(LANES):
            total += part[lane]
    for j in range(j0 + n_full * LANES, j1):
        total += x[j]
    return total


@nb.njit(inline="always", cache=True)
def _tangent_basis(g0, g1, g2):
    """An orthogonal tangent basis without square roots: b1 = e_a x g (a: the smallest |g_a|), b2 = g x b1.

    Its Gram matrix is diag(|b1|^2, |g|^2 |b1|^2); with W = B^T x the flux and metric of
    :mod:`.fused` become B (Gram + beta^2 W W^T)^-1 W and det(Gram + beta^2 W W^T) / det(Gram).
    """
    if abs(g0) <= abs(g1) and abs(g0) <= abs(g2):
        b10, b11, b12 = 0.0, -g2, g1
    elif abs(g1) <= abs(g2):
        b10, b11, b12 = g2, 0.0, -g0
    else:
        b10, b11, b12 = -g1, g0, 0.0
    return (b10, b11, b12, g1 * b12 - g2 * b11, g2 * b10 - g0 * b12, g0 * b11 - g1 * b10,
            b10 * b10 + b11 * b11 + b12 * b12)


@nb.njit(inline="always", cache=True)
def _tangent_sums(W0, W1, j0, j1, s00, s01, s11, part):
    """K = W W^T over the channels j0..j1 of the tangent coordinates (s00, s01, s11 hold the products)."""
    for j in range(j0, j1):
        s00[j] = W0[j] * W0[j]
        s01[j] = W0[j] * W1[j]
        s11[j] = W1[j] * W1[j]
    return _lane_sum(s00, j0, j1, part), _lane_sum(s01, j0, j1, part), _lane_sum(s11, j0, j1, part)


@nb.njit(inline="always", cache=True)
def _face3(w, G, lo, hi, d, grads, r_lo, r_hi, inv_hd, kind, group, b2, p, eps, A0, A1, S0, S1, S2, part,
           fluxes, l, side):
    """Row d of the flux through the face lo -> hi = lo + e_d, every channel, into fluxes[l, side, d].

    The nodes' gradients are rows r_lo, r_hi of grads: one buffer, so that the compiler sees
    affine addresses in the channel loops (and vectorises them).
    """
    C = w.shape[1]
    glo = grads[r_lo]
    ghi = grads[r_hi]
    out = fluxes[l, side, d]
    g0 = 0.5 * (G[lo, 0, 0] + G[hi, 0, 0])
    g1 = 0.5 * (G[lo, 1, 0] + G[hi, 1, 0])
    g2 = 0.5 * (G[lo, 2, 0] + G[hi, 2, 0])
    g0f = g0 * g0 + g1 * g1 + g2 * g2
    if kind != PHARMONIC and group == 1:
        # sqrt(g0 gamma) J_d / (1 + beta^2 |J|^2) with J = P x, written with g0 |J|^2 = |g ^ x|^2
        # (no cancellation) and g0 J = g0 x - (g . x) g: one square root and one division.
        for j in range(C):
            diff = (w[hi, j] - w[lo, j]) * inv_hd
            x0 = diff if d == 0 else 0.5 * (glo[0, j] + ghi[0, j])
            x1 = diff if d == 1 else 0.5 * (glo[1, j] + ghi[1, j])
            x2 = diff if d == 2 else 0.5 * (glo[2, j] + ghi[2, j])
            w01 = g0 * x1 - g1 * x0
            w02 = g0 * x2 - g2 * x0
            w12 = g1 * x2 - g2 * x1
            t = g0 * x0 + g1 * x1 + g2 * x2
            xd = x0 if d == 0 else (x1 if d == 1 else x2)
            gd = g0 if d == 0 else (g1 if d == 1 else g2)
            out[j] = (g0f * xd - gd * t) / np.sqrt(g0f + b2 * (w01 * w01 + w02 * w02 + w12 * w12))
        return
    if kind == PHARMONIC:
        inv = 1.0 / g0f
        root = np.sqrt(g0f)
        expo = 0.5 * p - 1.0
        for j in range(C):
            diff = (w[hi, j] - w[lo, j]) * inv_hd
            x0 = diff if d == 0 else 0.5 * (glo[0, j] + ghi[0, j])
            x1 = diff if d == 1 else 0.5 * (glo[1, j] + ghi[1, j])
            x2 = diff if d == 2 else 0.5 * (glo[2, j] + ghi[2, j])
            t = (g0 * x0 + g1 * x1 + g2 * x2) * inv
            x0 -= t * g0
            x1 -= t * g1
            x2 -= t * g2
            xd = x0 if d == 0 else (x1 if d == 1 else x2)
            if p == 2.0:
                out[j] = root * xd
            elif group == 1:
                out[j] = root * xd * (eps * eps + x0 * x0 + x1 * x1 + x2 * x2) ** expo
            else:
                A0[j] = xd
                S0[j] = x0 * x0 + x1 * x1 + x2 * x2
        if p != 2.0 and group != 1:
            for j0 in range(0, C, group):
                factor = (eps * eps + _lane_sum(S0, j0, j0 + group, part)) ** expo
                for j in range(j0, j0 + group):
                    out[j] = root * A0[j] * factor
        return
    # Beltrami, groups of two or more: tangent coordinates W = B^T x in the basis of _tangent_basis.
    b10, b11, b12, b20, b21, b22, p1 = _tangent_basis(g0, g1, g2)
    p2 = g0f * p1
    bd1 = b10 if d == 0 else (b11 if d == 1 else b12)
    bd2 = b20 if d == 0 else (b21 if d == 1 else b22)
    if group >= LANES:
        for j in range(C):
            diff = (w[hi, j] - w[lo, j]) * inv_hd
            x0 = diff if d == 0 else 0.5 * (glo[0, j] + ghi[0, j])
            x1 = diff if d == 1 else 0.5 * (glo[1, j] + ghi[1, j])
            x2 = diff if d == 2 else 0.5 * (glo[2, j] + ghi[2, j])
            A0[j] = b10 * x0 + b11 * x1 + b12 * x2
            A1[j] = b20 * x0 + b21 * x1 + b22 * x2
    for j0 in range(0, C, group):
        if group >= LANES:
            k00, k01, k11 = _tangent_sums(A0, A1, j0, j0 + group, S0, S1, S2, part)
        else:  # a few channels: the coordinates and their sums in one pass, summed in order
            k00 = k01 = k11 = 0.0
            for j in range(j0, j0 + group):
                diff = (w[hi, j] - w[lo, j]) * inv_hd
                x0 = diff if d == 0 else 0.5 * (glo[0, j] + ghi[0, j])
                x1 = diff if d == 1 else 0.5 * (glo[1, j] + ghi[1, j])
                x2 = diff if d == 2 else 0.5 * (glo[2, j] + ghi[2, j])
                c0 = b10 * x0 + b11 * x1 + b12 * x2
                c1 = b20 * x0 + b21 * x1 + b22 * x2
                A0[j] = c0
                A1[j] = c1
                k00 += c0 * c0
                k01 += c0 * c1
                k11 += c1 * c1
        m00 = p1 + b2 * k00
        m01 = b2 * k01
        m11 = p2 + b2 * k11
        # sqrt(g0 gamma) b_d^T M^-1 W with gamma = det M / (p1 p2): one root, one division
        scale = np.sqrt(g0f / (p1 * p2 * (m00 * m11 - m01 * m01)))
        z0 = (m11 * bd1 - m01 * bd2) * scale
        z1 = (m00 * bd2 - m01 * bd1) * scale
        for j in range(j0, j0 + group):
            out[j] = z0 * A0[j] + z1 * A1[j]


@nb.njit(inline="always", cache=True)
def _node3(G, i, grad, kind, group, b2, p, eps, want_energy, A0, A1, S0, S1, S2, part, inv_sg, coef):
    """1 / volume element (inv_sg) and penalty coefficient (coef) of every channel at a node
    with all its neighbours; returns the energy density there if want_energy (else 0)."""
    C = grad.shape[1]
    g0 = G[i, 0, 0]
    g1 = G[i, 1, 0]
    g2 = G[i, 2, 0]
    norm2 = g0 * g0 + g1 * g1 + g2 * g2
    energy = 0.0
    if kind != PHARMONIC and group == 1:
        # g0 gamma = g0 + beta^2 |g ^ x|^2 (as in the face flux)
        root0 = np.sqrt(norm2)
        for j in range(C):
            x0 = grad[0, j]
            x1 = grad[1, j]
            x2 = grad[2, j]
            w01 = g0 * x1 - g1 * x0
            w02 = g0 * x2 - g2 * x0
            w12 = g1 * x2 - g2 * x1
            sg = np.sqrt(norm2 + b2 * (w01 * w01 + w02 * w02 + w12 * w12))
            inv_sg[j] = 1.0 / sg
            r = root0 * inv_sg[j]
            coef[j] = r * r * r
            S0[j] = sg
        if want_energy:
            for j in range(C):
                energy += (S0[j] / root0 - 1.0) / b2
        return energy
    if kind == PHARMONIC:
        inv = 1.0 / norm2
        isg0 = 1.0 / np.sqrt(norm2)
        expo = 0.5 * p - 1.0
        for j in range(C):
            x0 = grad[0, j]
            x1 = grad[1, j]
            x2 = grad[2, j]
            t = (g0 * x0 + g1 * x1 + g2 * x2) * inv
            x0 -= t * g0
            x1 -= t * g1
            x2 -= t * g2
            a = x0 * x0 + x1 * x1 + x2 * x2
            inv_sg[j] = isg0
            S0[j] = a
            coef[j] = 1.0 if p == 2.0 else ((eps * eps + a) ** expo if group == 1 else 0.0)
        for j0 in range(0, C, group):
            a = _lane_sum(S0, j0, j0 + group, part)
            if p != 2.0 and group != 1:
                factor = (eps * eps + a) ** expo
                for j in range(j0, j0 + group):
                    coef[j] = factor
            if want_energy:
                energy += ((a + eps * eps) ** (0.5 * p) - eps ** p) / p
        return energy
    b10, b11, b12, b20, b21, b22, p1 = _tangent_basis(g0, g1, g2)
    p2 = norm2 * p1
    for j in range(C):
        x0 = grad[0, j]
        x1 = grad[1, j]
        x2 = grad[2, j]
        A0[j] = b10 * x0 + b11 * x1 + b12 * x2
        A1[j] = b20 * x0 + b21 * x1 + b22 * x2
    for j0 in range(0, C, group):
        if group >= LANES:
            k00, k01, k11 = _tangent_sums(A0, A1, j0, j0 + group, S0, S1, S2, part)
        else:
            k00 = k01 = k11 = 0.0
            for j in range(j0, j0 + group):
                k00 += A0[j] * A0[j]
                k01 += A0[j] * A1[j]
                k11 += A1[j] * A1[j]
        m00 = p1 + b2 * k00
        m01 = b2 * k01
        m11 = p2 + b2 * k11
        gamma = (m00 * m11 - m01 * m01) / (p1 * p2)
        root = np.sqrt(gamma)
        isg = 1.0 / np.sqrt(norm2 * gamma)
        if want_energy:
            energy += (root - 1.0) / b2
        if kind == BELTRAMI_JOINT:
            # |J|_F^2 = trace(Gram^-1 W W^T)
            c_node = 1.0 / ((1.0 + b2 * (k00 / p1 + k11 / p2)) * root)
            for j in range(j0, j0 + group):
                inv_sg[j] = isg
                coef[j] = c_node
            continue
        # [(I + beta^2 A)^-1]_jj = 1 / (1 + beta^2 W_j^T (M - beta^2 W_j W_j^T)^-1 W_j) (Sherman-Morrison)
        for j in range(j0, j0 + group):
            a00 = m00 - b2 * A0[j] * A0[j]
            a01 = m01 - b2 * A0[j] * A1[j]
            a11 = m11 - b2 * A1[j] * A1[j]
            q = (a11 * A0[j] * A0[j] - 2.0 * a01 * A0[j] * A1[j] + a00 * A1[j] * A1[j]) / (a00 * a11 - a01 * a01)
            inv_sg[j] = isg
            coef[j] = 1.0 / ((1.0 + b2 * q) * root)
    return energy


@nb.njit(cache=True, fastmath={"contract"}, error_model="numpy", _nrt=False)
def _velocity_body(a0, a1, u, w, nbr, links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, out,
                   gbuf, fbuf, A0, A1, S0, S1, S2, part, inv_sg, coef):
    # No reference counting here (_nrt=False, scratch allocated by the caller): the array
    # arguments of the inlined helpers otherwise cost atomic increments per face.
    C = w.shape[1]
    n_axes = inv_h.size
    b2 = beta * beta
    count = a1 - a0  # gbuf row `count` holds a gradient recomputed for a node outside the block
    for i in range(a0, a1):
        _gradient(w, nbr, links, inv_2h, i, gbuf[i - a0])
    # fbuf[l, 0, d]: flux through the -e_d face of node a0 + l; fbuf[l, 1, d]: through its +e_d
    # face where that neighbour lies outside the block (else it is the neighbour's -e_d face).
    for i in range(a0, a1):
        l = i - a0
        f = np.int64(links[i])
        for d in range(n_axes):
            for side in range(2):
                e_bit = 2 * d + side
                other = np.int64(nbr[i, e_bit])
                inside = a0 <= other < a1
                if side == 1 and inside:
                    continue  # that face is the -e_d face of another node of the block
                if (f & (1 << (FACE + e_bit))) == 0:
                    for j in range(C):
                        fbuf[l, side, d, j] = 0.0
                    continue
                r_other = other - a0
                if not inside:
                    _gradient(w, nbr, links, inv_2h, other, gbuf[count])
                    r_other = count
                lo, hi, r_lo, r_hi = (other, i, r_other, l) if side == 0 else (i, other, l, r_other)
                _face3(w, G, lo, hi, d, gbuf, r_lo, r_hi, inv_h[d], kind, group, b2, p, eps, A0, A1, S0, S1, S2,
                       part, fbuf, l, side)
    for i in range(a0, a1):
        l = i - a0
        f = np.int64(links[i])
        if (f & FULL) != 0:
            _node3(G, i, gbuf[l], kind, group, b2, p, eps, False, A0, A1, S0, S1, S2, part, inv_sg, coef)
        else:
            for j in range(C):
                inv_sg[j] = 1.0
                coef[j] = 1.0
        if (f & INTERIOR) == 0:
            for j in range(C):
                out[i, j] = 0.0 - penalty * coef[j] * (u[i, j] - w[i, j])
            continue
        # the +e_d face: the neighbour's -e_d face if it is in the block, else this node's own
        r0, s0 = _plus_face(nbr, i, 0, a0, a1, l)
        r1, s1 = _plus_face(nbr, i, 1, a0, a1, l)
        if n_axes == 3:
            r2, s2 = _plus_face(nbr, i, 2, a0, a1, l)
            for j in range(C):
                acc = 0.0
                acc += (fbuf[r0, s0, 0, j] - fbuf[l, 0, 0, j]) * inv_h[0]
                acc += (fbuf[r1, s1, 1, j] - fbuf[l, 0, 1, j]) * inv_h[1]
                acc += (fbuf[r2, s2, 2, j] - fbuf[l, 0, 2, j]) * inv_h[2]
                out[i, j] = acc * inv_sg[j] - penalty * coef[j] * (u[i, j] - w[i, j])
        else:
            for j in range(C):
                acc = 0.0
                acc += (fbuf[r0, s0, 0, j] - fbuf[l, 0, 0, j]) * inv_h[0]
                acc += (fbuf[r1, s1, 1, j] - fbuf[l, 0, 1, j]) * inv_h[1]
                out[i, j] = acc * inv_sg[j] - penalty * coef[j] * (u[i, j] - w[i, j])


@nb.njit(inline="always", cache=True)
def _plus_face(nbr, i, d, a0, a1, l):
    """(row, side) of fbuf holding the flux through the +e_d face of node i = a0 + l."""
    hi = np.int64(nbr[i, 2 * d + 1])
    if a0 <= hi < a1:
        return hi - a0, 0
    return l, 1


@nb.njit(parallel=True, cache=True)
def velocity(u, w, nbr, links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, scratch, out):
    """:func:`cortexflow.kernels.fused.velocity` for G (N, 3, 1) and two or three stencil axes."""
    n_pts, C = w.shape
    n_axes = inv_h.size
    size = block_size(scratch.shape[1], 3, n_axes, C)
    n_blocks = (n_pts + size - 1) // size
    for blk in nb.prange(n_blocks):
        a0 = blk * size
        a1 = min(n_pts, a0 + size)
        gbuf, fbuf, vectors = _carve(scratch[nb.get_thread_id()], a1 - a0, 3, n_axes, C)
        _velocity_body(a0, a1, u, w, nbr, links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, out,
                       gbuf, fbuf, vectors[0], vectors[1], vectors[2], vectors[3], vectors[4], vectors[5, :LANES],
                       vectors[6], vectors[7])


@nb.njit(cache=True, fastmath={"contract"}, error_model="numpy", _nrt=False)
def _energy_body(a0, a1, w, nbr, links, G, inv_2h, kind, group, beta, p, eps, out,
                 grad, A0, A1, S0, S1, S2, part, inv_sg, coef):
    b2 = beta * beta
    for i in range(a0, a1):
        if (np.int64(links[i]) & FULL) == 0:
            out[i] = 0.0
            continue
        _gradient(w, nbr, links, inv_2h, i, grad)
        out[i] = _node3(G, i, grad, kind, group, b2, p, eps, True, A0, A1, S0, S1, S2, part, inv_sg, coef)


@nb.njit(parallel=True, cache=True)
def energy_density(w, nbr, links, G, inv_2h, kind, group, beta, p, eps, out):
    """:func:`cortexflow.kernels.fused.energy_density` for G (N, 3, 1)."""
    n_pts, C = w.shape
    size = _block_size(n_pts, 0)
    n_blocks = (n_pts + size - 1) // size
    for blk in nb.prange(n_blocks):
        _energy_body(blk * size, min(n_pts, (blk + 1) * size), w, nbr, links, G, inv_2h, kind, group, beta, p,
                     eps, out, np.zeros((3, C)), np.empty(C), np.empty(C), np.empty(C), np.empty(C), np.empty(C),
                     np.empty(LANES), np.empty(C), np.empty(C))
