""":mod:`.fused` for the common case: three axes, one level set (surfaces in R^3, graph domains).

The same velocity and energy, with the spatial components written out so that every step
is one loop over the channels: a vectorised loop for many channels. A single channel runs in
three passes over the whole band instead of blocks (:func:`velocity`). Kinds and groups as in
:mod:`.fused`; the Gram-Schmidt form is only there.
"""
import numba as nb
import numpy as np

from . import fused
from ._parallel import chunk_bounds
from .fused import (BELTRAMI_JOINT, LANES, PHARMONIC, _block_size, _carve, _face_signs, _gradient, _gradient_c,
                    _plus_face, block_size)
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


FACES = 64  # faces per chunk of the Beltrami fluxes: the loops over a chunk's faces vectorise

# Rows of a chunk's per-face quantities (fq): the tangent basis b1, b2 of _tangent_basis (at the
# face's level-set gradient g), |b1|^2, |g|^2 and row d of the basis.
_B10, _P1, _G0F, _BD1, _BD2, N_FACE_ROWS = 0, 6, 7, 8, 9, 10


@nb.njit(inline="always", cache=True)
def _face_gradient(G, lo, hi):
    """The level set's gradient at the face lo -> hi: the mean of the two nodes'."""
    lo, hi = np.uint64(lo), np.uint64(hi)  # unsigned: no wrap-around test at the reads
    return (0.5 * (G[lo, 0, 0] + G[hi, 0, 0]), 0.5 * (G[lo, 1, 0] + G[hi, 1, 0]),
            0.5 * (G[lo, 2, 0] + G[hi, 2, 0]))


@nb.njit(inline="always", cache=True)
def _face_x(w, glo, ghi, lo, hi, d, j, inv_hd):
    """Channel j's gradient at the face lo -> hi = lo + e_d: the difference along e_d, across it
    the mean of the nodes' central gradients (glo, ghi)."""
    diff = (w[np.uint64(hi), j] - w[np.uint64(lo), j]) * inv_hd
    x0 = diff if d == 0 else 0.5 * (glo[0, j] + ghi[0, j])
    x1 = diff if d == 1 else 0.5 * (glo[1, j] + ghi[1, j])
    x2 = diff if d == 2 else 0.5 * (glo[2, j] + ghi[2, j])
    return x0, x1, x2


@nb.njit(inline="always", cache=True)
def _frame_flux(g0, g1, g2, x0, x1, x2, d, b2):
    """Row d of the flux of one channel, its own metric: sqrt(g0 gamma) J_d / (1 + beta^2 |J|^2) with
    J = P x, written with g0 |J|^2 = |g ^ x|^2 (no cancellation) and g0 J = g0 x - (g . x) g:
    one square root and one division."""
    g0f = g0 * g0 + g1 * g1 + g2 * g2
    w01 = g0 * x1 - g1 * x0
    w02 = g0 * x2 - g2 * x0
    w12 = g1 * x2 - g2 * x1
    t = g0 * x0 + g1 * x1 + g2 * x2
    xd = x0 if d == 0 else (x1 if d == 1 else x2)
    gd = g0 if d == 0 else (g1 if d == 1 else g2)
    return (g0f * xd - gd * t) / np.sqrt(g0f + b2 * (w01 * w01 + w02 * w02 + w12 * w12))


@nb.njit(inline="always", cache=True)
def _tangent_solve(p1, g0f, k00, k01, k11, b2):
    """M = Gram + beta^2 K (Gram = diag(p1, g0f p1)) and sqrt(g0 gamma) / det M with
    gamma = det M / det Gram: one root, one division."""
    m00 = p1 + b2 * k00
    m01 = b2 * k01
    m11 = g0f * p1 + b2 * k11
    return m00, m01, m11, np.sqrt(g0f / (p1 * (g0f * p1) * (m00 * m11 - m01 * m01)))


