"""Where two banks of a fold meet: the link bits of a band and the flows' forms between the banks.

Every flow reads the band's link bits (:func:`band_links`: which neighbours are on a node's sheet and
which faces a flux may cross) and the same bits with the axes at contacts of two banks dropped
(:func:`contact_links`, :func:`cortexflow.kernels.sheets.drop_contact_axes`). At the nodes that meet
the other bank along every axis the flows take their divergence in tangent-plane form
(:class:`ContactClosure`): the heat Laplacian, the compact p-harmonic rows and the face-flux flows'
fluxes. The equations are in docs/math.md ("Several sheets in one stencil").
"""
from __future__ import annotations

import weakref

import numpy as np

from ..core.grid import full_stencil_mask
from ..kernels import fused, sheets

__all__ = ["band_links", "contact_links", "ContactClosure", "contact_closure", "MAX_TURN"]


# Link bits per domain and tag threshold (they depend on the geometry alone).
_LINKS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def band_links(domain) -> np.ndarray:
    """Per-node link bits of a domain (:mod:`cortexflow.kernels.sheets`), cached per domain.

    Built once from the neighbour table, the stencil masks and the one "same sheet" test
    (tags and labels), so that no flow kernel repeats that test.
    """
    min_dot = float(domain.tag_min_dot)
    memo = _LINKS.setdefault(domain, {})
    if min_dot not in memo:
        n_pts, n_axes = len(domain), len(domain.spacing)
        if n_axes > sheets.MAX_AXES:
            raise ValueError(f"{domain.name}: the flows support grids of at most {sheets.MAX_AXES} axes, got {n_axes}")
        tags = domain.tags if domain.tags is not None else np.zeros((n_pts, 0))
        labels = domain.labels if domain.labels is not None else np.zeros(0, dtype=np.int32)
        # The second-neighbour mask without the closure check of active(2): a heat band is thinner.
        interior = full_stencil_mask(domain.neighbors, 2)
        out = np.empty(n_pts, dtype=np.uint32)
        sheets.neighbour_links(domain.neighbors, domain.active(1), interior, tags, labels, min_dot, out)
        memo[min_dot] = out
    return memo[min_dot]


def contact_links(domain) -> np.ndarray:
    """The compact stencils' link bits (the heat Laplacian's and the compact p-harmonic operator's):
    :func:`band_links` with the axes along which a node meets another sheet of its own label dropped
    (:func:`cortexflow.kernels.sheets.drop_contact_axes`); a region's border stays a closed face.
    Cached per domain."""
    links = band_links(domain)
    memo = _LINKS[domain]
    key = ("heat", float(domain.tag_min_dot))
    if key not in memo:
        labels = domain.labels if domain.labels is not None else np.zeros(0, dtype=np.int32)
        out, kept = np.empty_like(links), np.empty(len(links), dtype=np.bool_)
        sheets.drop_contact_axes(links, domain.neighbors, labels, domain.normals, out, kept)
        memo[key] = out
        memo[("kept", key[1])] = kept & ((out & sheets.FULL) != 0)  # the nodes of the ContactClosure
    return memo[key]


#: degrees: the ContactClosure takes nodes whose normal space turns by at most this over a spacing
MAX_TURN = 45.0


