"""Constraints on the values of a map: the target manifold of paper section 4.

The values u(x) in R^m of a map on M are asked to satisfy l equations
h(x, u) = 0 at every point x of M: tangent to M, of unit length, on a sphere,
given coordinates w = f(x), or any user equations with their Jacobian
C = dh/du (l x m). A flow runs constrained by the gradient projection method of
Rosen (paper eqs. 4, 18, 20):

1. the unconstrained velocity v of the flow is projected onto the tangent space
   of the target at (x, u), v <- P_C v = v - C^T (C C^T)^-1 C v, with an
   orthonormal basis of the rows of C built by Gram-Schmidt (paper section 5);
2. after every step, Newton-Raphson pulls the values back onto the target:
   u <- u - C^T (C C^T)^-1 h(x, u) (the minimum-norm Newton step), until
   max |h| <= tol.

Constraints are evaluated at the closest points on M of the band nodes (and the
domain normals there), so, like the data, they are constant along the normal
space. :func:`cortexflow.regularize` calls :meth:`Constraint.project_velocity`
after every velocity evaluation and :meth:`Constraint.reproject` after every
step; :meth:`Constraint.project` does the same on plain arrays (mesh vertices).

Examples
--------
>>> from cortexflow import BandedManifold, ImplicitManifold, Heat, regularize
>>> bm = BandedManifold.from_implicit(ImplicitManifold.sphere(), 0.2, [-1, -1, -1], [1, 1, 1])
>>> u0 = bm.extend_function(lambda p: p)                 # the identity map of S^2
>>> res = regularize(bm, u0, Heat(), 0.05, constraint=UnitNorm())
>>> bool(res.residuals.max() <= 1e-10)
True
"""
from __future__ import annotations

import warnings
from typing import Callable, Sequence

import numpy as np

from ..utils import Registry

__all__ = ["Constraint", "ConstraintError", "Tangent", "Sphere", "UnitNorm", "Explicit", "Implicit", "Combined",
           "CONSTRAINTS", "constraint_from_names", "orthonormal_rows"]

#: Newton reprojection stops at this max |h| (absolute, in the constraint's units).
TOLERANCE = 1e-12


class ConstraintError(ValueError):
    """Values or Jacobians a constraint cannot work with (shape, zero vectors, dependent rows)."""


def _first(points, mask):
    return points[np.flatnonzero(mask)[0]]


def orthonormal_rows(C, names=None, points=None):
    """Modified Gram-Schmidt on the rows of a stack of Jacobians.

    Parameters
    ----------
    C : (N, l, m) array
        l constraint gradients (rows) in R^m at each of N points.
    names : sequence of str, optional
        Name of the constraint behind each row, for error messages.
    points : (N, n) array, optional
        Where the rows were evaluated, for error messages.

    Returns
    -------
    Q : (N, l, m) array
        Orthonormal rows spanning the rows of C (C = L Q).
    L : (N, l, l) array
        Lower-triangular factor, C = L Q, so that C^T (C C^T)^-1 h = Q^T L^-1 h.

    Raises
    ------
    ConstraintError
        Where a row is zero or depends on the previous ones (relative size
        below 1e-10 after orthogonalization): the constraints do not fix a
        tangent space there.
    """
    N, l, m = C.shape
    Q = np.array(C, dtype=float)
    L = np.zeros((N, l, l))
    for i in range(l):
        scale = np.linalg.norm(Q[:, i], axis=1)
        for j in range(i):
            L[:, i, j] = np.einsum("pm,pm->p", Q[:, i], Q[:, j])
            Q[:, i] -= L[:, i, j, None] * Q[:, j]
        r = np.linalg.norm(Q[:, i], axis=1)
        bad = ~(r > 1e-10 * scale) | ~(scale > 0)
        if np.any(bad):
            name = names[i] if names is not None else f"row {i}"
            where = f" (first at x = {_first(points, bad)})" if points is not None else ""
            cause = "is zero" if np.any(~(scale[bad] > 0)) else "depends on the previous constraints"
            raise ConstraintError(
                f"{name}: the constraint gradient {cause} at {int(bad.sum())} of {N} points{where}; "
                f"the constraints do not define a tangent space there")
        L[:, i, i] = r
        Q[:, i] /= r[:, None]
    return Q, L