@nb.njit(inline="always", cache=True)
def _tangent_z(m00, m01, m11, scale, bd1, bd2):
    """z = sqrt(g0 gamma) M^-1 b_d (b_d: row d of the basis); the flux of a channel is z . W_j."""
    return (m11 * bd1 - m01 * bd2) * scale, (m00 * bd2 - m01 * bd1) * scale


@nb.njit(inline="always", cache=True)
def _node_gamma(p1, norm2, k00, k01, k11, b2):
    """M = Gram + beta^2 K at a node and gamma = det M / det Gram."""
    m00 = p1 + b2 * k00
    m01 = b2 * k01
    m11 = norm2 * p1 + b2 * k11
    return m00, m01, m11, (m00 * m11 - m01 * m01) / (p1 * (norm2 * p1))


@nb.njit(inline="always", cache=True)
def _joint_coef(p1, norm2, k00, k11, b2, root):
    """BELTRAMI_JOINT's penalty coefficient 1 / ((1 + beta^2 |J|_F^2) sqrt(gamma)), |J|_F^2 = trace(Gram^-1 K)."""
    return 1.0 / ((1.0 + b2 * (k00 / p1 + k11 / (norm2 * p1))) * root)


@nb.njit(inline="always", cache=True)
def _channel_coef(m00, m01, m11, c0, c1, b2, root):
    """BELTRAMI's penalty coefficient of the channel with tangent coordinates (c0, c1):
    [(I + beta^2 A)^-1]_jj / sqrt(gamma) with [(I + beta^2 A)^-1]_jj = 1 / (1 + beta^2 W_j^T
    (M - beta^2 W_j W_j^T)^-1 W_j) (Sherman-Morrison: a sum of positive terms)."""
    a00 = m00 - b2 * c0 * c0
    a01 = m01 - b2 * c0 * c1
    a11 = m11 - b2 * c1 * c1
    q = (a11 * c0 * c0 - 2.0 * a01 * c0 * c1 + a00 * c1 * c1) / (a00 * a11 - a01 * a01)
    return 1.0 / ((1.0 + b2 * q) * root)


@nb.njit(inline="always", cache=True)
def _chunk_basis(g0, g1, g2, fq, f):
    """Column f of fq: the tangent basis at the level-set gradient g, |b1|^2 and |g|^2."""
    b = _tangent_basis(g0, g1, g2)
    for r in range(6):
        fq[_B10 + r, f] = b[r]
    fq[_P1, f] = b[6]
    fq[_G0F, f] = g0 * g0 + g1 * g1 + g2 * g2
    return b


@nb.njit(inline="always", cache=True)
def _chunk_coordinates(C, n_f, fq, fx, fw):
    """Tangent coordinates fw[c, j, f] = b_c . x_j of every channel at the chunk's columns."""
    for c in range(2):
        for j in range(C):
            for f in range(n_f):
                fw[c, j, f] = (fq[_B10 + 3 * c, f] * fx[0, j, f] + fq[_B10 + 3 * c + 1, f] * fx[1, j, f]
                               + fq[_B10 + 3 * c + 2, f] * fx[2, j, f])


@nb.njit(inline="always", cache=True)
def _chunk_sums(n_f, j0, group, fw, fk):
    """fk[0..2] = K = W W^T over the group's channels j0.., in order, column by column."""
    for r, (c1, c2) in enumerate(((0, 0), (0, 1), (1, 1))):
        for f in range(n_f):
            fk[r, f] = 0.0
        for j in range(j0, j0 + group):
            for f in range(n_f):
                fk[r, f] += fw[c1, j, f] * fw[c2, j, f]