class ContactClosure:
    """The flows' divergence in tangent-plane form at the nodes between two banks of a narrow fold.

    A node that meets another sheet of its label along every axis with a neighbour on its own
    (:func:`cortexflow.kernels.sheets.drop_contact_axes` keeps two axes there, with closed faces
    that cost about |grad u| / h) takes instead the second differences along an orthonormal basis
    ``t_1 .. t_d`` of the tangent space at its closest point c,

        sum_k (w(c + r t_k) - 2 w(c) + w(c - r t_k)) / r^2,    r = the smallest spacing,

    with every value interpolated from the node's own sheet (the extension's least-squares rows where
    a stencil holds nodes of another). For data w constant along the normals the normal second
    derivative vanishes, so this is the Laplace-Beltrami operator at c to second order in r (to the
    interpolation's order where the rows are least-squares), whatever the axes' angles to the
    normal. Only those nodes: at the others of a contact the dropped axes (linear extrapolation,
    non-negative weights) stay; this form there too was less accurate on fsaverage5's left pial
    surface for the longest wavelength (docs/benchmarks-meshes.md). A node keeps its links where its
    points' stencils leave the band or hold no node of its sheet, and where the normal turns by more
    than ``MAX_TURN`` over r (below).

    The other flows take the same faces, between c and c +- r t_k, in divergence form: with
    ``diagonals`` the points also include c + r (+-t_a +-t_b), so that every face has its tangent
    gradient (:meth:`_gradients`), whence the compact p-harmonic rows (:meth:`face_coefficients`,
    :meth:`frozen_rows`, :meth:`diagonal`) and the face-flux flows' velocity (:meth:`flux_velocity`).
    """

    def __init__(self, domain, nodes, diagonals: bool = False):
        n, k = domain.normals.shape[1:]
        self.dim = n - k
        self.radius, self.directions = float(np.min(domain.spacing)), 2 * self.dim
        self.pairs = [(a, b) for a in range(self.dim) for b in range(a + 1, self.dim)] if diagonals else []
        while len(nodes):  # each pass drops the nodes it could not serve, until it serves all it has
            points, owners = self._points(domain, nodes)
            self.plan, self.fallback, usable = domain.sheet_sampler(points, owners)
            served = usable.reshape(len(nodes), -1).all(axis=1) & self._resolved(domain, nodes)
            if served.all():
                break
            nodes = nodes[served]
        else:  # none left
            self.plan = self.fallback = None
        self.nodes = nodes
        # the rows (frozen_rows, apply) read the points c +- r t_k alone: with diagonals, a plan of their own
        self._axis_plan, self._axis_fallback = self.plan, self.fallback
        if self.pairs and len(nodes):
            points, owners = self._points(domain, nodes)
            axis = np.arange(len(owners)) % self._per_node < self.directions
            self._axis_plan, self._axis_fallback, _ = domain.sheet_sampler(points[axis], owners[axis])

    def _resolved(self, domain, nodes):
        """(C,) whether the normal space turns by at most MAX_TURN between c and each point c +- r t_k.

        The tangent-plane form's error is of relative order (kappa r)^2; past 45 degrees over r the
        fold is not resolved at this spacing (on a folded sphere whose fundus has a radius of 0.6
        spacings the form there carried heat around the fundus faster than the surface does).
        """
        n, k = domain.normals.shape[1:]
        at_points = self.plan.apply(domain.normals.reshape(len(domain), n * k), None, self.fallback)
        finite = np.all(np.isfinite(at_points), axis=1)  # the rows of points that cannot be served are not
        at_points[~finite] = domain.normals[nodes].reshape(len(nodes), -1).repeat(self._per_node, axis=0)[~finite]
        q_points, _ = np.linalg.qr(at_points.reshape(-1, n, k))
        q_nodes, _ = np.linalg.qr(domain.normals[nodes])
        cosines = np.matmul(np.repeat(q_nodes, self._per_node, axis=0).swapaxes(1, 2), q_points)
        smallest = np.linalg.svd(cosines, compute_uv=False).min(axis=1)  # the largest principal angle's cosine
        return ((smallest >= np.cos(np.radians(MAX_TURN))) & finite).reshape(len(nodes), -1).all(axis=1)

    @property
    def _per_node(self):
        """Points per node: c +- r t_k (2d), then c + r (+-t_a +-t_b) for every pair a < b (4 each)."""
        return self.directions + 4 * len(self.pairs)

    def _points(self, domain, nodes):
        """(C P, n) points of the nodes (:attr:`_per_node`), node by node, and their owners."""
        n, k = domain.normals.shape[1:]
        q, _ = np.linalg.qr(domain.normals[nodes], mode="complete")
        tangents = np.swapaxes(q[:, :, k:], 1, 2)  # (C, d, n)
        steps = [tangents, -tangents]
        for a, b in self.pairs:
            for sa, sb in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                steps.append((sa * tangents[:, a] + sb * tangents[:, b])[:, None])
        steps = self.radius * np.concatenate(steps, axis=1)
        return (domain.closest[nodes, None, :] + steps).reshape(-1, n), np.repeat(nodes, steps.shape[1])

    def _samples(self, w):
        """(C, P, m) the values of w at the nodes' points."""
        return self.plan.apply(w, None, self.fallback).reshape(len(self.nodes), self._per_node, w.shape[1])

    def _axis_samples(self, w):
        """(C, 2d, m) the values of w at the points c +- r t_k (the first of :meth:`_samples`)."""
        return self._axis_plan.apply(w, None, self._axis_fallback).reshape(len(self.nodes), self.directions,
                                                                           w.shape[1])

    def apply(self, u, w, penalty, out):
        """out[nodes] = the tangent-plane Laplacian of w minus penalty (u - w) there."""
        if not len(self.nodes):
            return out
        g = self._axis_samples(w)
        wc = w[self.nodes]
        out[self.nodes] = (g.sum(axis=1) - self.directions * wc) / self.radius ** 2 - penalty * (u[self.nodes] - wc)
        return out

    def _gradients(self, g, wc):
        """The tangent gradients in the basis t_1 .. t_d, from the samples g (:meth:`_samples`) and the
        nodes' own values wc: (C, 2d, d, m) at the faces between c and c +- r t_k (the order of the
        points; along t_k the difference across the face, along every other t_l the mean of the
        central differences at its two ends, the rule of the grid's faces), and (C, d, m) at c
        (central differences). Needs ``diagonals`` for d >= 2."""
        d, r = self.dim, self.radius
        pair = {ab: 2 * d + 4 * q for q, ab in enumerate(self.pairs)}

        def at(a, sa, b, sb):  # the value at c + r (sa t_a + sb t_b), a != b
            base, first = (pair[(a, b)], sa) if a < b else (pair[(b, a)], sb)
            second = sb if a < b else sa
            return g[:, base + (0 if first > 0 else 2) + (0 if second > 0 else 1)]

        central = np.stack([(g[:, l] - g[:, d + l]) / (2 * r) for l in range(d)], axis=1)
        faces = np.empty((len(self.nodes), 2 * d, d, g.shape[2]))
        for face in range(2 * d):
            a, sa = face % d, (1 if face < d else -1)
            for b in range(d):
                if b == a:
                    faces[:, face, a] = sa * (g[:, face] - wc) / r
                else:
                    faces[:, face, b] = 0.5 * (central[:, b] + (at(a, sa, b, 1) - at(a, sa, b, -1)) / (2 * r))
        return faces, central

    def face_coefficients(self, w, p: float, eps: float):
        """(C, 2d, m) the compact p-harmonic coefficients ``|X|_eps^(p-2)`` of the faces between c and
        c +- r t_k, X their tangent gradients (:meth:`_gradients`; the grid's faces:
        :func:`cortexflow.kernels.implicit.face_coefficients`)."""
        if not len(self.nodes):
            return np.zeros((0, 2 * self.dim, w.shape[1]))
        return self._coefficients(self._samples(w), w[self.nodes], p, eps)

    def _coefficients(self, g, wc, p, eps):
        faces, _ = self._gradients(g, wc)
        return (np.sum(faces ** 2, axis=2) + eps * eps) ** (0.5 * p - 1.0)

    def flux_velocity(self, u, w, kind, group, beta, p, eps, penalty, out):
        """out[nodes] = a face-flux flow's velocity (:func:`cortexflow.kernels.fused.velocity`: the
        divergence of the fluxes over the node's volume element, minus penalty coef (u - w)) with the
        divergence taken over the faces between c and c +- r t_k, every flux from that face's tangent
        gradient (:meth:`_gradients`) and the node's metric from its central differences."""
        if not len(self.nodes):
            return out
        faces, central = self._gradients(self._samples(w), w[self.nodes])
        flux = _tangent_flux(faces, kind, group, beta, p, eps)
        d = self.dim
        div = sum(flux[:, a, a] - flux[:, d + a, a] for a in range(d)) / self.radius
        volume, coef = _tangent_metric(central, kind, group, beta, p, eps)
        out[self.nodes] = div / volume - penalty * coef * (u[self.nodes] - w[self.nodes])
        return out

    def frozen_rows(self, w, u, k, out):
        """out[nodes] = sum_faces k w(c +- r t_k) / r^2 - D u with D = sum_faces k / r^2: the compact
        operator's rows (:func:`cortexflow.kernels.implicit.frozen_operator`) in tangent-plane form."""
        if not len(self.nodes):
            return out
        return self._rows(self._axis_samples(w), u, k, out)

    def coupling(self, w, k, tau, out):
        """out[nodes] = tau sum_faces k w(c +- r t_k) / r^2: :meth:`frozen_rows`' neighbour part alone,
        scaled per channel (the rows of :func:`cortexflow.kernels.implicit.frozen_coupling`)."""
        if len(self.nodes):
            out[self.nodes] = tau * self._neighbour_sums(self._axis_samples(w), k)
        return out

    def compact_velocity(self, w, u, p: float, eps: float, out):
        """:meth:`frozen_rows` with the coefficients of w itself (the explicit compact flow), w sampled once."""
        if not len(self.nodes):
            return out
        g = self._samples(w)
        return self._rows(g, u, self._coefficients(g, w[self.nodes], p, eps), out)

    def _rows(self, g, u, k, out):
        out[self.nodes] = self._neighbour_sums(g[:, :self.directions], k) - self.diagonal(k) * u[self.nodes]
        return out

    def _neighbour_sums(self, g, k):
        """(C, m) sum_faces k g / r^2 of the samples g (C, 2d, m) at c +- r t_k."""
        return np.sum(k * g, axis=1) / self.radius ** 2

    def diagonal(self, k):
        """(C, m) D = sum_faces k / r^2 of the tangent-plane rows."""
        return np.sum(k, axis=1) / self.radius ** 2


