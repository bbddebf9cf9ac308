"""Where the cubic closest-point stencils of target points lie in a band, and how they are applied.

An :class:`InterpolationPlan` stores, per target point, the band positions where the
4^(n-1) grid lines of its 4^n-node stencil start and its fractional position in the
central cell; the kernels compute the weights on the fly. Where node tags or labels say
that a stencil holds nodes of another sheet (the opposite bank of a thin fold, another
region), a :class:`TagFallback` holds least-squares rows that never read them, and the
extension kernel takes them in the same pass as the cubic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels.extension import extend, extend_3d, extend_multilinear
from ..kernels.interpolation import quadratic_fit_weights, stencil_tags_agree
from ..kernels.bounded import central_lines, clip_rows_to_cells, clip_to_cells
from .grid import Band, StencilError, as_points

__all__ = ["InterpolationPlan", "TagFallback", "TAG_MIN_DOT", "required_half_width"]

#: Nodes whose tags have a smaller dot product belong to different sheets (90 degrees: banks face each other).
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


@dataclass
class InterpolationPlan:
    """Where the cubic stencils of a set of target points start in a band.

    line_start (Q, 4^(n-1)) int32 and frac (Q, n) float64 feed
    :func:`cortexflow.kernels.extension.extend`; ``nodes`` (Q, 4^n)
    lists the band positions of every stencil node (used for closure checks).
    """

    line_start: np.ndarray
    frac: np.ndarray

    @classmethod
    def build(cls, band: Band, targets, name: str = "targets", chunk: int = 65536) -> "InterpolationPlan":
        """The plan of ``targets`` (Q, n); a :class:`StencilError` if a stencil leaves the band."""
        plan, ok = cls.locate(band, targets, name, chunk)
        if not np.all(ok):
            bad = np.flatnonzero(~ok)
            raise StencilError(
                f"{name}: the cubic interpolation stencil of {bad.size} of {len(ok)} points is not inside the "
                f"band (first at {as_points(targets, band.ndim, name)[bad[0]]}); the points must lie on or near "
                f"the manifold and the band must be at least {required_half_width(band.ndim, 1):.2f} grid "
                "spacings wide")
        return plan

    @classmethod
    def locate(cls, band: Band, targets, name: str = "targets", chunk: int = 65536) -> tuple:
        """The plan of ``targets`` and a mask (Q,) of those whose stencil lies in the band (the plan's
        rows of the others are not to be applied)."""
        grid = band.grid
        n = grid.ndim
        targets = as_points(targets, n, name)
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
        return cls(line_start, frac), ok

    def nodes(self, targets=None) -> np.ndarray:
        """(Q, 4^n) band positions of all stencil nodes (of the listed targets only, if given)."""
        starts = self.line_start if targets is None else self.line_start[targets]
        return (starts[:, :, None] + np.arange(4, dtype=np.int32)).reshape(len(starts), 4 * starts.shape[1])

    def tag_fallback(self, node_tags, target_tags, min_dot: float = TAG_MIN_DOT, node_labels=None,
                     target_labels=None) -> "TagFallback":
        """The targets whose stencil holds nodes of another sheet, and their least-squares rows.

        A node belongs to another sheet when its tag's dot product with the target's tag
        is below ``min_dot``, or when its label differs from the target's (labels: int
        arrays, both given or both None; tags may then have zero columns). Those targets
        take the weighted least-squares quadratic over the stencil's other nodes
        (:func:`cortexflow.kernels.interpolation.quadratic_fit_weights`): exact for quadratics,
        third order (the cubic is fourth), and no value crosses between sheets.
        """
        n_targets = len(self.line_start)
        node_tags = np.ascontiguousarray(node_tags, dtype=float)
        target_tags = np.ascontiguousarray(target_tags, dtype=float)
        if target_tags.shape != (n_targets, node_tags.shape[1]):
            raise ValueError(f"tag_fallback: target tags must be ({n_targets}, {node_tags.shape[1]}), "
                             f"got {target_tags.shape}")
        if (node_labels is None) != (target_labels is None):
            raise ValueError("tag_fallback: give labels for both the nodes and the targets, or for neither")
        if node_labels is None:
            node_labels = target_labels = np.zeros(0, dtype=np.int32)
        else:
            node_labels = np.ascontiguousarray(node_labels, dtype=np.int32)
            target_labels = np.ascontiguousarray(target_labels, dtype=np.int32)
            if target_labels.shape != (n_targets,):
                raise ValueError(f"tag_fallback: target labels must be ({n_targets},), got {target_labels.shape}")
        agree = np.empty(n_targets, dtype=bool)
        stencil_tags_agree(self.line_start, node_tags, target_tags, node_labels, target_labels, float(min_dot), agree)
        targets = np.flatnonzero(~agree)
        weights = np.empty((len(targets), 4 * self.line_start.shape[1]))
        quadratic_fit_weights(self.line_start, self.frac, targets, node_tags, target_tags, node_labels, target_labels,
                              float(min_dot), FIT_WIDTH, weights)
        rows = np.full(n_targets, -1, dtype=np.int32)
        rows[targets] = np.arange(len(targets), dtype=np.int32)
        return TagFallback(targets, self.nodes(targets), weights, rows)

    def apply(self, values: np.ndarray, out: np.ndarray | None = None, fallback: "TagFallback | None" = None,
              bounded: bool = False):
        """Interpolate band values (N,) or (N, m) at the targets; ``fallback`` rows replace the cubic where given.

        ``bounded``: every value is then clipped to the range of the data over the grid cell
        that contains its point (a fallback row: over its nodes of the same sheet in that
        cell, or in the stencil if the cell has none), so that no value leaves the data's
        range (:mod:`cortexflow.kernels.bounded`).
        """
        values = np.ascontiguousarray(values, dtype=float)
        squeeze = values.ndim == 1
        if squeeze:
            values = values[:, None]
        if out is None:
            out = np.empty((len(self.line_start), values.shape[1]))
        kernel = extend_3d if self.frac.shape[1] == 3 else extend
        kernel(values, self.line_start, self.frac, *_kernel_rows(fallback), out)
        if bounded:
            self._bound(values, fallback, out)
        return out[:, 0] if squeeze else out

    def bound(self, values: np.ndarray, interpolated: np.ndarray, fallback: "TagFallback | None" = None):
        """``apply(values, bounded=True)`` from ``interpolated = apply(values)`` (clipped in place, returned)."""
        values = np.ascontiguousarray(values, dtype=float)
        if values.ndim == 1:
            self._bound(values[:, None], fallback, interpolated[:, None])
        else:
            self._bound(values, fallback, interpolated)
        return interpolated

    def apply_multilinear(self, values: np.ndarray, out: np.ndarray, fallback: "TagFallback | None" = None):
        """(N, m) band values interpolated multilinearly over each target's central cell (a fallback
        row where given): second order and an eighth of the cubic's reads in 3-D, for preconditioners."""
        values = np.ascontiguousarray(values, dtype=float)
        extend_multilinear(values, self.line_start, self.frac, central_lines(self.frac.shape[1]),
                           *_kernel_rows(fallback), out)
        return out

    def _bound(self, values, fallback, out):
        lines = central_lines(self.frac.shape[1])
        skip = np.zeros(len(self.line_start), dtype=np.bool_)
        if fallback is not None and len(fallback.targets):
            skip[fallback.targets] = True
            # the central cell's positions in a row of 4^n stencil nodes (digits 1, 2 on every axis)
            cell = (4 * lines[:, None] + np.arange(1, 3)).reshape(-1)
            clip_rows_to_cells(values, fallback.targets, fallback.nodes, fallback.weights, cell, out)
        clip_to_cells(values, self.line_start, lines, skip, out)


_NO_ROWS = np.zeros(0, dtype=np.int32)
_NO_WEIGHTS = np.zeros((0, 0))


def _kernel_rows(fallback: "TagFallback | None"):
    """The extension kernels' (rows, weights): the fallback's, or none when it has no targets."""
    if fallback is not None and len(fallback.targets):
        return fallback.rows, fallback.weights
    return _NO_ROWS, _NO_WEIGHTS


@dataclass
class TagFallback:
    """Least-squares interpolation rows for the targets whose cubic stencil crosses sheets.

    targets (B,) int64 positions in the plan; nodes (B, 4^n) int32 band positions;
    weights (B, 4^n), zero on the nodes of other sheets (a row of zeros: no node agrees;
    :class:`BandedManifold` refuses those, :meth:`InterpolationPlan.apply` gives NaN there);
    rows (Q,) int32: each plan target's row, -1 where it takes the cubic.
    """

    targets: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    rows: np.ndarray