@nb.njit(inline="always", cache=True)
def _gather_face(C, w, G, lo, hi, d, grads, r_lo, r_hi, inv_hd, l, side, fq, fx, fdst, f):
    """Column f of a chunk: the face lo -> hi = lo + e_d's geometry fq[:, f], every channel's face
    gradient fx[:, :, f] (the difference along e_d, the mean of the nodes' central gradients
    across), and where its flux goes (fbuf[l, side, d])."""
    glo = grads[r_lo]
    ghi = grads[r_hi]
    for a in range(3):
        if a == d:
            for j in range(C):
                fx[a, j, f] = (w[np.uint64(hi), j] - w[np.uint64(lo), j]) * inv_hd
        else:
            for j in range(C):
                fx[a, j, f] = 0.5 * (glo[a, j] + ghi[a, j])
    fdst[0, f] = l
    fdst[1, f] = side
    fdst[2, f] = d
    g0, g1, g2 = _face_gradient(G, lo, hi)
    b = _chunk_basis(g0, g1, g2, fq, f)
    fq[_BD1, f] = b[d]
    fq[_BD2, f] = b[3 + d]


@nb.njit(inline="always", cache=True)
def _beltrami_faces(C, n_f, group, b2, fq, fx, fdst, fw, fk, fout):
    """Row d (fdst[2]) of the Beltrami flux through each of the chunk's first n_f faces, every
    channel, into fout (C, FACES).

    Every loop runs over the faces and writes one row: the compiler vectorises it (each written
    row costs run-time overlap checks against the rows read). The sums over a group's channels
    run in order, face by face.
    """
    # tangent coordinates W = B^T x, K = W W^T over the group, M = Gram + beta^2 K, and
    # sqrt(g0 gamma) b_d^T M^-1 W with gamma = det M / (p1 p2)
    _chunk_coordinates(C, n_f, fq, fx, fw)
    for j0 in range(0, C, group):
        _chunk_sums(n_f, j0, group, fw, fk)
        # three loops of one written row each (one root and one division per face)
        for f in range(n_f):
            fk[3, f] = _tangent_solve(fq[_P1, f], fq[_G0F, f], fk[0, f], fk[1, f], fk[2, f], b2)[3]
        for f in range(n_f):
            m00, m01, m11, _ = _tangent_solve(fq[_P1, f], fq[_G0F, f], fk[0, f], fk[1, f], fk[2, f], b2)
            fk[4, f] = _tangent_z(m00, m01, m11, fk[3, f], fq[_BD1, f], fq[_BD2, f])[0]
        for f in range(n_f):
            m00, m01, m11, _ = _tangent_solve(fq[_P1, f], fq[_G0F, f], fk[0, f], fk[1, f], fk[2, f], b2)
            fk[5, f] = _tangent_z(m00, m01, m11, fk[3, f], fq[_BD1, f], fq[_BD2, f])[1]
        for j in range(j0, j0 + group):
            for f in range(n_f):
                fout[j, f] = fk[4, f] * fw[0, j, f] + fk[5, f] * fw[1, j, f]


@nb.njit(inline="always", cache=True)
def _node_chunk(C, G, grads, l0, n_f, i0, kind, group, b2, fq, fx, fw, fk, fsg, fcoef):
    """1 / volume element (fsg) and penalty coefficient (fcoef) (C, FACES) of every channel at the
    nodes i0 .. i0 + n_f (gradients: rows l0.. of grads), Beltrami groups of a few channels, in
    loops over the nodes as for the faces. Meaningless at nodes without all their neighbours."""
    for n in range(n_f):
        i = i0 + n
        _chunk_basis(G[i, 0, 0], G[i, 1, 0], G[i, 2, 0], fq, n)
        for a in range(3):
            for j in range(C):
                fx[a, j, n] = grads[l0 + n, a, j]
    _chunk_coordinates(C, n_f, fq, fx, fw)
    for j0 in range(0, C, group):
        _chunk_sums(n_f, j0, group, fw, fk)
        for n in range(n_f):
            fk[3, n] = _node_gamma(fq[_P1, n], fq[_G0F, n], fk[0, n], fk[1, n], fk[2, n], b2)[3]
        for n in range(n_f):
            fk[4, n] = np.sqrt(fk[3, n])
        for j in range(j0, j0 + group):
            for n in range(n_f):
                fsg[j, n] = 1.0 / np.sqrt(fq[_G0F, n] * fk[3, n])
        if kind == BELTRAMI_JOINT:
            for j in range(j0, j0 + group):
                for n in range(n_f):
                    fcoef[j, n] = _joint_coef(fq[_P1, n], fq[_G0F, n], fk[0, n], fk[2, n], b2, fk[4, n])
            continue
        for j in range(j0, j0 + group):
            for n in range(n_f):
                m00, m01, m11, _ = _node_gamma(fq[_P1, n], fq[_G0F, n], fk[0, n], fk[1, n], fk[2, n], b2)
                fcoef[j, n] = _channel_coef(m00, m01, m11, fw[0, j, n], fw[1, j, n], b2, fk[4, n])