class Constraint:
    """Base class of value constraints h(x, u) = 0, h: M x R^m -> R^l.

    Subclasses implement :meth:`values` and :meth:`jacobian` (and set
    ``n_constraints`` l and ``name``); projection and reprojection are shared.

    Notes
    -----
    The evaluation methods take x (N, n), points on M (closest points of the
    band nodes, or mesh vertices); normals (N, n, k), the domain normals there
    (level-set gradients, any non-zero length); and the values u (N, m).
    """

    name = "constraint"
    n_constraints = 1

    def values(self, x, normals, u) -> np.ndarray:
        """h(x, u): (N, l)."""
        raise NotImplementedError

    def jacobian(self, x, normals, u) -> np.ndarray:
        """dh/du: (N, l, m)."""
        raise NotImplementedError

    def check(self, n: int, m: int):
        """Raise ConstraintError if the constraint cannot apply to m channels on a domain in R^n."""

    def row_names(self) -> list:
        return [self.name] * self.n_constraints

    # --- the operations ----------------------------------------------------------------
    def _basis(self, x, normals, u):
        C = self._checked(self.jacobian(x, normals, u), (len(u), self.n_constraints, u.shape[1]), "jacobian")
        return orthonormal_rows(C, self.row_names(), x)

    def _checked(self, arr, shape, what):
        arr = np.asarray(arr, dtype=float)
        if arr.shape != shape:
            raise ConstraintError(f"{self.name}: {what}(x, u) returned shape {arr.shape}, expected {shape} "
                                  f"(points, constraints{', channels' if len(shape) == 3 else ''})")
        if not np.all(np.isfinite(arr)):
            raise ConstraintError(f"{self.name}: {what}(x, u) returned {int(np.sum(~np.isfinite(arr)))} NaN or "
                                  f"infinite entries")
        return arr

    def _residual(self, x, normals, u):
        h = self._checked(self.values(x, normals, u), (len(u), self.n_constraints), "values")
        return h, float(np.max(np.abs(h), initial=0.0))

    def _prepare(self, normals):
        """Hook for constraints whose equation count depends on the domain (Tangent)."""

    def _validate(self, x, normals, u):
        if u.ndim != 2 or u.shape[0] != len(x):
            raise ConstraintError(f"{self.name}: values must have shape ({len(x)}, m), got {u.shape}")
        self._prepare(normals)
        m = u.shape[1]
        self.check(x.shape[1], m)
        if self.n_constraints > m:
            raise ConstraintError(f"{self.name}: {self.n_constraints} equations on {m}-channel values: "
                                  f"over-determined; give values with more channels")

    def tangent_projection(self, x, normals, u, v):
        """v <- P_C v: remove from v (N, m), in place, its components along the constraint gradients."""
        Q, _ = self._basis(x, normals, u)
        v -= np.einsum("plm,pl->pm", Q, np.einsum("plm,pm->pl", Q, v))
        return v

    def newton(self, x, normals, u, tol: float = TOLERANCE, max_iter: int = 30) -> float:
        """Pull u (N, m) onto the target in place by minimum-norm Newton steps; returns max |h|.

        Raises
        ------
        ConstraintError
            If the iteration does not reach ``tol`` (or the rounding level of large values).
        """
        self._validate(x, normals, u)
        h, res = self._residual(x, normals, u)
        # below tol, or at the rounding level of large values
        floor = max(tol, 64 * np.finfo(float).eps * max(1.0, float(np.max(np.abs(u), initial=0.0))))
        for _ in range(max_iter):
            if res <= floor:
                return res
            Q, L = self._basis(x, normals, u)
            y = np.empty_like(h)  # forward substitution, L y = h
            for i in range(h.shape[1]):
                y[:, i] = (h[:, i] - np.einsum("pj,pj->p", L[:, i, :i], y[:, :i])) / L[:, i, i]
            u -= np.einsum("plm,pl->pm", Q, y)
            h, res = self._residual(x, normals, u)
        if res > floor:
            raise ConstraintError(f"{self.name}: Newton reprojection did not converge in {max_iter} iterations "
                                  f"(max residual {res:.3g}, tolerance {tol:.1g}); the values are too far from "
                                  f"the target, or the constraint's Jacobian does not match its values")
        return res

    def project(self, u, points, normals, *, tol: float = TOLERANCE, warn_above: float = 1e-8,
                what: str = "values") -> tuple[np.ndarray, float]:
        """Values projected onto the target, on plain arrays (e.g. at mesh vertices).

        Parameters
        ----------
        u : (N, m) array
        points : (N, n) array
            Points on M.
        normals : (N, n) or (N, n, k) array
            Normals of M there.
        tol : float
            Newton tolerance on max |h|.
        warn_above : float
            Warn (:class:`UserWarning`) if the input's max residual exceeds this.
        what : str
            Names the values in messages.

        Returns
        -------
        projected : (N, m) array
        residual_before : float
            Max |h| of the input.
        """
        u = np.array(u, dtype=float)
        x = np.asarray(points, dtype=float)
        nrm = np.asarray(normals, dtype=float)
        if nrm.ndim == 2:
            nrm = nrm[:, :, None]
        if x.ndim != 2 or nrm.shape[:2] != x.shape:
            raise ConstraintError(f"{self.name}: points must be (N, n) and normals (N, n) or (N, n, k) with the "
                                  f"same N and n, got {x.shape} and {np.shape(normals)}")
        if not np.all(np.isfinite(u)):
            raise ConstraintError(f"{self.name}: {what} contain {int(np.sum(~np.isfinite(u)))} NaN or infinite "
                                  f"entries")
        self._validate(x, nrm, u)
        _, before = self._residual(x, nrm, u)
        if before > warn_above:
            warnings.warn(f"{what} violate the constraint {self.name} (max residual {before:.3g}); projected "
                          f"onto it first", UserWarning, stacklevel=2)
        self.newton(x, nrm, u, tol)
        return u, before

    # --- the hook of cortexflow.regularize ------------------------------------------------
    def project_velocity(self, bm, u, v):
        """Project the unconstrained velocity v (N, m) onto the target's tangent space at u, in place."""
        self._validate(bm.closest, bm.normals, u)
        return self.tangent_projection(bm.closest, bm.normals, u, v)

    def reproject(self, bm, u, initial: bool = False) -> float:
        """Newton back onto the target, in place; returns the max residual.

        With ``initial=True`` (the input of a run), warn if the input violated
        the constraint by more than 1e-8.
        """
        if initial:
            self._validate(bm.closest, bm.normals, u)
            _, before = self._residual(bm.closest, bm.normals, u)
            if before > 1e-8:
                warnings.warn(f"the initial values violate the constraint {self.name} (max residual "
                              f"{before:.3g}); projected onto it first", UserWarning, stacklevel=2)
        return self.newton(bm.closest, bm.normals, u)

    def __repr__(self):
        return self.name