def _grouped(X, group):
    """(..., d, m) -> (..., m / group, d, group): the channels' groups of one metric."""
    *lead, d, m = X.shape
    return np.moveaxis(X.reshape(*lead, d, m // group, group), -2, -3)


def _ungrouped(Xg):
    """The inverse of :func:`_grouped`."""
    moved = np.moveaxis(Xg, -3, -2)
    return moved.reshape(*moved.shape[:-2], -1)


def _beltrami_system(Xg, beta):
    """S = I_d + beta^2 X X^T (..., B, d, d) of grouped tangent gradients, and gamma = det S: the
    push-through form of det(I_g + beta^2 X^T X), with X (I + beta^2 X^T X)^-1 = S^-1 X."""
    S = beta * beta * np.matmul(Xg, np.swapaxes(Xg, -1, -2))
    S += np.eye(Xg.shape[-2])
    return S, np.linalg.det(S)


def _tangent_flux(X, kind, group, beta, p, eps):
    """(..., d, m) the fluxes of a face-flux flow (:mod:`cortexflow.kernels.fused`'s kinds) from tangent
    gradients X (..., d, m) in an orthonormal tangent basis."""
    Xg = _grouped(X, group)
    if kind == fused.PHARMONIC:
        if p == 2.0:
            return X.copy()
        factor = (np.sum(Xg ** 2, axis=(-2, -1)) + eps * eps) ** (0.5 * p - 1.0)
        return _ungrouped(Xg * factor[..., None, None])
    if Xg.shape[-1] == 1:  # one channel per group: gamma = 1 + beta^2 |x|^2 and S^-1 x = x / gamma
        return _ungrouped(Xg / np.sqrt(1.0 + beta * beta * np.sum(Xg ** 2, axis=(-2, -1)))[..., None, None])
    S, gamma = _beltrami_system(Xg, beta)
    return _ungrouped(np.sqrt(gamma)[..., None, None] * np.linalg.solve(S, Xg))


def _tangent_metric(J, kind, group, beta, p, eps):
    """(volume element, penalty coefficient), each (..., m), of node gradients J (..., d, m): what
    :func:`cortexflow.kernels.fused.velocity` divides the divergence by and weights the penalty with."""
    Jg = _grouped(J, group)  # (..., B, d, g)
    ones = np.ones(Jg.shape[:-2] + (1, Jg.shape[-1]))  # (..., B, 1, g): a value per channel

    def per_channel(a):  # (..., B, 1, 1 or g) -> (..., m)
        return _ungrouped(a * ones)[..., 0, :]

    norm2 = np.sum(Jg ** 2, axis=(-2, -1))[..., None, None]
    if kind == fused.PHARMONIC:
        coef = 1.0 if p == 2.0 else (norm2 + eps * eps) ** (0.5 * p - 1.0)
        return per_channel(1.0), per_channel(coef)
    if Jg.shape[-1] == 1:  # one channel per group (Sherman-Morrison): both coefficients are 1 / gamma^(3/2)
        gamma = 1.0 + beta * beta * norm2
        root = np.sqrt(gamma)
        return per_channel(root), per_channel(1.0 / (gamma * root))
    S, gamma = _beltrami_system(Jg, beta)
    root = np.sqrt(gamma)[..., None, None]
    if kind == fused.BELTRAMI_JOINT:
        coef = 1.0 / ((1.0 + beta * beta * norm2) * root)
    else:  # the diagonal of (I + beta^2 J^T J)^-1 = I - beta^2 J^T S^-1 J, over sqrt(gamma)
        coef = (1.0 - beta * beta * np.sum(Jg * np.linalg.solve(S, Jg), axis=-2))[..., None, :] / root
    return per_channel(root), per_channel(coef)


def contact_closure(domain, diagonals: bool = False) -> "ContactClosure | None":
    """The :class:`ContactClosure` of a domain (None where no node needs it), cached per domain: the heat
    flow's, or with ``diagonals`` the compact p-harmonic stencil's (its face gradients need the points
    c + r (+-t_a +-t_b) too)."""
    contact_links(domain)
    memo = _LINKS[domain]
    key = ("contact closure", float(domain.tag_min_dot), bool(diagonals))
    if key not in memo:
        nodes = np.flatnonzero(memo[("kept", float(domain.tag_min_dot))])
        memo[key] = ContactClosure(domain, nodes, diagonals) if nodes.size else None
    return memo[key]