@nb.njit(inline="always", cache=True)
def _flush_faces(C, n_f, group, b2, fq, fx, fdst, fw, fk, fout, fbuf):
    """The chunk's Beltrami fluxes into their places in the block's face buffer."""
    _beltrami_faces(C, n_f, group, b2, fq, fx, fdst, fw, fk, fout)
    for f in range(n_f):
        l = fdst[0, f]
        side = fdst[1, f]
        d = fdst[2, f]
        for j in range(C):
            fbuf[l, side, d, j] = fout[j, f]


@nb.njit(inline="always", cache=True)
def _over_channels(group):
    """Vectorise the Beltrami fluxes over the channels (groups of one: a loop over all channels; groups
    of LANES and more) rather than over a chunk of faces (groups of a few channels)."""
    return group == 1 or group >= LANES


@nb.njit(inline="always", cache=True)
def _beltrami_face(C, w, G, lo, hi, d, grads, r_lo, r_hi, inv_hd, group, b2, A0, A1, S0, S1, S2, part, fluxes, l,
                   side):
    """Row d of the Beltrami flux through the face lo -> hi = lo + e_d for many channels (groups of
    one, or of LANES and more: see _over_channels), into fluxes[l, side, d].

    The nodes' gradients are rows r_lo, r_hi of grads: one buffer, so that the compiler sees
    affine addresses in the channel loops (and vectorises them).
    """
    glo = grads[r_lo]
    ghi = grads[r_hi]
    out = fluxes[l, side, d]
    g0, g1, g2 = _face_gradient(G, lo, hi)
    if group == 1:
        for j in range(C):
            x0, x1, x2 = _face_x(w, glo, ghi, lo, hi, d, j, inv_hd)
            out[j] = _frame_flux(g0, g1, g2, x0, x1, x2, d, b2)
        return
    b = _tangent_basis(g0, g1, g2)
    for j in range(C):
        x0, x1, x2 = _face_x(w, glo, ghi, lo, hi, d, j, inv_hd)
        A0[j] = b[0] * x0 + b[1] * x1 + b[2] * x2
        A1[j] = b[3] * x0 + b[4] * x1 + b[5] * x2
    g0f = g0 * g0 + g1 * g1 + g2 * g2
    for j0 in range(0, C, group):
        k00, k01, k11 = _tangent_sums(A0, A1, j0, j0 + group, S0, S1, S2, part)
        m00, m01, m11, scale = _tangent_solve(b[6], g0f, k00, k01, k11, b2)
        z0, z1 = _tangent_z(m00, m01, m11, scale, b[d], b[3 + d])
        for j in range(j0, j0 + group):
            out[j] = z0 * A0[j] + z1 * A1[j]


@nb.njit(inline="always", cache=True)
def _pharmonic_face(C, w, G, lo, hi, d, grads, r_lo, r_hi, inv_hd, group, p, eps, A0, S0, part, fluxes, l, side):
    """Row d of the p-harmonic flux through the face lo -> hi = lo + e_d, every channel, into fluxes[l, side, d].

    The nodes' gradients are rows r_lo, r_hi of grads: one buffer, so that the compiler sees
    affine addresses in the channel loops (and vectorises them).
    """
    glo = grads[r_lo]
    ghi = grads[r_hi]
    out = fluxes[l, side, d]
    g0, g1, g2 = _face_gradient(G, lo, hi)
    g0f = g0 * g0 + g1 * g1 + g2 * g2
    inv = 1.0 / g0f
    root = np.sqrt(g0f)
    expo = 0.5 * p - 1.0
    for j in range(C):
        x0, x1, x2 = _face_x(w, glo, ghi, lo, hi, d, j, inv_hd)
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