def _orthonormal_normals(normals):
    """Orthonormal columns spanning the normal space, from (N, n, k) level-set gradients."""
    Q, _ = orthonormal_rows(np.swapaxes(normals, 1, 2), ["domain normals"] * normals.shape[2])
    return Q  # (N, k, n): rows


class Tangent(Constraint):
    """Vectors tangent to the domain M: u . nu_j(x) = 0 for an orthonormal basis nu of its normal space.

    For a domain of codimension k in R^n the values must have m = n channels;
    this gives k equations (on a curve in R^3 a tangent vector points along the
    curve). The constraint is linear in u: one Newton step is the orthogonal
    projection onto the tangent space (paper eq. 18).
    """

    name = "Tangent()"

    def __init__(self):
        self._cache = (None, None)
        self.n_constraints = 1

    def _prepare(self, normals):
        self.n_constraints = normals.shape[2]

    def _q(self, normals):
        if self._cache[0] is not normals:
            self._cache = (normals, _orthonormal_normals(normals))
        return self._cache[1]

    def check(self, n, m):
        if m != n:
            raise ConstraintError(f"{self.name}: tangent vectors need as many channels as the ambient dimension: "
                                  f"expected values of shape (N, {n}), got (N, {m})")

    def values(self, x, normals, u):
        return np.einsum("pkn,pn->pk", self._q(normals), u)

    def jacobian(self, x, normals, u):
        return self._q(normals)

    def _basis(self, x, normals, u):
        return self._q(normals), None

    def newton(self, x, normals, u, tol=TOLERANCE, max_iter=30):
        self._validate(x, normals, u)
        Q = self._q(normals)
        u -= np.einsum("pkn,pk->pn", Q, np.einsum("pkn,pn->pk", Q, u))
        return self._residual(x, normals, u)[1]


