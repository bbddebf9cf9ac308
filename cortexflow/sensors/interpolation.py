"""Linear operators carrying sensor values onto the vertices of a surface.

:func:`interpolation_operator` builds one (V x C) matrix per montage and surface;
:func:`apply_operator` applies it to every frame, in chunks of frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..utils import Registry, check_option, length_factor
from ..mesh.checks import validate_arrays
from .montage import Montage
from .signals import Signals
from .splines import fit_sphere, spline_operator

__all__ = ["SensorOperator", "interpolation_operator", "project_to_surface", "apply_operator", "leave_one_out",
           "METHODS", "EEG_MAP_MEANING"]

#: what an EEG map on the cortex is (stated in the maps' HDF5 attributes, the report and ``map --help``)
EEG_MAP_MEANING = ("An EEG map on the cortex is the scalp potential carried onto the cortex: each vertex gets the "
                   "potential of the interpolated scalp field above it (spherical splines: at the vertex's radial "
                   "projection onto the sensors' sphere; surface methods: interpolated along the surface between "
                   "the sensors' projections). It is not a source estimate: no head model or inverse solution is "
                   "involved, and the values are volts at the scalp, not source amplitudes.")

#: the sensor interpolation methods (``interpolation_operator(method=...)``)
METHODS = Registry("method", [
    ("spline", None, "spherical splines of Perrin et al. (the EEG standard; MNE's)"),
    ("surface-harmonic", None, "harmonic interpolation along the surface (cotangent Laplacian)"),
    ("surface-biharmonic", None, "biharmonic interpolation along the surface"),
    ("nearest", None, "value of the nearest sensor (after projection onto the surface)"),
    ("idw", None, "inverse-distance weighting of the k nearest sensors"),
])


@dataclass(frozen=True)
class SensorOperator:
    """A (V x C) linear map from channel values to vertex values.

    Attributes
    ----------
    matrix : ndarray or scipy.sparse.csr_matrix, shape (V, C)
    ch_names : tuple of str
        The channels of the columns, in order.
    method : str
    params : dict
        The parameters the operator was built with.
    """

    matrix: object
    ch_names: tuple
    method: str
    params: dict = field(default_factory=dict)

    @property
    def shape(self):
        return self.matrix.shape


def _barycentric_rows(points, faces_hit, V, F):
    import igl

    tri = F[faces_hit]
    bary = igl.barycentric_coordinates(np.ascontiguousarray(points), V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]])
    rows = np.repeat(np.arange(len(points)), 3)
    return sp.csr_matrix((bary.ravel(), (rows, tri.ravel())), shape=(len(points), len(V)))


def project_to_surface(points, vertices, faces, mode="nearest", origin=None, names=None):
    """Project points onto a triangle mesh.

    Parameters
    ----------
    points : array_like, shape (P, 3)
    vertices : array_like, shape (V, 3)
        Same unit and frame as ``points``.
    faces : array_like of int, shape (F, 3)
    mode : {'nearest', 'radial'}
        ``'nearest'``: closest point of the mesh.  ``'radial'``: the outermost crossing of
        the mesh by the ray from ``origin`` through the point.
    origin : array_like, shape (3,), optional
        Ray origin for ``'radial'`` (default: centre of the sphere fitted to ``points``).
    names : sequence of str, optional
        Names of the points, for error messages.

    Returns
    -------
    interp : scipy.sparse.csr_matrix, shape (P, V)
        Barycentric weights: ``interp @ f`` evaluates vertex values ``f`` at the projections.
    projected : ndarray, shape (P, 3)
    """
    import igl

    P = np.ascontiguousarray(points, dtype=np.float64)
    V, F = validate_arrays(vertices, faces, "surface")
    if F is None or len(F) == 0:
        raise ValueError("projection onto a surface needs its faces")
    if mode == "nearest":
        _, hit, projected = igl.point_mesh_squared_distance(P, V, F)
    elif mode == "radial":
        o = fit_sphere(P)[0] if origin is None else np.asarray(origin, dtype=np.float64)
        hit, projected = np.empty(len(P), dtype=np.int64), np.empty_like(P)
        missed = []
        for i, p in enumerate(P):
            hits = igl.ray_mesh_intersect(o, p - o, V, F)
            if not hits:
                missed.append(names[i] if names is not None else i)
                continue
            f, t, _, _ = max(hits, key=lambda h: h[1])
            hit[i], projected[i] = f, o + t * (p - o)
        if missed:
            raise ValueError(f"radial projection: the rays from the centre {np.round(o, 4).tolist()} through "
                             f"{missed} miss the surface; use projection='nearest' or exclude them")
    else:
        raise ValueError(f"mode must be 'nearest' or 'radial', got {mode!r}")
    return _barycentric_rows(projected, hit, V, F), projected


def _surface_operator(B, V, F, order):
    """Values at vertices minimising the Dirichlet (order 1) or the Laplacian (order 2)
    energy subject to ``B u = s``, as a (V x C) matrix, and the (C x C) matrix mapping
    ``s`` to the constraints' Lagrange multipliers (both from one LU of the KKT system)."""
    import igl

    L = -igl.cotmatrix(V, F)  # positive semi-definite stiffness
    if order == 1:
        Q = L
    else:
        mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
        if np.any(mass <= 0):
            raise ValueError(f"{int(np.sum(mass <= 0))} vertices have zero area (unreferenced or degenerate)")
        Q = L @ sp.diags(1.0 / mass) @ L
    n_comp, labels = connected_components(sp.csr_matrix(abs(L) + sp.eye(len(V))), directed=False)
    covered = np.zeros(n_comp, dtype=bool)
    covered[labels[B.tocoo().col]] = True
    if not covered.all():
        sizes = np.bincount(labels)[~covered]
        raise ValueError(
            f"surface interpolation: {int((~covered).sum())} connected component(s) of the mesh receive no "
            f"sensor (sizes {sizes.tolist()} vertices); drop them or use method='spline'"
        )
    C = B.shape[0]
    # Scale the constraint rows like Q so that the LU pivots stay balanced.
    s = float(np.abs(Q.diagonal()).mean())
    K = sp.bmat([[Q, s * B.T], [s * B, None]], format="csc")
    rhs = np.zeros((len(V) + C, C))
    rhs[len(V):] = s * np.eye(C)
    try:
        sol = spla.splu(K).solve(rhs)
    except RuntimeError as err:
        raise ValueError(f"surface interpolation system is singular ({err}): "
                         "sensors projected onto one point?") from None
    return sol[: len(V)], sol[len(V):]