@nb.njit(inline="always", cache=True)
def _node3(C, G, i, grad, kind, group, b2, p, eps, want_energy, A0, A1, S0, S1, S2, part, inv_sg, coef):
    """1 / volume element (inv_sg) and penalty coefficient (coef) of every channel at a node
    with all its neighbours; returns the energy density there if want_energy (else 0)."""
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
        m00, m01, m11, gamma = _node_gamma(p1, norm2, k00, k01, k11, b2)
        root = np.sqrt(gamma)
        isg = 1.0 / np.sqrt(norm2 * gamma)
        if want_energy:
            energy += (root - 1.0) / b2
        if kind == BELTRAMI_JOINT:
            c_node = _joint_coef(p1, norm2, k00, k11, b2, root)
            for j in range(j0, j0 + group):
                inv_sg[j] = isg
                coef[j] = c_node
            continue
        for j in range(j0, j0 + group):
            inv_sg[j] = isg
            coef[j] = _channel_coef(m00, m01, m11, A0[j], A1[j], b2, root)
    return energy


def _velocity_body_for(channels):
    """The block pass of :func:`velocity` for ``channels`` channels (a constant of the compiled code:
    three channels' loops become straight-line code), or any count (0). The compiler may order a
    constant count's arithmetic differently: frames (groups of one) run in the generic pass, so that
    a batch of frames keeps the bits of each frame run alone (the one-channel passes,
    :func:`_one_channel`, agree with it)."""

    def body(a0, a1, u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, out,
             gbuf, fbuf, A0, A1, S0, S1, S2, part, inv_sg, coef, fq, fx, fdst, fw, fk, fout, fsg, fcoef):
        # No reference counting here (_nrt=False, scratch allocated by the caller): the array
        # arguments of the inlined helpers otherwise cost atomic increments per face.
        C = channels if channels else w.shape[1]
        n_axes = inv_h.size
        b2 = beta * beta
        count = a1 - a0  # gbuf row `count` holds a gradient recomputed for a node outside the block
        for i in range(a0, a1):
            _gradient_c(w, nbr, links, inv_2h, i, gbuf[i - a0], C)
        # fbuf[l, 0, d]: flux through the -e_d face of node a0 + l; fbuf[l, 1, d]: through its +e_d
        # face where that neighbour lies outside the block (else it is the neighbour's -e_d face).
        # Beltrami faces are gathered into chunks of FACES and evaluated chunk by chunk.
        n_f = 0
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
                        _gradient_c(w, nbr, links, inv_2h, other, gbuf[count], C)
                        r_other = count
                    lo, hi, r_lo, r_hi = (other, i, r_other, l) if side == 0 else (i, other, l, r_other)
                    if kind == PHARMONIC:
                        _pharmonic_face(C, w, G, lo, hi, d, gbuf, r_lo, r_hi, inv_h[d], group, p, eps, A0, S0, part,
                                        fbuf, l, side)
                        continue
                    if _over_channels(group):
                        _beltrami_face(C, w, G, lo, hi, d, gbuf, r_lo, r_hi, inv_h[d], group, b2, A0, A1, S0, S1,
                                       S2, part, fbuf, l, side)
                        continue
                    _gather_face(C, w, G, lo, hi, d, gbuf, r_lo, r_hi, inv_h[d], l, side, fq, fx, fdst, n_f)
                    n_f += 1
                    if n_f == FACES:
                        _flush_faces(C, n_f, group, b2, fq, fx, fdst, fw, fk, fout, fbuf)
                        n_f = 0
        _flush_faces(C, n_f, group, b2, fq, fx, fdst, fw, fk, fout, fbuf)
        # metric at the nodes: chunks of FACES nodes for Beltrami groups of a few channels
        chunked = kind != PHARMONIC and not _over_channels(group)
        for i in range(a0, a1):
            l = i - a0
            f = np.int64(links[i])
            n = l % FACES
            if chunked and n == 0:
                _node_chunk(C, G, gbuf, l, min(FACES, a1 - i), i, kind, group, b2, fq, fx, fw, fk, fsg, fcoef)
            if (f & FULL) == 0:
                for j in range(C):
                    inv_sg[j] = 1.0
                    coef[j] = 1.0
            elif chunked:
                for j in range(C):
                    inv_sg[j] = fsg[j, n]
                    coef[j] = fcoef[j, n]
            else:
                _node3(C, G, i, gbuf[l], kind, group, b2, p, eps, False, A0, A1, S0, S1, S2, part, inv_sg, coef)
            if (f & INTERIOR) == 0:
                for j in range(C):
                    out[i, j] = 0.0 - penalty * coef[j] * (u[i, j] - w[i, j])
                continue
            # the +e_d face: the neighbour's -e_d face if it is in the block, else this node's own
            # (the faces the node's divergence takes: both of an axis drop out at a contact)
            r0, s0 = _plus_face(nbr, i, 0, a0, a1, l)
            r1, s1 = _plus_face(nbr, i, 1, a0, a1, l)
            hi0, lo0 = _face_signs(div_links, i, 0)
            hi1, lo1 = _face_signs(div_links, i, 1)
            if n_axes == 3:
                r2, s2 = _plus_face(nbr, i, 2, a0, a1, l)
                hi2, lo2 = _face_signs(div_links, i, 2)
                for j in range(C):
                    acc = 0.0
                    acc += (hi0 * fbuf[r0, s0, 0, j] - lo0 * fbuf[l, 0, 0, j]) * inv_h[0]
                    acc += (hi1 * fbuf[r1, s1, 1, j] - lo1 * fbuf[l, 0, 1, j]) * inv_h[1]
                    acc += (hi2 * fbuf[r2, s2, 2, j] - lo2 * fbuf[l, 0, 2, j]) * inv_h[2]
                    out[i, j] = acc * inv_sg[j] - penalty * coef[j] * (u[i, j] - w[i, j])
            else:
                for j in range(C):
                    acc = 0.0
                    acc += (hi0 * fbuf[r0, s0, 0, j] - lo0 * fbuf[l, 0, 0, j]) * inv_h[0]
                    acc += (hi1 * fbuf[r1, s1, 1, j] - lo1 * fbuf[l, 0, 1, j]) * inv_h[1]
                    out[i, j] = acc * inv_sg[j] - penalty * coef[j] * (u[i, j] - w[i, j])

    return _compiled(body, f"_velocity_body_{channels}", cache=True, fastmath={"contract"}, error_model="numpy",
                     _nrt=False)