class Sphere(Constraint):
    """Values on the sphere |u - c| = r of the feature space R^m.

    Written h = |u - c| - r (residuals in data units); its gradient
    (u - c)^T / |u - c| spans the same line as the paper's 2 (u - c)^T (eq. 19),
    and one Newton step is the radial projection.

    Parameters
    ----------
    radius : float > 0
    center : (m,) array, optional
        Default: the origin.
    """

    def __init__(self, radius: float = 1.0, center=None):
        radius = float(radius)
        if not np.isfinite(radius) or radius <= 0:
            raise ConstraintError(f"Sphere: radius must be a finite number > 0, got {radius}")
        self.radius = radius
        self.center = None if center is None else np.asarray(center, dtype=float).ravel()
        self.name = f"Sphere(radius={radius:g})" if center is None else f"Sphere(radius={radius:g}, center=...)"

    def check(self, n, m):
        if self.center is not None and self.center.shape != (m,):
            raise ConstraintError(f"{self.name}: center has {self.center.size} coordinates, the values {m} channels")

    def _offset(self, u):
        return u if self.center is None else u - self.center

    def values(self, x, normals, u):
        return (np.linalg.norm(self._offset(u), axis=1) - self.radius)[:, None]

    def jacobian(self, x, normals, u):
        d = self._offset(u)
        norm = np.linalg.norm(d, axis=1)
        zero = ~(norm > 1e-12 * self.radius)
        if np.any(zero):
            kind = "zero vectors" if self.center is None else "vectors at the sphere's center"
            raise ConstraintError(
                f"{self.name}: {int(zero.sum())} of {len(u)} values are {kind} (first at x = {_first(x, zero)}); "
                f"they have no direction to project onto the sphere: remove or fill them before regularizing")
        return (d / norm[:, None])[:, None, :]


class UnitNorm(Sphere):
    """Unit vectors, |u| = 1: direction fields (paper eq. 19). Zero vectors are an error."""

    def __init__(self):
        super().__init__(1.0)
        self.name = "UnitNorm()"


class Explicit(Constraint):
    """Explicit constraints w = f(x) on some channels (paper section 4.1).

    The channels ``components`` are fixed to f(x): their velocity is zero (the
    projection removes it) and the reprojection sets them, so only the other
    channels evolve.

    Parameters
    ----------
    f : callable
        ``f(x)`` maps (N, n) points on M to (N, len(components)) values.
    components : sequence of int
        The channels it fixes.
    """

    def __init__(self, f: Callable[[np.ndarray], np.ndarray], components: Sequence[int]):
        self.f = f
        self.components = np.atleast_1d(np.asarray(components, dtype=np.int64))
        if self.components.ndim != 1 or len(np.unique(self.components)) != len(self.components):
            raise ConstraintError(f"Explicit: components must be distinct channel indices, got {components!r}")
        self.n_constraints = len(self.components)
        self.name = f"Explicit(components={self.components.tolist()})"
        self._cache = (None, None)

    def check(self, n, m):
        if np.any(self.components < 0) or np.any(self.components >= m):
            raise ConstraintError(f"{self.name}: channel indices must be in [0, {m}) for {m}-channel values")

    def _target(self, x):
        if self._cache[0] is not x:
            self._cache = (x, self._checked(self.f(x), (len(x), self.n_constraints), "f"))
        return self._cache[1]

    def values(self, x, normals, u):
        return u[:, self.components] - self._target(x)

    def jacobian(self, x, normals, u):
        C = np.zeros((len(u), self.n_constraints, u.shape[1]))
        C[:, np.arange(self.n_constraints), self.components] = 1.0
        return C


