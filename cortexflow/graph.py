"""Explicit domains: the surface x_{d+1} = phi(x_1, ..., x_d) over a parameter grid.

The paper's side remark in section 3.2: for a surface given as a graph, the
implicit function is ``psi = x_{d+1} - phi(x)``, its gradient ``(-grad phi, 1)``,
and the flows are the same as on an implicit surface "only that the divergence
operator is on the (x, y) coordinates". A :class:`GraphDomain` does exactly that:
data live on the d-dimensional parameter grid, the projection and volume element
come from ``(-grad phi, 1)`` at every node, and the face-flux stencils of the
implicit flows run over the d parameter axes. No band and no extension are needed.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .grid import Grid

__all__ = ["GraphDomain"]


class _ParameterGrid:
    """The parameter grid in the role a Band plays for implicit domains (all nodes, neighbour table)."""

    def __init__(self, grid: Grid, periodic: bool):
        self.grid = grid
        count = int(np.prod(grid.shape))
        self.index = grid.multi_index(np.arange(count))
        n = grid.ndim
        table = np.empty((count, 2 * n), dtype=np.int32)
        for d in range(n):
            for side, step in ((0, -1), (1, 1)):
                moved = self.index.copy()
                moved[:, d] += step
                if periodic:
                    moved[:, d] %= grid.shape[d]
                ok = (moved[:, d] >= 0) & (moved[:, d] < grid.shape[d])
                table[:, 2 * d + side] = np.where(ok, grid.flat_index(np.where(ok[:, None], moved, 0)), -1)
        self.neighbors = table

    def __len__(self):
        return len(self.index)

    @property
    def points(self):
        return self.grid.coordinates(self.index)


class GraphDomain:
    """The surface x_{d+1} = phi(x) over a regular d-dimensional parameter grid.

    Parameters
    ----------
    grid : Grid
        The parameter grid (d axes, per-axis spacing allowed).
    phi : callable
        ``phi(x)`` for (P, d) parameter points, returning (P,) heights.
    gradient : callable, optional
        ``gradient(x)`` -> (P, d); central differences of ``phi`` if omitted.
    periodic : bool
        Periodic parameter grid (default). Otherwise nodes on the boundary keep
        their values (the flows run on the interior).

    Notes
    -----
    Data are (N, m) arrays over the grid's nodes in C order. Use with
    :func:`cortexflow.regularize` and the projected flows (:class:`Beltrami`,
    :class:`PHarmonic`, ...); :class:`Heat` is the closest-point fast path of
    implicit domains and does not apply here (use :func:`Isotropic`).
    """

    parametric = True

    def __init__(self, grid: Grid, phi: Callable[[np.ndarray], np.ndarray],
                 gradient: Callable[[np.ndarray], np.ndarray] | None = None, periodic: bool = True,
                 name: str = "graph domain"):
        self.band = _ParameterGrid(grid, periodic)
        self.name = name
        self.periodic = periodic
        self.tags = None
        x = self.band.points
        d = grid.ndim
        if gradient is None:
            step = 1e-6 * float(np.max(grid.spacing))
            grad = np.empty((len(x), d))
            for a in range(d):
                e = np.zeros(d)
                e[a] = step
                grad[:, a] = (np.asarray(phi(x + e), float) - np.asarray(phi(x - e), float)) / (2 * step)
        else:
            grad = np.asarray(gradient(x), dtype=float).reshape(len(x), d)
        height = np.asarray(phi(x), dtype=float).reshape(len(x))
        if not (np.all(np.isfinite(grad)) and np.all(np.isfinite(height))):
            raise ValueError(f"GraphDomain: phi or its gradient is not finite on the parameter grid ({name})")
        self.height = height
        self.normals = np.concatenate([-grad, np.ones((len(x), 1))], axis=1)[:, :, None].copy()
        self.area_element = np.sqrt(1.0 + np.sum(grad ** 2, axis=1))
        self._cache = {}

    @property
    def ndim(self) -> int:
        """Ambient dimension d + 1."""
        return self.band.grid.ndim + 1

    @property
    def codim(self) -> int:
        return 1

    def __len__(self) -> int:
        return len(self.band)

    @property
    def points(self) -> np.ndarray:
        """(N, d + 1) points of the surface."""
        return np.concatenate([self.band.points, self.height[:, None]], axis=1)

    def active(self, hops: int) -> np.ndarray:
        key = ("active", hops)
        if key not in self._cache:
            nb = self.band.neighbors
            mask = np.all(nb >= 0, axis=1)
            if hops == 2:
                second = nb[np.maximum(nb, 0)]
                mask &= np.all(second.reshape(len(nb), -1) >= 0, axis=1)
            self._cache[key] = mask
        return self._cache[key]

    def extend(self, u, out=None):
        """Identity: data on a parametrised surface need no normal extension."""
        u = np.asarray(u, dtype=float)
        if out is None:
            return u.copy()
        out[...] = u
        return out

    def extend_function(self, f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Data from a function of the surface points (N, d + 1)."""
        return np.asarray(f(self.points), dtype=float)

    def integrate(self, f) -> float:
        """Integral over the surface: sum of f sqrt(1 + |grad phi|^2) times the cell volume."""
        return float(np.sum(np.asarray(f, float) * self.area_element) * np.prod(self.band.grid.spacing))
