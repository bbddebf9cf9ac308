"""Regular grids in R^n and narrow bands on them.

A :class:`Grid` is an origin, a per-axis spacing and a shape. A :class:`Band` is a
subset of its nodes stored as a sorted array of flat (C-order) indices, with a
neighbour table; nothing here allocates an array the size of the grid, so a band
in R^4 costs memory and time proportional to its number of points.

Nothing in this module knows about meshes, manifolds or EEG.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Grid", "Band", "StencilError", "as_points", "neighbor_table", "full_stencil_mask", "nodes_near"]


class StencilError(ValueError):
    """A band is too thin for the stencil or interpolation asked of it."""


def as_points(x, ndim: int, name: str = "points") -> np.ndarray:
    """Float (P, n) points (a single point (n,) becomes (1, n)), or ValueError naming the shape."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1 and x.size == ndim:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != ndim:
        raise ValueError(f"{name}: expected an array of shape (P, {ndim}), got {x.shape}")
    return x


@dataclass(frozen=True)
class Grid:
    """A regular grid ``x = origin + index * spacing`` with ``0 <= index < shape``.

    Parameters
    ----------
    origin : (n,) array_like
        Coordinates of node ``(0, ..., 0)``.
    spacing : float or (n,) array_like
        Distance between nodes along each axis (per-axis spacing allowed).
    shape : (n,) array_like of int
        Number of nodes along each axis.
    """

    origin: np.ndarray
    spacing: np.ndarray
    shape: np.ndarray

    def __init__(self, origin, spacing, shape):
        origin = np.asarray(origin, dtype=float).reshape(-1)
        n = origin.size
        spacing = np.broadcast_to(np.asarray(spacing, dtype=float), (n,)).copy()
        shape = np.asarray(shape, dtype=np.int64).reshape(-1)
        if n < 1 or shape.size != n:
            raise ValueError(f"Grid: origin has {n} coordinates but shape has {shape.size}; "
                             "expected equal lengths >= 1")
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"Grid: origin must be finite, got {origin}")
        if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise ValueError(f"Grid: spacing must be finite and > 0 on every axis, got {spacing}")
        if np.any(shape < 1):
            raise ValueError(f"Grid: shape must be >= 1 on every axis, got {shape}")
        if np.prod(shape.astype(float)) >= 2.0**62:
            raise ValueError(f"Grid: shape {tuple(shape)} has too many nodes for 64-bit flat indices")
        for name, value in (("origin", origin), ("spacing", spacing), ("shape", shape)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def covering(cls, lower, upper, spacing, margin=0.0):
        """The grid of given spacing whose nodes cover the box ``[lower - margin, upper + margin]``.

        The origin is snapped to a multiple of the spacing so that grids built for
        nearby boxes share nodes.
        """
        lower = np.asarray(lower, dtype=float).reshape(-1) - margin
        upper = np.asarray(upper, dtype=float).reshape(-1) + margin
        spacing = np.broadcast_to(np.asarray(spacing, dtype=float), lower.shape)
        if np.any(upper < lower):
            raise ValueError(f"Grid.covering: upper {upper} is below lower {lower}")
        first = np.floor(lower / spacing)
        last = np.ceil(upper / spacing)
        return cls(first * spacing, spacing, (last - first).astype(np.int64) + 1)

    @property
    def ndim(self) -> int:
        return int(self.origin.size)

    @property
    def strides(self) -> np.ndarray:
        """Flat-index step of one node along each axis (C order: last axis fastest)."""
        return np.concatenate([np.cumprod(self.shape[::-1])[::-1][1:], [1]]).astype(np.int64)

    def flat_index(self, index) -> np.ndarray:
        """Flat indices of (N, n) multi-indices (no bounds check)."""
        return np.asarray(index, dtype=np.int64) @ self.strides

    def multi_index(self, flat) -> np.ndarray:
        """(N, n) multi-indices of flat indices."""
        flat = np.asarray(flat, dtype=np.int64)
        return np.stack(np.unravel_index(flat, tuple(self.shape)), axis=-1).astype(np.int64)

    def coordinates(self, index) -> np.ndarray:
        """Coordinates of (N, n) multi-indices."""
        return self.origin + np.asarray(index, dtype=float) * self.spacing

    def contains(self, index) -> np.ndarray:
        index = np.asarray(index)
        return np.all((index >= 0) & (index < self.shape), axis=-1)


class Band:
    """A set of grid nodes with neighbour tables.

    Parameters
    ----------
    grid : Grid
    flat : (N,) array_like of int
        Flat indices of the band's nodes; sorted and de-duplicated here.

    Attributes
    ----------
    flat : (N,) int64
        Sorted flat indices.
    index : (N, n) int64
        Multi-indices of the nodes.
    neighbors : (N, 2n) int32
        Band position of the node at ``-e_d`` (column ``2d``) and ``+e_d`` (column
        ``2d + 1``), or -1 where that node is not in the band.
    """

    def __init__(self, grid: Grid, flat):
        flat = np.unique(np.asarray(flat, dtype=np.int64).reshape(-1))
        if flat.size == 0:
            raise ValueError("Band: no grid nodes selected (the band is empty); check the spacing and half-width")
        if flat[0] < 0 or flat[-1] >= np.prod(grid.shape):
            raise ValueError("Band: flat indices fall outside the grid")
        if flat.size >= 2**31 - 1:
            raise ValueError(f"Band: {flat.size} points exceed the 32-bit neighbour tables")
        self.grid = grid
        self.flat = flat
        self.index = grid.multi_index(flat)
        self.neighbors = neighbor_table(grid, self.index, self.flat, self.lookup_flat)

    def __len__(self) -> int:
        return int(self.flat.size)

    def __repr__(self) -> str:
        return f"Band({len(self)} points, ndim={self.grid.ndim}, spacing={tuple(self.grid.spacing)})"

    @property
    def ndim(self) -> int:
        return self.grid.ndim

    @property
    def points(self) -> np.ndarray:
        """(N, n) coordinates of the band's nodes."""
        return self.grid.coordinates(self.index)

    def lookup_flat(self, flat) -> np.ndarray:
        """Band positions of flat indices, -1 where absent (negative input counts as absent)."""
        flat = np.asarray(flat, dtype=np.int64)
        pos = np.searchsorted(self.flat, flat)
        pos_clipped = np.minimum(pos, self.flat.size - 1)
        hit = (flat >= 0) & (self.flat[pos_clipped] == flat)
        return np.where(hit, pos_clipped, -1).astype(np.int32)

    def has_full_stencil(self, hops: int = 1) -> np.ndarray:
        """Mask of points whose stencil lies in the band (see :func:`full_stencil_mask`)."""
        return full_stencil_mask(self.neighbors, hops)

    def restrict(self, mask) -> "Band":
        """The sub-band of points where ``mask`` is true."""
        return Band(self.grid, self.flat[np.asarray(mask, dtype=bool)])


def neighbor_table(grid: Grid, index, flat, locate, periodic: bool = False) -> np.ndarray:
    """(N, 2n) int32 positions of the axis neighbours of N nodes, -1 where absent.

    Column ``2d`` holds the node at ``-e_d``, ``2d + 1`` the node at ``+e_d``.
    ``index`` (N, n) and ``flat`` (N,) are the nodes' multi- and flat indices;
    ``locate(flat)`` maps flat indices to positions (-1 where absent, and for -1).
    With ``periodic`` the grid wraps around on every axis.
    """
    index = np.asarray(index, dtype=np.int64)
    n = grid.ndim
    table = np.empty((len(index), 2 * n), dtype=np.int32)
    for d in range(n):
        for side, step in ((0, -1), (1, 1)):
            moved = index[:, d] + step
            if periodic:
                moved %= grid.shape[d]
            ok = (moved >= 0) & (moved < grid.shape[d])
            target = np.where(ok, flat + (moved - index[:, d]) * grid.strides[d], -1)
            table[:, 2 * d + side] = locate(target)
    return table


def full_stencil_mask(neighbors, hops: int = 1) -> np.ndarray:
    """Mask of nodes whose stencil is complete in a neighbour table (N, 2n).

    ``hops=1``: the 2n axis neighbours (the (2n+1)-point Laplacian).
    ``hops=2``: also the nodes ``x + e_d +- e_d'`` (d != d'), needed by face
    fluxes with tangential derivatives (the projected flows).
    """
    nb = np.asarray(neighbors)
    full = np.all(nb >= 0, axis=1)
    if hops == 1:
        return full
    if hops != 2:
        raise ValueError(f"full_stencil_mask: hops must be 1 or 2, got {hops}")
    n = nb.shape[1] // 2
    ok = full.copy()
    for d in range(n):
        for side in (0, 1):
            other = nb[:, 2 * d + side]
            for dd in range(n):
                if dd == d:
                    continue
                for s2 in (0, 1):
                    second = np.where(other >= 0, nb[np.maximum(other, 0), 2 * dd + s2], -1)
                    ok &= second >= 0
    return ok


def nodes_near(grid: Grid, distance, reach: float) -> np.ndarray:
    """(M, n) multi-indices of candidate nodes within ``reach`` of a set, by coarse-to-fine pruning.

    ``distance(points)`` (P, n) -> (P,) is the distance to the set (NaN where unknown:
    such cells are kept). Cells of 2^L nodes are dropped when their centre is farther
    than ``reach`` plus the cell's half-diagonal, so the work is proportional to the
    nodes near the set, never to the grid. The result is a superset of the nodes
    within ``reach``: callers evaluate their exact distance on it.
    """
    n = grid.ndim
    size = 1 << int(np.ceil(np.log2(max(2, grid.shape.max()))))
    cells = np.zeros((1, n), dtype=np.int64)
    corners = np.stack(np.meshgrid(*[np.arange(2)] * n, indexing="ij"), axis=-1).reshape(-1, n)
    while size > 1:
        cells = cells[np.all(cells * size < grid.shape, axis=1)]
        centre = grid.origin + (cells * size + (size - 1) / 2.0) * grid.spacing
        dist = np.asarray(distance(centre), dtype=float) if len(centre) else np.zeros(0)
        half_diag = 0.5 * (size - 1) * np.linalg.norm(grid.spacing)
        cells = cells[~(dist > reach + half_diag + 1e-12 * max(reach, 1.0))]
        size //= 2
        cells = (cells[:, None, :] * 2 + corners[None]).reshape(-1, n)
    return cells[np.all(cells < grid.shape, axis=1)]
