"""A manifold on a narrow band of grid nodes: what the flows run on.

:class:`BandedManifold` holds, per band node, the closest point on M, the
level-set gradients, optional tags (which sheet a node belongs to) and labels
(which region), and the
cubic closest-point extension that keeps data constant along the normal space.
It implements the :class:`cortexflow.core.domain.Domain` contract.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .domain import Domain
from .grid import Band, Grid, StencilError, nodes_near
from .implicit import ImplicitManifold
from .interpolation import TAG_MIN_DOT, InterpolationPlan, TagFallback, required_half_width

__all__ = ["BandedManifold", "TAG_MIN_DOT", "required_half_width"]


@dataclass(eq=False)
class BandedManifold(Domain):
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
    labels : (N,) int array, optional
        Nodes with different labels are never mixed either (regions that must not
        exchange values, such as a mask): the same cut faces, one-sided gradients and
        least-squares extension as for tags that disagree.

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
    labels: np.ndarray | None = None
    _plan: InterpolationPlan = field(init=False, repr=False)
    bounded_extension = True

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
            raise ValueError(f"BandedManifold: normals must be ({N}, {n}, k) with 1 <= k < {n}, "
                             f"got {self.normals.shape}")
        for label, arr in (("closest", self.closest), ("normals", self.normals)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"BandedManifold: {label} contains NaN or infinite values")
        if self.tags is not None:
            self.tags = np.ascontiguousarray(self.tags, dtype=float)
            if self.tags.ndim != 2 or self.tags.shape[0] != N:
                raise ValueError(f"BandedManifold: tags must be ({N}, q), got {self.tags.shape}")
        if self.labels is not None:
            labels = np.asarray(self.labels)
            if labels.shape != (N,) or not np.issubdtype(labels.dtype, np.integer):
                raise ValueError(f"BandedManifold: labels must be an integer array of shape ({N},), "
                                 f"got {labels.dtype} {labels.shape}")
            if labels.size and (labels.min() < np.iinfo(np.int32).min or labels.max() > np.iinfo(np.int32).max):
                raise ValueError("BandedManifold: labels must fit in 32-bit integers")
            self.labels = np.ascontiguousarray(labels, dtype=np.int32)
        if not (-1.0 <= self.tag_min_dot <= 1.0):
            raise ValueError(f"BandedManifold: tag_min_dot must be in [-1, 1], got {self.tag_min_dot}")
        self._plan = InterpolationPlan.build(self.band, self.closest, "closest points of the band")
        self._cache = {}

    # --- saving ---------------------------------------------------------------------
    def to_arrays(self) -> dict:
        """Everything that defines the banded manifold, as plain arrays (see :meth:`from_arrays`)."""
        grid = self.band.grid
        out = {"origin": grid.origin, "spacing": grid.spacing, "shape": grid.shape, "flat": self.band.flat,
               "closest": self.closest, "normals": self.normals, "name": np.str_(self.name),
               "tag_min_dot": np.float64(self.tag_min_dot)}
        if self.tags is not None:
            out["tags"] = self.tags
        if self.labels is not None:
            out["labels"] = self.labels
        return out

    @classmethod
    def from_arrays(cls, arrays) -> "BandedManifold":
        """The banded manifold :meth:`to_arrays` saved (arrays from a dict or an ``.npz``)."""
        band = Band(Grid(arrays["origin"], arrays["spacing"], arrays["shape"]), arrays["flat"])
        return cls(band, arrays["closest"], arrays["normals"], arrays["tags"] if "tags" in arrays else None,
                   str(arrays["name"]), float(arrays["tag_min_dot"]),
                   arrays["labels"] if "labels" in arrays else None)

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

        Nodes are found by coarse-to-fine pruning of grid cells
        (:func:`cortexflow.core.grid.nodes_near`), so the work is proportional to
        the band, never to the grid.
        """
        n = manifold.ndim
        spacing = np.broadcast_to(np.asarray(spacing, dtype=float), (n,))
        width = required_half_width(n, hops) if half_width is None else float(half_width)
        if width < required_half_width(n, 1):
            raise StencilError(f"from_implicit: half_width {width:.2f} h is below the minimum "
                               f"{required_half_width(n, 1):.2f} h that closes the cubic extension and Laplacian")
        reach = width * spacing.max()
        grid = Grid.covering(lower, upper, spacing, margin=reach + 3 * spacing.max())
        band = Band(grid, grid.flat_index(nodes_near(grid, manifold.distance, reach)))
        x = band.points
        cp = manifold.closest_point(x)
        with np.errstate(invalid="ignore"):
            keep = np.all(np.isfinite(cp), axis=1) & (np.linalg.norm(x - cp, axis=1) <= reach * (1 + 1e-9))
        if not np.all(keep):
            band = band.restrict(keep)
            x, cp = x[keep], cp[keep]
        return cls(band, cp, manifold.gradient(x), None, manifold.name)

    # --- the Domain contract ---------------------------------------------------------
    @property
    def points(self) -> np.ndarray:
        """(N, n) coordinates of the band nodes."""
        return self.band.points

    @property
    def spacing(self) -> np.ndarray:
        return self.band.grid.spacing

    @property
    def neighbors(self) -> np.ndarray:
        return self.band.neighbors

    @property
    def plan(self) -> InterpolationPlan:
        """The extension's interpolation plan (the stencils of the closest points)."""
        return self._plan

    def extend(self, u: np.ndarray, out: np.ndarray | None = None, bounded: bool = False) -> np.ndarray:
        """The closest-point extension E u: every node takes the value at its closest point.

        ``bounded``: clipped to the data's range over the cell of each closest point (the
        bounded extension of the maximum-principle limiter, :mod:`cortexflow.flows.limiter`).
        """
        return self._plan.apply(u, out, self._extension_fallback(), bounded)

    def bound(self, u: np.ndarray, extended: np.ndarray) -> np.ndarray:
        """The bounded extension from the plain one: its clip alone (the same bits as ``extend(u, bounded=True)``)."""
        return self._plan.bound(u, extended, self._extension_fallback())

    def extend_multilinear(self, u: np.ndarray, out: np.ndarray) -> np.ndarray:
        """A second-order extension of (N, m) band values, multilinear over the cell of each closest point
        (least-squares rows where the cubic takes them), for preconditioners
        (:class:`~cortexflow.flows.semi_implicit.LaggedDiffusivity`)."""
        return self._plan.apply_multilinear(u, out, self._extension_fallback())

    def _extension_fallback(self) -> "TagFallback | None":
        """The extension's least-squares rows (cached per threshold: they depend on the geometry alone)."""
        if self.tags is None and self.labels is None:
            return None
        key = ("tag fallback", self.tag_min_dot)
        if key not in self._cache:
            self._cache[key] = self._tag_fallback(self._plan, self._node_tags(), self.labels, self.closest,
                                                  "closest points of the band")
        return self._cache[key]

    def _node_tags(self) -> np.ndarray:
        """The tags, or (N, 0) where there are none (the kernels' "no tags")."""
        return self.tags if self.tags is not None else np.zeros((len(self), 0))

    def _tag_fallback(self, plan: InterpolationPlan, target_tags, target_labels, points, what: str) -> "TagFallback":
        """The plan's least-squares rows; refuses targets with no stencil node on their own sheet."""
        fallback = plan.tag_fallback(self._node_tags(), target_tags, self.tag_min_dot, self.labels, target_labels)
        empty = np.flatnonzero(~np.any(fallback.weights != 0, axis=1))
        if len(empty):
            first = np.asarray(points)[fallback.targets[empty[0]]]
            raise StencilError(
                f"{self.name}: {len(empty)} {what} have no node of their own sheet in their interpolation stencil "
                f"(first at {first}; tags with a dot product below {self.tag_min_dot} count as another sheet): "
                "the grid is too coarse for the folds there; use a finer spacing")
        return fallback

    def sheet_sampler(self, points, owners) -> tuple:
        """Interpolation at points that lie on the sheets of band nodes: point j takes the tags and label
        of node ``owners[j]``, so that its value never comes from another sheet.

        Returns the plan, its least-squares rows (None without tags and labels) and a mask of the points
        it can serve: their stencil lies in the band and holds a node of their owner's sheet.
        """
        plan, usable = InterpolationPlan.locate(self.band, points, "points on the band's sheets")
        plan.line_start[~usable] = 0  # a stencil in the band, so that every row can be read
        if self.tags is None and self.labels is None:
            return plan, None, usable
        owners = np.asarray(owners)
        labels = None if self.labels is None else self.labels[owners]
        fallback = plan.tag_fallback(self._node_tags(), self._node_tags()[owners], self.tag_min_dot,
                                     self.labels, labels)
        usable[fallback.targets[~np.any(fallback.weights != 0, axis=1)]] = False
        return plan, fallback, usable

    def sample(self, u: np.ndarray, points, point_tags=None, point_labels=None,
               bounded: bool = False) -> np.ndarray:
        """Cubic interpolation of band data at points on or near M (e.g. mesh vertices).

        With tags (labels) on the band, the points' own tags (labels) say which sheet each
        point is on. ``bounded`` clips every value to the data's range over the cell of its point.
        """
        plan = InterpolationPlan.build(self.band, points, "sample points")
        if self.tags is not None and point_tags is None:
            raise ValueError("sample: this band has tags; pass point_tags (P, q) for the sample points")
        if self.labels is not None and point_labels is None:
            raise ValueError("sample: this band has labels; pass point_labels (P,) for the sample points")
        if self.tags is None and self.labels is None:
            return plan.apply(u, None, None, bounded)
        tags = point_tags if self.tags is not None else np.zeros((len(plan.line_start), 0))
        fallback = self._tag_fallback(plan, tags, point_labels, points, "sample points")
        return plan.apply(u, None, fallback, bounded)

    def active(self, hops: int) -> np.ndarray:
        """Nodes where a flow with the given stencil reach is evaluated; checks closure once."""
        if hops not in self._cache:
            mask = self.band.has_full_stencil(hops)
            used = np.zeros(mask.shape, bool)  # a scatter: np.unique of 64 entries per node took seconds
            used[self._plan.nodes()] = True
            missing = np.flatnonzero(used & ~mask)
            if missing.size:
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
