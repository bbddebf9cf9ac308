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

from .domain import Domain
from .grid import Grid, full_stencil_mask, neighbor_table

__all__ = ["GraphDomain"]


class GraphDomain(Domain):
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
    Data are (N, m) arrays over the grid's nodes in C order; every node lies on the
    surface, so ``closest`` is ``points`` and the extension is the identity. Use with
    :func:`cortexflow.regularize` and the projected flows (:class:`Beltrami`,
    :class:`PHarmonic`, ...); :class:`Heat` is the closest-point fast path of
    implicit domains and does not apply here (use :class:`Isotropic`).
    """

    closest_point_laplacian = False
    bounded_extension = True

    def __init__(self, grid: Grid, phi: Callable[[np.ndarray], np.ndarray],
                 gradient: Callable[[np.ndarray], np.ndarray] | None = None, periodic: bool = True,
                 name: str = "graph domain"):
        self.grid = grid
        self.name = name
        self.periodic = periodic
        count = int(np.prod(grid.shape))
        flat = np.arange(count, dtype=np.int64)
        index = grid.multi_index(flat)
        self.neighbors = neighbor_table(grid, index, flat, lambda f: np.where(f >= 0, f, -1).astype(np.int32),
                                        periodic)
        x = grid.coordinates(index)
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
        self.points = np.concatenate([x, height[:, None]], axis=1)
        self.normals = np.concatenate([-grad, np.ones((len(x), 1))], axis=1)[:, :, None].copy()
        self.area_element = np.sqrt(1.0 + np.sum(grad ** 2, axis=1))
        self._active = {}

    @property
    def closest(self) -> np.ndarray:
        """The nodes themselves: they lie on the surface."""
        return self.points

    @property
    def spacing(self) -> np.ndarray:
        return self.grid.spacing

    def active(self, hops: int) -> np.ndarray:
        if hops not in self._active:
            self._active[hops] = full_stencil_mask(self.neighbors, hops)
        return self._active[hops]

    def extend(self, u, out=None, bounded: bool = False):
        """Identity: data on a parametrised surface need no normal extension (and are their own bound)."""
        u = np.asarray(u, dtype=float)
        if out is None:
            return u.copy()
        out[...] = u
        return out

    def quadrature_weights(self) -> np.ndarray:
        """sqrt(1 + |grad phi|^2) times the parameter cell's volume."""
        return self.area_element * np.prod(self.grid.spacing)