def _compiled(function, name, **options):
    """``nb.njit(**options)`` of a closure, named ``name``: each instance of a factory's closure then has
    its own cache file and its own symbol. Under one name, the instances compiled by different
    processes took the same symbol, and a process that loaded two of them from the disk cache ran one
    instance's code for both (frames of four channels computed as three)."""
    function.__name__ = function.__qualname__ = name
    return nb.njit(**options)(function)


_velocity_body = _velocity_body_for(0)
_velocity_body_3 = _velocity_body_for(3)


def _velocity_pass_for(channels):
    """The parallel pass over blocks of nodes with the block body for ``channels`` (3, or 0: any).
    Each pass is compiled, with its one body, only when a run needs it: one pass calling every
    body cost a first run most of a minute. (The body is chosen by the constant ``channels``, a
    branch the compiler prunes, not held in the closure: a compiled function there changes
    identity between processes, and the disk cache would then never hit.)"""

    def run(u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, scratch, out):
        n_pts, C = w.shape
        n_axes = inv_h.size
        size = block_size(scratch.shape[1], 3, n_axes, C)
        n_blocks = (n_pts + size - 1) // size
        for blk in nb.prange(n_blocks):
            a0 = blk * size
            a1 = min(n_pts, a0 + size)
            gbuf, fbuf, vectors = _carve(scratch[nb.get_thread_id()], a1 - a0, 3, n_axes, C)
            args = (a0, a1, u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, out,
                    gbuf, fbuf, vectors[0], vectors[1], vectors[2], vectors[3], vectors[4], vectors[5, :LANES],
                    vectors[6], vectors[7], np.empty((N_FACE_ROWS, FACES)), np.empty((3, C, FACES)),
                    np.empty((3, FACES), dtype=np.int64), np.empty((2, C, FACES)), np.empty((6, FACES)),
                    np.empty((C, FACES)), np.empty((C, FACES)), np.empty((C, FACES)))
            if channels == 3:
                _velocity_body_3(*args)
            else:
                _velocity_body(*args)

    return _compiled(run, f"_velocity_pass_{channels}", parallel=True, cache=True)


