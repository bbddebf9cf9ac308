"""Spherical splines of Perrin et al. (1989) and the sphere they live on.

The spline through sensor values :math:`v_i` at unit directions :math:`e_i` is

.. math:: V(e) = c_0 + \\sum_i c_i\\, g_m(e \\cdot e_i), \\qquad
          g_m(x) = \\frac{1}{4\\pi} \\sum_{n=1}^{N} \\frac{2n+1}{n^m (n+1)^m} P_n(x),

with :math:`(G + \\lambda I) c + c_0 = v` and :math:`\\sum_i c_i = 0`.  Its surface
Laplacian on the sphere of radius :math:`r` gives the scalp current density
:math:`-\\Delta V = r^{-2} \\sum_i c_i h_m(e \\cdot e_i)` with
:math:`h_m = g_{m-1}` (in V/m^2, i.e. without the conductivity factor).
"""
from __future__ import annotations

import numpy as np
from numpy.polynomial import legendre

__all__ = ["fit_sphere", "spline_g", "spline_h", "spline_operator"]

# Thickness/extent below which a sensor cloud counts as planar (2-D layout).
_PLANAR_RATIO = 1e-2


def fit_sphere(points, what="sensor positions"):
    """Least-squares sphere through points.

    Parameters
    ----------
    points : array_like, shape (n, 3)
    what : str
        Name used in error messages.

    Returns
    -------
    center : ndarray, shape (3,)
    radius : float
    residual : float
        Root-mean-square of (distance to the centre - radius), same unit as ``points``.

    Raises
    ------
    ValueError
        If there are fewer than 4 points or they lie in one plane.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"{what}: need at least 4 points of shape (n, 3) to fit a sphere, got {p.shape}")
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[2] <= _PLANAR_RATIO * sv[0]:
        raise ValueError(
            f"{what}: the {len(p)} positions lie in one plane (thickness/extent = {sv[2] / sv[0]:.2g}); "
            "these look like 2-D layout coordinates, but 3-D positions are needed"
        )
    # |p|^2 = 2 p.c + (r^2 - |c|^2) is linear in (c, r^2 - |c|^2).
    A = np.c_[2 * p, np.ones(len(p))]
    sol = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)[0]
    center = sol[:3]
    radius = float(np.sqrt(sol[3] + center @ center))
    residual = float(np.sqrt(np.mean((np.linalg.norm(p - center, axis=1) - radius) ** 2)))
    return center, radius, residual


def _series(cosang, stiffness, n_terms):
    n = np.arange(1, n_terms + 1, dtype=np.float64)
    coef = (2 * n + 1) / ((n * (n + 1)) ** stiffness * 4 * np.pi)
    return legendre.legval(np.clip(cosang, -1.0, 1.0), np.r_[0.0, coef])


def spline_g(cosang, stiffness=4, n_terms=50):
    """Perrin's :math:`g_m` at cosines of angles (any shape)."""
    return _series(cosang, stiffness, n_terms)


def spline_h(cosang, stiffness=4, n_terms=50):
    """Perrin's :math:`h_m = g_{m-1}` (the spline's Laplacian kernel)."""
    return _series(cosang, stiffness - 1, n_terms)


def _unit(v):
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("a position coincides with the sphere centre; its direction is undefined")
    return v / norm


def spline_operator(sensors, targets, *, sphere="auto", stiffness=4, n_terms=50, regularization=1e-5,
                    scd=False):
    """Matrix mapping sensor values to spline values at targets.

    Parameters
    ----------
    sensors : array_like, shape (C, 3)
        Sensor positions.
    targets : array_like, shape (T, 3)
        Target positions, same unit and frame; each is evaluated at its radial
        projection from the sphere centre.
    sphere : 'auto' | array_like of 3 or 4 floats
        ``'auto'`` fits a sphere to the sensors; ``(x, y, z)`` fixes the centre (radius
        = mean sensor distance); ``(x, y, z, r)`` fixes both.
    stiffness : float
        Spline order m (Perrin: 4).
    n_terms : int
        Number of Legendre terms N.
    regularization : float
        lambda added to the diagonal of G (MNE's ``alpha``/``lambda2``; 0 interpolates).
    scd : bool
        Return the scalp current density operator (V/m^2 per V, ``r`` in the unit of
        the positions) instead of the potential.

    Returns
    -------
    operator : ndarray, shape (T, C)

    References
    ----------
    Perrin F, Pernier J, Bertrand O, Echallier JF (1989). Spherical splines for scalp
    potential and current density mapping. Electroencephalogr Clin Neurophysiol 72:184-187.
    """
    sensors = np.asarray(sensors, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 2 or targets.shape[1] != 3:
        raise ValueError(f"targets must have shape (n, 3), got {targets.shape}")
    if not (n_terms >= 1 and int(n_terms) == n_terms):
        raise ValueError(f"n_terms must be a positive integer, got {n_terms!r}")
    if not stiffness > 1:
        raise ValueError(f"stiffness must be > 1 for a convergent spline, got {stiffness!r}")
    if not regularization >= 0:
        raise ValueError(f"regularization must be >= 0, got {regularization!r}")
    if isinstance(sphere, str):
        if sphere != "auto":
            raise ValueError(f"sphere must be 'auto' or (x, y, z[, r]), got {sphere!r}")
        center, radius, _ = fit_sphere(sensors)
    else:
        sphere = np.asarray(sphere, dtype=np.float64)
        if sphere.shape not in ((3,), (4,)):
            raise ValueError(f"sphere must be 'auto' or (x, y, z[, r]), got shape {sphere.shape}")
        center = sphere[:3]
        radius = float(sphere[3]) if len(sphere) == 4 else float(np.linalg.norm(sensors - center, axis=1).mean())
    e_from = _unit(sensors - center)
    e_to = _unit(targets - center)
    n = len(e_from)
    G = spline_g(e_from @ e_from.T, stiffness, n_terms)
    G.flat[:: n + 1] += regularization
    bordered = np.block([[G, np.ones((n, 1))], [np.ones((1, n)), np.zeros((1, 1))]])
    # Columns: coefficients (c, c0) for each unit sensor vector.
    coef = np.linalg.solve(bordered, np.eye(n + 1, n))
    cos_to = e_to @ e_from.T
    if scd:
        return spline_h(cos_to, stiffness, n_terms) @ coef[:n] / radius**2
    return spline_g(cos_to, stiffness, n_terms) @ coef[:n] + coef[n]
