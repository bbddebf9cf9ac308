"""Implicit manifolds M = {psi_1 = ... = psi_k = 0} in R^n and their banded discretisation.

:class:`ImplicitManifold` holds the level-set functions (analytic callables or
sampled arrays) and knows how to project points onto M. :class:`BandedManifold`
is what the flows run on: a narrow band of grid nodes with, per node, the
closest point on M, the level-set gradients and optional tags, plus the cubic
closest-point extension that keeps data constant along the normal space.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .grid import Band, Grid, StencilError
from .kernels.interpolation import (apply_rows, cubic_interpolate, cubic_interpolate_3d, quadratic_fit_weights,
                                   stencil_tags_agree)

__all__ = ["ImplicitManifold", "BandedManifold", "InterpolationPlan", "TagFallback", "required_half_width"]

TAG_MIN_DOT = 0.0
# Width (in grid spacings) of the Gaussian weights of the least-squares fallback: the
# central cell's nodes dominate, the outer ring of the 4^n stencil still constrains the fit.
FIT_WIDTH = 1.0


def required_half_width(ndim: int, hops: int) -> float:
    """Band half-width, in units of the largest spacing, that closes the stencils.

    Every node of the cubic (4^n) interpolation stencil of a closest point lies
    within 2 h per axis of it; the flow's stencil adds one node on one axis
    (``hops=1``, the (2n+1)-point Laplacian) or on two axes (``hops=2``, face
    fluxes with tangential derivatives). Those nodes must be in the band.
    """
    if hops == 1:
        return float(np.sqrt(4 * ndim + 5)) + 0.05
    if hops == 2:
        return float(np.sqrt(4 * ndim + 10)) + 0.05
    raise ValueError(f"required_half_width: hops must be 1 or 2, got {hops}")


def _unit(d):
    """Rows of d scaled to unit length; a zero row (no unique closest point) maps to e_0."""
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    e0 = np.zeros(d.shape[1])
    e0[0] = 1.0
    return np.where(norm > 0, d / np.where(norm > 0, norm, 1.0), e0)


def _as_points(x, ndim, name="points"):
    x = np.asarray(x, dtype=float)
    if x.ndim == 1 and x.size == ndim:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != ndim:
        raise ValueError(f"{name}: expected an array of shape (P, {ndim}), got {x.shape}")
    return x


@dataclass
class ImplicitManifold:
    """M = {x in R^n : psi_1(x) = ... = psi_k(x) = 0}, dimension n - k.

    Parameters
    ----------
    level_sets : callable
        ``level_sets(x)`` maps (P, n) points to (P, k) values.
    ndim : int
        Ambient dimension n.
    codim : int
        Number k of level sets, 1 <= k < n.
    gradients : callable, optional
        ``gradients(x)`` -> (P, n, k). Central differences of ``level_sets`` if omitted.
    closest_point : callable, optional
        Exact closest-point map (P, n) -> (P, n). Newton / Gauss-Newton if omitted.
    name : str
        For messages and provenance.

    Examples
    --------
    >>> sphere = ImplicitManifold.sphere(radius=1.0)
    >>> sphere.closest_point([[0.0, 0.0, 2.0]])
    array([[0., 0., 1.]])
    """

    level_sets: Callable[[np.ndarray], np.ndarray]
    ndim: int
    codim: int
    gradients: Callable[[np.ndarray], np.ndarray] | None = None
    closest_point_map: Callable[[np.ndarray], np.ndarray] | None = None
    name: str = "implicit manifold"

    def __post_init__(self):
        if not (1 <= self.codim < self.ndim):
            raise ValueError(f"ImplicitManifold: need 1 <= codim < ndim, got codim={self.codim}, ndim={self.ndim}")

    # --- construction -------------------------------------------------------------
    @classmethod
    def from_functions(cls, functions: Sequence[Callable], ndim: int, gradients: Sequence[Callable] | None = None,
                       name: str = "implicit manifold"):
        """From k scalar functions psi_i(x: (P, n)) -> (P,), optionally with gradients -> (P, n)."""
        functions = list(functions)
        if gradients is not None and len(gradients) != len(functions):
            raise ValueError(f"from_functions: {len(functions)} functions but {len(gradients)} gradients")

        def level_sets(x):
            return np.stack([np.asarray(f(x), dtype=float) for f in functions], axis=-1)

        grad = None
        if gradients is not None:
            def grad(x):
                return np.stack([np.asarray(g(x), dtype=float) for g in gradients], axis=-1)
        return cls(level_sets, ndim, len(functions), grad, None, name)

    @classmethod
    def from_samples(cls, grid: Grid, samples, name: str = "sampled level sets"):
        """From level-set functions sampled on a grid: (k, *shape) or shape for k = 1.

        Values between nodes come from cubic B-spline interpolation
        (:func:`scipy.ndimage.map_coordinates`); gradients from its central differences.
        The samples must cover the band: outside the grid the level sets are NaN.
        """
        from scipy import ndimage

        samples = np.asarray(samples, dtype=float)
        if samples.shape == tuple(grid.shape):
            samples = samples[None]
        if samples.ndim != grid.ndim + 1 or samples.shape[1:] != tuple(grid.shape):
            raise ValueError(f"from_samples: expected samples of shape (k, {tuple(grid.shape)}), got {samples.shape}")
        if not np.all(np.isfinite(samples)):
            raise ValueError("from_samples: samples contain NaN or infinite values")
        coeffs = [ndimage.spline_filter(s, order=3, mode="nearest") for s in samples]

        def level_sets(x):
            idx = ((np.asarray(x, dtype=float) - grid.origin) / grid.spacing).T
            values = np.stack([ndimage.map_coordinates(c, idx, order=3, mode="nearest", prefilter=False)
                               for c in coeffs], axis=-1)
            # Outside the sampled box the level sets are unknown, not extrapolated.
            outside = np.any((idx < 0) | (idx > (grid.shape - 1)[:, None]), axis=0)
            values[outside] = np.nan
            return values

        return cls(level_sets, grid.ndim, samples.shape[0], None, None, name)

    @classmethod
    def sphere(cls, radius: float = 1.0, center=None, ndim: int = 3):
        """The sphere |x - c| = r in R^n (codimension 1), with exact closest points."""
        c = np.zeros(ndim) if center is None else np.asarray(center, dtype=float)
        if radius <= 0:
            raise ValueError(f"sphere: radius must be > 0, got {radius}")

        def psi(x):
            return (np.linalg.norm(x - c, axis=1) - radius)[:, None]

        def grad(x):
            return _unit(x - c)[:, :, None]

        def cp(x):
            return c + radius * _unit(x - c)

        return cls(psi, ndim, 1, grad, cp, f"sphere(r={radius}) in R^{ndim}")

    @classmethod
    def circle(cls, radius: float = 1.0):
        """The circle {|x| - r = 0} ∩ {z = 0} in R^3 (codimension 2), with exact closest points."""
        def psi(x):
            return np.stack([np.linalg.norm(x, axis=1) - radius, x[:, 2]], axis=-1)

        def grad(x):
            g = np.zeros(x.shape + (2,))
            g[:, :, 0] = _unit(x)
            g[:, 2, 1] = 1.0
            return g

        def cp(x):
            y = x.copy()
            y[:, 2] = 0.0
            return radius * _unit(y)

        return cls(psi, 3, 2, grad, cp, f"circle(r={radius}) = sphere ∩ plane in R^3")

    @classmethod
    def clifford_torus(cls):
        """{x^2 + y^2 = 1/2} ∩ {z^2 + w^2 = 1/2} in R^4 (codimension 2), exact closest points."""
        r = np.sqrt(0.5)

        def psi(x):
            return np.stack([x[:, 0] ** 2 + x[:, 1] ** 2 - 0.5, x[:, 2] ** 2 + x[:, 3] ** 2 - 0.5], axis=-1)

        def grad(x):
            g = np.zeros(x.shape + (2,))
            g[:, 0:2, 0] = 2 * x[:, 0:2]
            g[:, 2:4, 1] = 2 * x[:, 2:4]
            return g

        def cp(x):
            y = np.empty_like(x)
            for s in (slice(0, 2), slice(2, 4)):
                y[:, s] = r * _unit(x[:, s])
            return y

        return cls(psi, 4, 2, grad, cp, "Clifford torus in R^4")

    # --- geometry -------------------------------------------------------------------
    def values(self, x) -> np.ndarray:
        x = _as_points(x, self.ndim)
        v = np.asarray(self.level_sets(x), dtype=float).reshape(len(x), self.codim)
        return v

    def gradient(self, x, step: float = 1e-6) -> np.ndarray:
        """(P, n, k) gradients of the level sets."""
        x = _as_points(x, self.ndim)
        if self.gradients is not None:
            return np.asarray(self.gradients(x), dtype=float).reshape(len(x), self.ndim, self.codim)
        g = np.empty((len(x), self.ndim, self.codim))
        for d in range(self.ndim):
            e = np.zeros(self.ndim)
            e[d] = step
            g[:, d, :] = (self.values(x + e) - self.values(x - e)) / (2 * step)
        return g

    def closest_point(self, x, tol: float = 1e-10, max_iter: int = 40) -> np.ndarray:
        """Closest points on M of (P, n) points.

        Without an exact map: alternate a Gauss-Newton projection onto the
        intersection (y <- y - G (G^T G)^-1 psi(y)) with a tangential step towards x
        (y <- y + P_G(y) (x - y)), halving the tangential step where it does not
        bring y closer to x, until x - y is normal to M at y (to ``tol``).
        Points whose projection fails (psi undefined there) come back as NaN.
        """
        x = _as_points(x, self.ndim)
        if self.closest_point_map is not None:
            return np.asarray(self.closest_point_map(x), dtype=float)
        y = x.copy()
        for _ in range(4):
            y = y - self._newton_step(y)
        alpha = np.ones(len(x))
        todo = np.arange(len(x))
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for _ in range(max_iter):
                if todo.size == 0:
                    break
                z = y[todo]
                q, _ = np.linalg.qr(self.gradient(z))
                r = x[todo] - z
                tangential = r - np.einsum("pnk,pk->pn", q, np.einsum("pnk,pn->pk", q, r))
                trial = z + alpha[todo, None] * tangential
                for _ in range(3):
                    trial = trial - self._newton_step(trial)
                # Accept steps that bring the point on M closer to x; else halve them (curved M, far x).
                better = np.linalg.norm(x[todo] - trial, axis=1) <= np.linalg.norm(r, axis=1) * (1 + 1e-12)
                y[todo[better]] = trial[better]
                alpha[todo[~better]] *= 0.5
                alpha[todo[better]] = np.minimum(1.0, 2 * alpha[todo[better]])
                converged = np.linalg.norm(tangential, axis=1) < tol
                # A point whose steps no longer improve has reached the accuracy of psi's gradients.
                todo = todo[~(converged | (alpha[todo] < 1e-6))]
        return y

    def _newton_step(self, y):
        G = self.gradient(y)
        psi = self.values(y)
        gtg = np.einsum("pnk,pnl->pkl", G, G)
        # A tiny Tikhonov term keeps points where the gradients vanish (far from M) finite.
        gtg += 1e-14 * (np.trace(gtg, axis1=1, axis2=2)[:, None, None] + 1e-300) * np.eye(self.codim)
        lam = np.linalg.solve(gtg, psi[..., None])[..., 0]
        return np.einsum("pnk,pk->pn", G, lam)

    def distance(self, x) -> np.ndarray:
        """Distance to M; NaN where the projection did not converge."""
        x = _as_points(x, self.ndim)
        with np.errstate(invalid="ignore", over="ignore"):
            return np.linalg.norm(x - self.closest_point(x), axis=1)


@dataclass
class InterpolationPlan:
    """Where the cubic stencils of a set of target points start in a band.

    line_start (Q, 4^(n-1)) int32 and frac (Q, n) float64 feed
    :func:`cortexflow.kernels.interpolation.cubic_interpolate`; ``nodes`` (Q, 4^n)
    lists the band positions of every stencil node (used for closure checks).
    """

    line_start: np.ndarray
    frac: np.ndarray

    @classmethod
    def build(cls, band: Band, targets, name: str = "targets", chunk: int = 65536) -> "InterpolationPlan":
        grid = band.grid
        n = grid.ndim
        targets = _as_points(targets, n, name)
        rel = (targets - grid.origin) / grid.spacing
        cell = np.floor(rel).astype(np.int64)
        frac = np.ascontiguousarray(rel - cell)
        base = cell - 1
        inside = np.all((base >= 0) & (base + 3 < grid.shape), axis=1)
        base_flat = np.where(inside, grid.flat_index(np.where(inside[:, None], base, 0)), -1)
        # Flat offsets of the 4^(n-1) grid lines of a stencil (all but the last axis vary).
        digits = np.stack(np.meshgrid(*[np.arange(4)] * (n - 1), indexing="ij"), axis=-1).reshape(-1, n - 1) \
            if n > 1 else np.zeros((1, 0), dtype=np.int64)
        offsets = digits @ grid.strides[: n - 1]
        line_start = np.empty((len(targets), len(offsets)), dtype=np.int32)
        ok = inside.copy()
        for lo in range(0, len(targets), chunk):
            hi = min(len(targets), lo + chunk)
            flat = np.where(inside[lo:hi, None], base_flat[lo:hi, None] + offsets[None, :], -1)
            pos = band.lookup_flat(flat)
            last = np.minimum(pos.astype(np.int64) + 3, len(band) - 1)
            ok[lo:hi] &= np.all((pos >= 0) & (band.flat[last] == flat + 3), axis=1)
            line_start[lo:hi] = pos
        if not np.all(ok):
            bad = np.flatnonzero(~ok)
            raise StencilError(
                f"{name}: the cubic interpolation stencil of {bad.size} of {len(targets)} points is not inside the "
                f"band (first at {targets[bad[0]]}); the points must lie on or near the manifold and the band must "
                f"be at least {required_half_width(n, 1):.2f} grid spacings wide")
        return cls(line_start, frac)

    def nodes(self, targets=None) -> np.ndarray:
        """(Q, 4^n) band positions of all stencil nodes (of the listed targets only, if given)."""
        starts = self.line_start if targets is None else self.line_start[targets]
        return (starts[:, :, None] + np.arange(4, dtype=np.int32)).reshape(len(starts), 4 * starts.shape[1])

    def tag_fallback(self, node_tags, target_tags, min_dot: float = TAG_MIN_DOT) -> "TagFallback":
        """The targets whose stencil holds nodes of another sheet, and their least-squares rows.

        A node belongs to another sheet when its tag's dot product with the target's tag
        is below ``min_dot``. Those targets take the weighted least-squares quadratic over
        the stencil's other nodes
        (:func:`cortexflow.kernels.interpolation.quadratic_fit_weights`): exact for quadratics,
        third order (the cubic is fourth), and no value crosses between sheets.
        """
        node_tags = np.ascontiguousarray(node_tags, dtype=float)
        target_tags = np.ascontiguousarray(target_tags, dtype=float)
        if target_tags.shape != (len(self.line_start), node_tags.shape[1]):
            raise ValueError(f"tag_fallback: target tags must be ({len(self.line_start)}, {node_tags.shape[1]}), "
                             f"got {target_tags.shape}")
        agree = np.empty(len(self.line_start), dtype=bool)
        stencil_tags_agree(self.line_start, node_tags, target_tags, float(min_dot), agree)
        targets = np.flatnonzero(~agree)
        weights = np.empty((len(targets), 4 * self.line_start.shape[1]))
        quadratic_fit_weights(self.line_start, self.frac, targets, node_tags, target_tags, float(min_dot), FIT_WIDTH,
                              weights)
        return TagFallback(targets, self.nodes(targets), weights)

    def apply(self, values: np.ndarray, out: np.ndarray | None = None, fallback: "TagFallback | None" = None):
        """Interpolate band values (N,) or (N, m) at the targets; ``fallback`` rows replace the cubic where given."""
        values = np.ascontiguousarray(values, dtype=float)
        squeeze = values.ndim == 1
        if squeeze:
            values = values[:, None]
        if out is None:
            out = np.empty((len(self.line_start), values.shape[1]))
        kernel = cubic_interpolate_3d if self.frac.shape[1] == 3 else cubic_interpolate
        kernel(values, self.line_start, self.frac, out)
        if fallback is not None and len(fallback.targets):
            apply_rows(values, fallback.targets, fallback.nodes, fallback.weights, out)
        return out[:, 0] if squeeze else out


@dataclass
class TagFallback:
    """Least-squares interpolation rows for the targets whose cubic stencil crosses sheets.

    targets (B,) int64 positions in the plan; nodes (B, 4^n) int32 band positions;
    weights (B, 4^n), zero on the nodes of other sheets (a row of zeros: no node agrees;
    :class:`BandedManifold` refuses those, :meth:`InterpolationPlan.apply` gives NaN there).
    """

    targets: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray


@dataclass
class BandedManifold:
    """A manifold on a narrow band: what the flows run on.

    Parameters
    ----------
    band : Band
    closest : (N, n) array
        Closest point on M of every band node.
    normals : (N, n, k) array
        Gradients of the k level-set functions at the nodes (any non-zero length;
        only their span and Gram determinant enter, as in the paper).
    tags : (N, q) array, optional
        Nodes whose tags have a dot product below ``tag_min_dot`` are never mixed
        by the interpolation or the stencils (for a cortex: the outward normal,
        which separates the two banks of a sulcus).
    name : str
    tag_min_dot : float
        Threshold on the tags' dot product (default 0: normals more than 90
        degrees apart face each other, as the banks of a sulcus do, and belong to
        different sheets; the far side of a tight crown, where the normals turn
        by less, stays in the stencils).

    Notes
    -----
    Data on the band are (N, m) arrays. ``extend`` replaces every node's value
    by the cubic interpolant at its closest point, which makes data constant
    along the normal space (the closest-point extension).
    """

    band: Band
    closest: np.ndarray
    normals: np.ndarray
    tags: np.ndarray | None = None
    name: str = "banded manifold"
    tag_min_dot: float = TAG_MIN_DOT
    _plan: InterpolationPlan = field(init=False, repr=False)

    def __post_init__(self):
        n = self.band.ndim
        N = len(self.band)
        self.closest = np.ascontiguousarray(self.closest, dtype=float)
        self.normals = np.asarray(self.normals, dtype=float)
        if self.normals.ndim == 2:
            self.normals = self.normals[:, :, None]
        self.normals = np.ascontiguousarray(self.normals)
        if self.closest.shape != (N, n):
            raise ValueError(f"BandedManifold: closest must be ({N}, {n}), got {self.closest.shape}")
        if self.normals.shape[:2] != (N, n) or not (1 <= self.normals.shape[2] < n):
            raise ValueError(f"BandedManifold: normals must be ({N}, {n}, k) with 1 <= k < {n}, got {self.normals.shape}")
        for label, arr in (("closest", self.closest), ("normals", self.normals)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"BandedManifold: {label} contains NaN or infinite values")
        if self.tags is not None:
            self.tags = np.ascontiguousarray(self.tags, dtype=float)
            if self.tags.ndim != 2 or self.tags.shape[0] != N:
                raise ValueError(f"BandedManifold: tags must be ({N}, q), got {self.tags.shape}")
        if not (-1.0 <= self.tag_min_dot <= 1.0):
            raise ValueError(f"BandedManifold: tag_min_dot must be in [-1, 1], got {self.tag_min_dot}")
        self._plan = InterpolationPlan.build(self.band, self.closest, "closest points of the band")
        self._cache = {}

    # --- construction -------------------------------------------------------------
    @classmethod
    def from_implicit(cls, manifold: ImplicitManifold, spacing, lower, upper, half_width: float | None = None,
                      hops: int = 2) -> "BandedManifold":
        """Discretise an implicit manifold on the band of nodes within ``half_width`` of it.

        Parameters
        ----------
        manifold : ImplicitManifold
        spacing : float or (n,) array
            Grid spacing (per axis allowed).
        lower, upper : (n,) array
            A box containing the manifold; the grid covers it with a margin.
        half_width : float, optional
            In units of the largest spacing; default: the width that closes the
            stencils of every flow (:func:`required_half_width` with ``hops``).

        Nodes are found by recursive subdivision of grid cells, keeping cells whose
        centre lies within the half-width plus the cell's half-diagonal of M, so
        the work is proportional to the band, never to the grid.
        """
        n = manifold.ndim
        spacing = np.broadcast_to(np.asarray(spacing, dtype=float), (n,))
        width = required_half_width(n, hops) if half_width is None else float(half_width)
        if width < required_half_width(n, 1):
            raise StencilError(f"from_implicit: half_width {width:.2f} h is below the minimum "
                               f"{required_half_width(n, 1):.2f} h that closes the cubic extension and Laplacian")
        reach = width * spacing.max()
        grid = Grid.covering(lower, upper, spacing, margin=reach + 3 * spacing.max())
        flat = _band_nodes(manifold, grid, reach)
        band = Band(grid, flat)
        x = band.points
        cp = manifold.closest_point(x)
        bad = ~np.all(np.isfinite(cp), axis=1) | (np.linalg.norm(x - cp, axis=1) > reach * (1 + 1e-9))
        if np.any(bad):
            band = band.restrict(~bad)
            x, cp = x[~bad], cp[~bad]
        return cls(band, cp, manifold.gradient(x), None, manifold.name)

    # --- data ---------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return self.band.ndim

    @property
    def codim(self) -> int:
        return self.normals.shape[2]

    def __len__(self) -> int:
        return len(self.band)

    def extend(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The closest-point extension E u: every node takes the value at its closest point."""
        return self._plan.apply(u, out, self._extension_fallback())

    def _extension_fallback(self) -> "TagFallback | None":
        """The extension's least-squares rows (cached per threshold: they depend on the geometry alone)."""
        if self.tags is None:
            return None
        key = ("tag fallback", self.tag_min_dot)
        if key not in self._cache:
            self._cache[key] = self._tag_fallback(self._plan, self.tags, self.closest, "closest points of the band")
        return self._cache[key]

    def _tag_fallback(self, plan: InterpolationPlan, target_tags, points, what: str) -> "TagFallback":
        """The plan's least-squares rows; refuses targets with no stencil node on their own sheet."""
        fallback = plan.tag_fallback(self.tags, target_tags, self.tag_min_dot)
        empty = np.flatnonzero(~np.any(fallback.weights != 0, axis=1))
        if len(empty):
            first = np.asarray(points)[fallback.targets[empty[0]]]
            raise StencilError(
                f"{self.name}: {len(empty)} {what} have no node of their own sheet in their interpolation stencil "
                f"(first at {first}; tags with a dot product below {self.tag_min_dot} count as another sheet): "
                "the grid is too coarse for the folds there; use a finer spacing")
        return fallback

    def extend_function(self, f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Band data from a function on M, constant along the normal space: f(closest)."""
        return np.asarray(f(self.closest), dtype=float)

    def sample(self, u: np.ndarray, points, point_tags=None) -> np.ndarray:
        """Cubic interpolation of band data at points on or near M (e.g. mesh vertices)."""
        plan = InterpolationPlan.build(self.band, points, "sample points")
        if self.tags is not None and point_tags is None:
            raise ValueError("sample: this band has tags; pass point_tags (P, q) for the sample points")
        fallback = None if self.tags is None else self._tag_fallback(plan, point_tags, points, "sample points")
        return plan.apply(u, None, fallback)

    def active(self, hops: int) -> np.ndarray:
        """Nodes where a flow with the given stencil reach is evaluated; checks closure once."""
        if hops not in self._cache:
            mask = self.band.has_full_stencil(hops)
            used = np.unique(self._plan.nodes())
            if not np.all(mask[used]):
                missing = used[~mask[used]]
                raise StencilError(
                    f"{self.name}: the band is too thin for a stencil of reach {hops}: {missing.size} nodes used by "
                    f"the closest-point extension lack neighbours (first at {self.band.points[missing[0]]}); "
                    f"build the band with half_width >= {required_half_width(self.ndim, hops):.2f} grid spacings")
            self._cache[hops] = mask
        return self._cache[hops]

    def quadrature_weights(self, width: float = 2.0) -> np.ndarray:
        """Weights w such that sum(w * f) approximates the integral of f over M (paper eq. 2).

        A product of cosine delta functions of half-width ``width`` h in the
        normal-space coordinates r = Q^T (x - cp(x)), times the cell volume.
        """
        key = ("quad", width)
        if key not in self._cache:
            eps = width * self.band.grid.spacing.max()
            q, _ = np.linalg.qr(self.normals)
            r = np.einsum("pnk,pn->pk", q, self.band.points - self.closest)
            delta = np.where(np.abs(r) < eps, (1 + np.cos(np.pi * r / eps)) / (2 * eps), 0.0)
            self._cache[key] = np.prod(delta, axis=1) * np.prod(self.band.grid.spacing)
        return self._cache[key]

    def integrate(self, f: np.ndarray) -> float:
        """Integral over M of band data f (N,) (no BLAS: see ``flows.stepping.spectral_radius``)."""
        return float(np.sum(self.quadrature_weights() * np.asarray(f, dtype=float)))


def _band_nodes(manifold: ImplicitManifold, grid: Grid, reach: float) -> np.ndarray:
    """Flat indices of grid nodes within ``reach`` of M, by recursive cell subdivision."""
    n = grid.ndim
    size = 1 << int(np.ceil(np.log2(max(2, grid.shape.max()))))
    cells = np.zeros((1, n), dtype=np.int64)
    corners = np.stack(np.meshgrid(*[np.arange(2)] * n, indexing="ij"), axis=-1).reshape(-1, n)
    while True:
        lo = cells * size
        centre = grid.origin + (lo + (size - 1) / 2.0) * grid.spacing
        half_diag = 0.5 * (size - 1) * np.linalg.norm(grid.spacing)
        keep = np.all(lo < grid.shape, axis=1)
        cells, centre = cells[keep], centre[keep]
        dist = manifold.distance(centre) if len(centre) else np.zeros(0)
        # Keep cells whose distance is unknown: at worst a few extra candidates.
        cells = cells[~(dist > reach + half_diag + 1e-12)]
        if size == 1:
            return grid.flat_index(cells)
        size //= 2
        cells = (cells[:, None, :] * 2 + corners[None]).reshape(-1, n)