def interpolation_operator(montage, vertices, faces=None, method="spline", *, surface_unit="mm", sphere="auto",
                           stiffness=4, n_terms=50, regularization=1e-5, scd=False, projection="nearest",
                           k=4, power=2.0, dtype=np.float64):
    """Build the (V x C) operator carrying the montage's channels onto vertices.

    Parameters
    ----------
    montage : Montage
        Sensor positions in metres, in the surface's frame (see
        :func:`cortexflow.sensors.check_coregistration`).
    vertices : array_like, shape (V, 3)
        Target vertices, in ``surface_unit``.
    faces : array_like of int, shape (F, 3), optional
        Triangles; required by the surface methods.
    method : {'spline', 'surface-harmonic', 'surface-biharmonic', 'nearest', 'idw'}
        - ``'spline'``: Perrin spherical splines on the sphere fitted to the sensors,
          evaluated at the radial projections of the vertices;
        - ``'surface-harmonic'`` / ``'surface-biharmonic'``: sensors projected onto the
          mesh (``projection``), then the harmonic (minimal Dirichlet energy, cotangent
          Laplacian) or biharmonic (minimal :math:`u^T L M^{-1} L u`, Voronoi mass) function
          taking the sensor values at the projections;
        - ``'nearest'``: value of the angularly nearest sensor (seen from the fitted
          sphere's centre);
        - ``'idw'``: inverse-distance weights ``1/d**power`` over the ``k`` angularly
          nearest sensors (chord distance between unit directions).
    surface_unit : {'m', 'cm', 'mm'}
        Unit of ``vertices``.
    sphere : 'auto' | (x, y, z) | (x, y, z, r)
        Sphere for 'spline', 'nearest' and 'idw', in metres (``'auto'``: fitted to the
        sensors).
    stiffness, n_terms, regularization, scd
        Spline parameters, see :func:`cortexflow.sensors.spline_operator`.
    projection : {'nearest', 'radial'}
        How the surface methods place sensors on the mesh.
    k : int
        Number of sensors for 'idw' (``None``: all).
    power : float
        IDW exponent.
    dtype : numpy dtype
        dtype of the returned matrix.

    Returns
    -------
    operator : SensorOperator
        ``matrix`` is dense (V, C) except for 'nearest' and 'idw' (scipy.sparse CSR).

    Examples
    --------
    >>> import numpy as np
    >>> from cortexflow.sensors import read_montage, interpolation_operator, apply_operator
    >>> montage = read_montage("biosemi64")
    >>> vertices = 60.0 * np.random.default_rng(0).normal(size=(100, 3))  # mm
    >>> op = interpolation_operator(montage, vertices, method="spline")
    >>> op.shape
    (100, 64)
    >>> bool(np.allclose(apply_operator(op, np.ones((64, 5))), 1.0))  # constants are kept
    True
    """
    if not isinstance(montage, Montage):
        raise TypeError(f"montage must be a Montage, got {type(montage).__name__}")
    check_option("method", method, METHODS.names)
    if scd and method != "spline":
        raise ValueError(f"scd=True (scalp current density) needs method='spline', got {method!r}")
    V, F = validate_arrays(vertices, faces, "surface")
    V = V * length_factor(surface_unit, "surface_unit")
    S = montage.positions
    params = {"surface_unit": surface_unit}
    if method == "spline":
        params.update(sphere=sphere, stiffness=stiffness, n_terms=n_terms, regularization=regularization, scd=scd)
        matrix = spline_operator(S, V, sphere=sphere, stiffness=stiffness, n_terms=n_terms,
                                 regularization=regularization, scd=scd)
    elif method.startswith("surface-"):
        if F is None:
            raise ValueError(f"method {method!r} needs the surface's faces")
        params.update(projection=projection)
        origin = None if isinstance(sphere, str) else np.asarray(sphere, dtype=np.float64)[:3]
        B, _ = project_to_surface(S, V, F, projection, origin, montage.names)
        matrix = _surface_operator(B, V, F, 1 if method == "surface-harmonic" else 2)[0]
    else:
        center = fit_sphere(S)[0] if isinstance(sphere, str) else np.asarray(sphere, dtype=np.float64)[:3]
        e_s = S - center
        e_s /= np.linalg.norm(e_s, axis=1, keepdims=True)
        e_v = V - center
        e_v /= np.maximum(np.linalg.norm(e_v, axis=1, keepdims=True), np.finfo(float).tiny)
        n_near = 1 if method == "nearest" else (len(S) if k is None else min(int(k), len(S)))
        dist, idx = cKDTree(e_s).query(e_v, k=n_near)
        dist, idx = dist.reshape(len(V), n_near), idx.reshape(len(V), n_near)
        if method == "nearest":
            weights = np.ones_like(dist)
        else:
            params.update(k=k, power=power)
            exact = dist[:, :1] <= 1e-12
            weights = np.where(exact, 0.0, 1.0 / np.maximum(dist, 1e-12) ** power)
            weights[exact[:, 0]] = np.eye(1, n_near).ravel()
            weights /= weights.sum(axis=1, keepdims=True)
        rows = np.repeat(np.arange(len(V)), n_near)
        matrix = sp.csr_matrix((weights.ravel(), (rows, idx.ravel())), shape=(len(V), len(S)))
    matrix = matrix.astype(dtype, copy=False)
    return SensorOperator(matrix, montage.names, method, params)


