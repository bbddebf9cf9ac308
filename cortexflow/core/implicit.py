"""Implicit manifolds M = {psi_1 = ... = psi_k = 0} in R^n and the built-in shapes.

An :class:`ImplicitManifold` holds the level-set functions (analytic callables or
sampled arrays), their gradients and, where known, the exact closest-point map;
otherwise points are projected onto M by :func:`cortexflow.core.projection.project_onto`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .grid import Grid, as_points
from .projection import project_onto

__all__ = ["ImplicitManifold"]


def _unit(d):
    """Rows of d scaled to unit length; a zero row (no unique closest point) maps to e_0."""
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    e0 = np.zeros(d.shape[1])
    e0[0] = 1.0
    return np.where(norm > 0, d / np.where(norm > 0, norm, 1.0), e0)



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
        x = as_points(x, self.ndim)
        v = np.asarray(self.level_sets(x), dtype=float).reshape(len(x), self.codim)
        return v

    def gradient(self, x, step: float = 1e-6) -> np.ndarray:
        """(P, n, k) gradients of the level sets."""
        x = as_points(x, self.ndim)
        if self.gradients is not None:
            return np.asarray(self.gradients(x), dtype=float).reshape(len(x), self.ndim, self.codim)
        g = np.empty((len(x), self.ndim, self.codim))
        for d in range(self.ndim):
            e = np.zeros(self.ndim)
            e[d] = step
            g[:, d, :] = (self.values(x + e) - self.values(x - e)) / (2 * step)
        return g

    def closest_point(self, x, tol: float = 1e-10, max_iter: int = 40) -> np.ndarray:
        """Closest points on M of (P, n) points: the exact map if given, else
        :func:`cortexflow.core.projection.project_onto` (Gauss-Newton with tangential
        steps). Points whose projection fails (psi undefined there) come back as NaN."""
        x = as_points(x, self.ndim)
        if self.closest_point_map is not None:
            return np.asarray(self.closest_point_map(x), dtype=float)
        return project_onto(self, x, tol, max_iter)

    def distance(self, x) -> np.ndarray:
        """Distance to M; NaN where the projection did not converge."""
        x = as_points(x, self.ndim)
        with np.errstate(invalid="ignore", over="ignore"):
            return np.linalg.norm(x - self.closest_point(x), axis=1)
