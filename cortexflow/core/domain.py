"""The contract between a discretised domain and the flows.

A domain is N nodes that carry data (N, m), each attached to a point of a manifold
M in R^n. The flows, the constraints and :func:`cortexflow.regularize` use nothing
else of it, so a new kind of domain implements this and runs every flow (in the
manner of scipy's ``LinearOperator``: a small written contract that subclasses
implement and the base checks). :class:`~cortexflow.core.banded.BandedManifold`
(implicit manifolds on a narrow band) and :class:`~cortexflow.core.graph.GraphDomain`
(graphs z = phi(x) on their parameter grid) are the two kinds shipped.
"""
from __future__ import annotations

import abc
from typing import Callable

import numpy as np

from .interpolation import TAG_MIN_DOT

__all__ = ["Domain"]


class Domain(abc.ABC):
    """Abstract base of the domains flows run on.

    Attributes a subclass provides
    ------------------------------
    name : str
        For messages.
    points : (N, n) array
        Coordinates of the nodes in R^n.
    closest : (N, n) array
        The point of M whose value each node carries (the node itself on graph
        domains); value constraints are evaluated there.
    normals : (N, n, k) array
        Level-set gradients at the nodes (any non-zero length; their span is the
        normal space, their Gram determinant the volume element's factor).
    spacing : (d,) array
        Stencil spacing per grid axis (d = n on a band, n - 1 on a graph's parameter grid).
    neighbors : (N, 2d) int32 array
        Position of the node at ``-e_a`` (column ``2a``) and ``+e_a`` (``2a + 1``), -1 if absent.
    tags : (N, q) array or None
        Which sheet a node belongs to: nodes whose tags have a dot product below
        ``tag_min_dot`` are never mixed by stencils or the extension.
    labels : (N,) int32 array or None
        Which region a node belongs to: nodes with different labels are never mixed
        either (a mask's inside and outside).
    closest_point_laplacian : bool
        Whether the (2d+1)-point Laplacian of extended data is the Laplace-Beltrami
        operator on M (implicit bands: yes; parametrised graphs: no), i.e. whether
        :class:`~cortexflow.flows.Heat` applies.
    bounded_extension : bool
        Whether :meth:`extend` takes ``bounded=True`` (default False: limited runs refused).

    Methods a subclass provides: :meth:`extend`, :meth:`active`,
    :meth:`quadrature_weights`. :meth:`extend_function`, :meth:`integrate` and
    :meth:`validate` come with the base.
    """

    name = "domain"
    tags = None
    labels = None
    tag_min_dot = TAG_MIN_DOT
    closest_point_laplacian = True
    #: whether :meth:`extend` takes ``bounded=True`` (the maximum-principle limiter's extension)
    bounded_extension = False

    @property
    def ndim(self) -> int:
        """Ambient dimension n."""
        return int(self.closest.shape[1])

    @property
    def codim(self) -> int:
        """Number k of level sets."""
        return int(self.normals.shape[2])

    def __len__(self) -> int:
        return int(self.closest.shape[0])

    @abc.abstractmethod
    def extend(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The extension E u: every node takes the value of its point on M (N, m) -> (N, m).

        The maximum-principle limiter (:mod:`cortexflow.flows.limiter`) calls it with
        ``bounded=True``: every value within the range of the data it is interpolated from.
        A domain that cannot bound its extension leaves the keyword out, and limited runs
        on it are refused (:attr:`bounded_extension`)."""

    def bound(self, u: np.ndarray, extended: np.ndarray) -> np.ndarray:
        """The bounded extension of u from its plain one (``extended = E u``, modified and returned): what
        ``extend(u, bounded=True)`` gives, for a caller that needs both. By default extended anew."""
        return self.extend(u, extended, bounded=True)

    def extend_multilinear(self, u: np.ndarray, out: np.ndarray) -> np.ndarray:
        """A cheaper extension of lower order (N, m) -> (N, m), for preconditioners; E itself by default."""
        return self.extend(u, out)

    @abc.abstractmethod
    def active(self, hops: int) -> np.ndarray:
        """(N,) mask of the nodes where a flow with a stencil of reach ``hops`` (1 or 2) is
        evaluated; raises :class:`~cortexflow.core.grid.StencilError` where the domain cannot
        close such a stencil."""

    @abc.abstractmethod
    def quadrature_weights(self) -> np.ndarray:
        """(N,) weights w with sum(w * f) approximating the integral of f over M."""

    def extend_function(self, f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Node data from a function on M: ``f(closest)``."""
        return np.asarray(f(self.closest), dtype=float)

    def integrate(self, f) -> float:
        """Integral over M of node data f (N,) (no BLAS: see ``flows.operator.spectral_radius``)."""
        return float(np.sum(self.quadrature_weights() * np.asarray(f, dtype=float)))

    def validate(self) -> "Domain":
        """Check the attributes against the contract; returns the domain."""
        N, n = np.shape(self.closest)
        d = len(self.spacing)
        checks = (("points", np.shape(self.points), (N, n)), ("normals", np.shape(self.normals)[:2], (N, n)),
                  ("neighbors", np.shape(self.neighbors), (N, 2 * d)))
        for what, got, want in checks:
            if tuple(got) != tuple(want):
                raise ValueError(f"{self.name}: {what} must have shape {want}, got {tuple(got)}")
        if not 1 <= self.codim < n:
            raise ValueError(f"{self.name}: normals must be ({N}, {n}, k) with 1 <= k < {n}, got "
                             f"{np.shape(self.normals)}")
        if self.tags is not None and np.shape(self.tags)[0] != N:
            raise ValueError(f"{self.name}: tags must have {N} rows, got {np.shape(self.tags)}")
        if self.labels is not None and np.shape(self.labels) != (N,):
            raise ValueError(f"{self.name}: labels must have shape ({N},), got {np.shape(self.labels)}")
        return self