def apply_operator(operator, data, *, chunk=2048, out=None):
    """Apply an operator to every frame.

    Parameters
    ----------
    operator : SensorOperator | ndarray | sparse matrix, shape (V, C)
    data : Signals | array_like, shape (C, T)
        Channels x time.  A :class:`Signals` is matched to the operator's channels by
        name (ignoring case); a plain array must already be in the operator's order.
    chunk : int
        Frames per block.
    out : array-like, shape (V, T), optional
        Where to write (an ndarray, memmap or h5py dataset); allocated if None.

    Returns
    -------
    out : array-like, shape (V, T)
    """
    matrix = operator.matrix if isinstance(operator, SensorOperator) else operator
    n_vert, n_chan = matrix.shape
    if isinstance(data, Signals):
        if not isinstance(operator, SensorOperator):
            raise TypeError("matching Signals by channel name needs a SensorOperator")
        lookup = {n.lower(): i for i, n in enumerate(data.ch_names)}
        missing = [n for n in operator.ch_names if n.lower() not in lookup]
        if missing:
            raise ValueError(f"{data.source}: channels of the operator missing from the signals: {missing}")
        bad = [n for n in operator.ch_names if n in data.bads]
        if bad:
            raise ValueError(f"{data.source}: the operator uses channels marked bad: {bad}")
        data = data.data[[lookup[n.lower()] for n in operator.ch_names]]
    data = np.asarray(data)
    if data.ndim != 2 or data.shape[0] != n_chan:
        raise ValueError(f"data must have shape (n_channels={n_chan}, n_times), got {data.shape}")
    if not np.isfinite(data).all():
        raise ValueError("data contain NaN or infinite values")
    n_times = data.shape[1]
    dtype = np.result_type(matrix.dtype, data.dtype)
    if out is None:
        out = np.empty((n_vert, n_times), dtype=dtype)
    elif tuple(out.shape) != (n_vert, n_times):
        raise ValueError(f"out must have shape {(n_vert, n_times)}, got {tuple(out.shape)}")
    direct = isinstance(out, np.ndarray) and isinstance(matrix, np.ndarray)
    for start in range(0, n_times, chunk):
        stop = min(start + chunk, n_times)
        if direct:  # BLAS writes into the strided block: no temporary, no copy
            np.matmul(matrix, data[:, start:stop], out=out[:, start:stop])
        else:
            out[:, start:stop] = matrix @ data[:, start:stop]
    return out