class Implicit(Constraint):
    """User constraints h(x, u) = 0 with their Jacobian dh/du.

    Parameters
    ----------
    h : callable
        ``h(x, u)``: (N, n) points on M and (N, m) values -> (N, l) (or (N,) for l = 1).
    jacobian : callable
        ``jacobian(x, u)`` -> (N, l, m) (or (N, m) for l = 1): row i is the
        gradient of h_i with respect to u. It is checked against this shape.
    n_constraints : int
        l.
    name : str
        For messages.

    Examples
    --------
    Values on the unit circle of the (u_0, u_1) plane, any u_2:

    >>> c = Implicit(lambda x, u: u[:, 0] ** 2 + u[:, 1] ** 2 - 1,
    ...              lambda x, u: np.stack([2 * u[:, 0], 2 * u[:, 1], 0 * u[:, 2]], axis=1), 1)
    """

    def __init__(self, h: Callable, jacobian: Callable, n_constraints: int = 1, name: str = "Implicit"):
        if int(n_constraints) < 1:
            raise ConstraintError(f"{name}: n_constraints must be >= 1, got {n_constraints}")
        self.h, self.jac, self.n_constraints, self.name = h, jacobian, int(n_constraints), name

    def values(self, x, normals, u):
        v = np.asarray(self.h(x, u), dtype=float)
        return v[:, None] if self.n_constraints == 1 and v.shape == (len(u),) else v

    def jacobian(self, x, normals, u):
        J = np.asarray(self.jac(x, u), dtype=float)
        return J[:, None, :] if self.n_constraints == 1 and J.shape == u.shape else J


class Combined(Constraint):
    """Several constraints at once: their equations and Jacobians stacked (e.g. tangent unit fields).

    Parameters
    ----------
    constraints : sequence of Constraint
    """

    def __init__(self, constraints: Sequence[Constraint]):
        parts = []
        for c in constraints:
            if not isinstance(c, Constraint):
                raise ConstraintError(f"Combined: expected Constraint objects, got {type(c).__name__}")
            parts.extend(c.parts if isinstance(c, Combined) else [c])
        if not parts:
            raise ConstraintError("Combined: no constraints given")
        self.parts = parts
        self.name = "Combined([" + ", ".join(c.name for c in parts) + "])"

    @property
    def n_constraints(self):
        return sum(c.n_constraints for c in self.parts)

    def row_names(self):
        return [name for c in self.parts for name in c.row_names()]

    def check(self, n, m):
        for c in self.parts:
            c.check(n, m)

    def values(self, x, normals, u):
        return np.concatenate([c._residual(x, normals, u)[0] for c in self.parts], axis=1)

    def jacobian(self, x, normals, u):
        return np.concatenate([c._checked(c.jacobian(x, normals, u), (len(u), c.n_constraints, u.shape[1]),
                                          "jacobian") for c in self.parts], axis=1)

    def _prepare(self, normals):
        for c in self.parts:
            c._prepare(normals)


#: the value constraints by name (configuration files and the command line); targets make a fresh one
CONSTRAINTS = Registry("constraint", [
    ("none", lambda: None, "no constraint on the values"),
    ("tangent", Tangent, "vectors tangent to the surface (3 channels)"),
    ("unit", UnitNorm, "unit vectors (direction fields)"),
    ("tangent+unit", lambda: Combined([Tangent(), UnitNorm()]),
     "unit tangent directions (a closed surface forces zeros somewhere)"),
])


def constraint_from_names(names) -> Constraint | None:
    """A constraint from names, for configs and the command line.

    Parameters
    ----------
    names : str or sequence of str
        A key of :data:`CONSTRAINTS` ("none", "tangent", "unit", "tangent+unit"), or
        several of "tangent" and "unit" (a list, or "tangent,unit").

    Returns
    -------
    Constraint or None
    """
    if names is None:
        return None
    if isinstance(names, str):
        names = names.replace("+", ",").split(",")
    keys = list(dict.fromkeys(k for k in (str(s).strip().lower() for s in names) if k and k != "none"))
    bad = [k for k in keys if k not in ("tangent", "unit")]
    if bad:
        raise ConstraintError(f"unknown constraint {bad[0]!r}; expected one of {', '.join(CONSTRAINTS.names)}")
    if not keys:
        return None
    return CONSTRAINTS.get("+".join(sorted(keys, key=("tangent", "unit").index))).target()