_velocity_any = _velocity_pass_for(0)
_velocity_3 = _velocity_pass_for(3)


@nb.njit(cache=True, fastmath={"contract"}, error_model="numpy", _nrt=False)
def _pass_of(stage, a0, a1, u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, b2, p, eps, penalty, grads,
             fluxes, out, vectors):
    """Pass ``stage`` of :func:`_one_channel` at nodes a0..a1: 0, the central gradients; 1, the flux
    through each +e_d face into fluxes[i, 0, d] (0 if closed); 2, metric, divergence and penalty.
    vectors: (8, LANES) scratch.

    One function for the three passes, called from the parallel loop like the block body: three small
    pass functions gave other bits freshly compiled than loaded from the disk cache (their multiply-adds
    fused differently); this one gives the same bits either way (tests/test_kernels_reproducible.py). No
    reference counting (_nrt=False): the views the inlined helpers take would otherwise cost atomic
    operations per face.
    """
    A0, A1, S0, S1, S2 = vectors[0, :1], vectors[1, :1], vectors[2, :1], vectors[3, :1], vectors[4, :1]
    part, inv_sg, coef = vectors[5], vectors[6, :1], vectors[7, :1]
    n_axes = inv_h.size
    if stage == 0:
        for i in range(a0, a1):
            _gradient_c(w, nbr, links, inv_2h, i, grads[i], 1)
        return
    if stage == 1:
        for i in range(a0, a1):
            f = np.int64(links[i])
            for d in range(n_axes):
                if (f & (1 << (FACE + 2 * d + 1))) == 0:
                    fluxes[i, 0, d, 0] = 0.0
                    continue
                hi = np.int64(nbr[i, 2 * d + 1])
                if kind == PHARMONIC:
                    _pharmonic_face(1, w, G, i, hi, d, grads, i, hi, inv_h[d], group, p, eps, A0, S0, part, fluxes,
                                    i, 0)
                else:
                    _beltrami_face(1, w, G, i, hi, d, grads, i, hi, inv_h[d], group, b2, A0, A1, S0, S1, S2, part,
                                   fluxes, i, 0)
        return
    for i in range(a0, a1):
        f = np.int64(links[i])
        if (f & FULL) == 0:
            inv_sg[0] = 1.0
            coef[0] = 1.0
        else:
            _node3(1, G, i, grads[i], kind, group, b2, p, eps, False, A0, A1, S0, S1, S2, part, inv_sg, coef)
        if (f & INTERIOR) == 0:
            out[i, 0] = 0.0 - penalty * coef[0] * (u[i, 0] - w[i, 0])
            continue
        hi0, lo0 = _face_signs(div_links, i, 0)
        hi1, lo1 = _face_signs(div_links, i, 1)
        acc = 0.0
        acc += (hi0 * fluxes[i, 0, 0, 0] - lo0 * _below(fluxes, nbr, f, i, 0)) * inv_h[0]
        acc += (hi1 * fluxes[i, 0, 1, 0] - lo1 * _below(fluxes, nbr, f, i, 1)) * inv_h[1]
        if n_axes == 3:
            hi2, lo2 = _face_signs(div_links, i, 2)
            acc += (hi2 * fluxes[i, 0, 2, 0] - lo2 * _below(fluxes, nbr, f, i, 2)) * inv_h[2]
        # in the operand order with which the compiler fuses the multiply-adds as in the block body
        out[i, 0] = -(penalty * coef[0] * (u[i, 0] - w[i, 0])) + acc * inv_sg[0]