def leave_one_out(montage, values, method="spline", *, vertices=None, faces=None, surface_unit="mm", **params):
    """Predict each sensor from all the others.

    For the surface methods one factorization serves all sensors: a constraint whose
    value is shifted until its Lagrange multiplier vanishes is inactive, so the
    prediction at sensor i is ``s_i - lambda_i / W_ii`` with ``lambda = W s`` (exact,
    checked against refitting in the tests).  The other methods are refitted without
    each sensor.

    Parameters
    ----------
    montage : Montage
    values : array_like, shape (C,) or (C, K)
        Values at the sensors (K fields at once).
    method : str
        See :func:`interpolation_operator`.
    vertices, faces : array_like, optional
        The surface, required by the surface methods.
    surface_unit : {'m', 'cm', 'mm'}
        Unit of ``vertices``.
    **params
        Passed to :func:`interpolation_operator` (``projection``, ``sphere`` and the
        spline and IDW parameters).

    Returns
    -------
    predicted : ndarray, same shape as ``values``
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] != len(montage):
        raise ValueError(f"values have {values.shape[0]} rows for {len(montage)} sensors")
    if method.startswith("surface-"):
        if vertices is None or faces is None:
            raise ValueError(f"method {method!r} needs vertices and faces")
        V, F = validate_arrays(vertices, faces, "surface")
        V = V * length_factor(surface_unit, "surface_unit")
        sphere = params.get("sphere", "auto")
        origin = None if isinstance(sphere, str) else np.asarray(sphere, dtype=np.float64)[:3]
        B, _ = project_to_surface(montage.positions, V, F, params.get("projection", "nearest"), origin,
                                  montage.names)
        W = _surface_operator(B, V, F, 1 if method == "surface-harmonic" else 2)[1]
        lam = W @ values
        diag = np.diag(W).reshape((-1,) + (1,) * (values.ndim - 1))
        return values - lam / diag
    predicted = np.empty_like(values)
    for i, name in enumerate(montage.names):
        keep = np.arange(len(montage)) != i
        op = interpolation_operator(montage.exclude([name]), montage.positions[i:i + 1], None, method,
                                    surface_unit="m", **params)
        predicted[i] = (op.matrix @ values[keep])[0]  # the one target's row: a value, or (K,) for (C, K)
    return predicted