@nb.njit(inline="always", cache=True)
def _below(fluxes, nbr, f, i, d):
    """The flux through node i's -e_d face (links f): the +e_d face of its neighbour there (the links
    are symmetric), 0 if closed."""
    return fluxes[np.int64(nbr[i, 2 * d]), 0, d, 0] if (f & (1 << (FACE + 2 * d))) != 0 else 0.0


@nb.njit(parallel=True, cache=True)
def _one_channel(u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, grads, fluxes,
                 out):
    """The velocity of one channel in three passes over the band (:func:`_pass_of`): every node's
    gradients, then the flux through every node's +e_d faces, then every node's metric, divergence and
    penalty.

    Each gradient and each face is computed once, by the block body's helpers in its order (the same
    bits: frames batched in the block pass equal frames run alone). The blocks' bookkeeping (which
    faces a block owns, the gradients recomputed beyond its borders) cost a single channel more than
    the passes' band-wide arrays move: grads (N, 3, 1) and fluxes (N, 1, n_axes, 1).
    """
    n_pts = w.shape[0]
    b2 = beta * beta
    n_chunks, size = chunk_bounds(n_pts)
    for stage in range(3):
        for c in nb.prange(n_chunks):
            _pass_of(stage, c * size, min(n_pts, (c + 1) * size), u, w, nbr, links, div_links, G, inv_h, inv_2h, kind,
                     group, b2, p, eps, penalty, grads, fluxes, out, np.empty((8, LANES)))


def scratch_shape(n_pts, C, n, n_axes, threads):
    """Shape of :func:`velocity`'s scratch: the one-channel passes' gradients and fluxes, (2, 3 N), or
    for more channels the blocks of :func:`cortexflow.kernels.fused.scratch_shape`."""
    return (2, 3 * n_pts) if C == 1 else fused.scratch_shape(n_pts, C, n, n_axes, threads)


def velocity(u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, scratch, out):
    """:func:`cortexflow.kernels.fused.velocity` for G (N, 3, 1) and two or three stencil axes; scratch of
    :func:`scratch_shape`."""
    n_pts, C = w.shape
    if C == 1:
        n_axes = inv_h.size
        if scratch.shape != (2, 3 * n_pts):
            raise ValueError(f"fused3.velocity: one channel needs a scratch of shape {(2, 3 * n_pts)} "
                             f"(scratch_shape), got {scratch.shape}")
        fluxes = scratch[1, :n_axes * n_pts].reshape(n_pts, 1, n_axes, 1)
        _one_channel(u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty,
                     scratch[0].reshape(n_pts, 3, 1), fluxes, out)
        return
    run = _velocity_3 if C == 3 and group == 3 else _velocity_any  # frames (group 1) keep a frame's bits
    run(u, w, nbr, links, div_links, G, inv_h, inv_2h, kind, group, beta, p, eps, penalty, scratch, out)


@nb.njit(cache=True, fastmath={"contract"}, error_model="numpy", _nrt=False)
def _energy_body(a0, a1, w, nbr, links, G, inv_2h, kind, group, beta, p, eps, out,
                 grad, A0, A1, S0, S1, S2, part, inv_sg, coef):
    C = w.shape[1]
    b2 = beta * beta
    for i in range(a0, a1):
        if (np.int64(links[i]) & FULL) == 0:
            out[i] = 0.0
            continue
        _gradient(w, nbr, links, inv_2h, i, grad)
        out[i] = _node3(C, G, i, grad, kind, group, b2, p, eps, True, A0, A1, S0, S1, S2, part, inv_sg, coef)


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
