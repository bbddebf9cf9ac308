"""Checks that sensors and a surface share a frame and a unit."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..mesh.checks import validate_arrays
from .montage import Montage, length_factor
from .splines import fit_sphere

__all__ = ["CoregistrationReport", "CoregistrationWarning", "validate_transform", "check_coregistration",
           "read_transform", "fsaverage_scalp", "read_scalp"]

# Plausible sizes, metres: radius of a head-sized sensor sphere; RMS radius of a brain surface.
_HEAD_RADIUS = (0.03, 0.3)
# Plausible ratio (sensor sphere radius) / (RMS radius of the surface about its centroid).
_RATIO = (0.5, 5.0)
_POWERS = (1e-3, 1e-2, 1e-1, 10.0, 1e2, 1e3)
# Electrodes sit on the scalp: fsaverage_1005's 64 biosemi64 channels lie a median 1.9 mm from MNE's
# fsaverage head surface, biosemi64's own (head-frame) positions 9.2 mm (21 mm from where they belong)
SCALP_MEDIAN_MAX = 0.005
# one sensor of a right frame may sit farther (fsaverage_1005's farthest: 6.5 mm); the report marks those beyond
SCALP_SENSOR_MAX = 0.01


class CoregistrationWarning(UserWarning):
    """Sensors are implausibly placed relative to the surface."""


@dataclass(frozen=True)
class CoregistrationReport:
    """What :func:`check_coregistration` found.

    Attributes
    ----------
    montage : Montage
        Sensors in the surface's frame, metres (after ``transform`` and any unit conversion).
    unit_factor : float
        Factor applied to the sensor positions (1.0 if none).
    transform_kind : {'identity', 'rigid', 'affine'}
    sphere_center : ndarray, shape (3,)
        Centre of the sphere fitted to the sensors (m).
    sphere_radius, sphere_residual : float
        Radius and RMS radial residual of that fit (m).
    distances : ndarray, shape (C,)
        Distance of each sensor to the surface (m).
    warnings : tuple of str
    over_surface : ndarray of bool, shape (C,)
        Sensors whose ray from the sphere's centre meets the surface (over it, not over a part
        that is not there, e.g. the other hemisphere): only they are checked for distance.
    scalp_distances : ndarray, shape (C,), or None
        Distance of each sensor to the scalp surface, if one was given (m).
    """

    montage: Montage
    unit_factor: float
    transform_kind: str
    sphere_center: np.ndarray
    sphere_radius: float
    sphere_residual: float
    distances: np.ndarray
    warnings: tuple
    over_surface: np.ndarray | None = None
    scalp_distances: np.ndarray | None = None


def validate_transform(transform, tol=1e-6):
    """Check a 4x4 homogeneous transform and say what kind it is.

    Parameters
    ----------
    transform : array_like, shape (4, 4)
    tol : float
        Tolerance for the last row and for orthonormality.

    Returns
    -------
    kind : {'identity', 'rigid', 'affine'}

    Raises
    ------
    ValueError
        If the shape is wrong, entries are not finite, the last row is not (0, 0, 0, 1)
        (a projective transform) or the linear part is singular or a reflection.
    """
    T = np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"transform must be a 4x4 matrix, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("transform contains NaN or infinite entries")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"transform is projective: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    A = T[:3, :3]
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] <= 1e-8 * max(sv[0], 1e-300):
        raise ValueError(f"transform is singular: singular values of its 3x3 part are {sv.tolist()}")
    if np.linalg.det(A) < 0:
        raise ValueError("transform mirrors space (negative determinant): left/right would swap")
    if np.abs(A - np.eye(3)).max() <= tol and np.abs(T[:3, 3]).max() <= tol:
        return "identity"
    if np.abs(A.T @ A - np.eye(3)).max() <= tol:
        return "rigid"
    return "affine"


def _power_to(ratio, lo, hi):
    """Power of ten that brings ``ratio`` into [lo, hi], or None."""
    for p in _POWERS:
        if lo <= ratio * p <= hi:
            return p
    return None


def read_transform(path) -> np.ndarray:
    """A 4x4 head -> surface (MRI) transform acting on metres: an MNE ``-trans.fif`` (either direction:
    an MRI -> head one is inverted) or a text file of 4 rows of 4 numbers.

    Raises
    ------
    ValueError
        Not a transform, or a text transform whose translation (over 1 m) says millimetres.
    """
    import os

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"transform file not found: {path}")
    if path.lower().endswith((".fif", ".fif.gz")):
        import mne

        try:
            trans = mne.read_trans(path, verbose="error")
        except Exception as exc:  # MNE raises several kinds for a file that is no transform
            raise ValueError(f"{path}: not an MNE transform file ({exc})") from None
        if trans["from"] == mne.io.constants.FIFF.FIFFV_COORD_MRI:
            trans = mne.transforms.invert_transform(trans)
        T = np.asarray(trans["trans"], dtype=np.float64)
    else:
        try:
            T = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path}: expected 4 rows of 4 numbers (a 4x4 transform), could not read it ({exc})") \
                from None
        if np.shape(T) != (4, 4):
            raise ValueError(f"{path}: expected a 4x4 transform, got shape {np.shape(T)}")
        if np.abs(T[:3, 3]).max() > 1.0:
            raise ValueError(f"{path}: translation {T[:3, 3].tolist()} is over 1 m; transforms act on metres "
                             "(divide a millimetre translation by 1000)")
    validate_transform(T)
    return T


def fsaverage_scalp():
    """MNE's fsaverage head surface (shipped with MNE): vertices (m) and faces, in fsaverage's MRI frame
    (the frame of nilearn's fsaverage5 and MNE's ``fsaverage_*`` montages)."""
    import os

    import mne

    return read_scalp(os.path.join(os.path.dirname(mne.__file__), "data", "fsaverage", "fsaverage-head.fif"))


def read_scalp(path, unit="mm"):
    """A scalp surface: a BEM surface file of MNE (``-head.fif``, metres) or a mesh file in ``unit``
    (e.g. FreeSurfer's ``bem/outer_skin.surf``); returns vertices in metres and faces."""
    import os

    path = os.fspath(path)
    if path.lower().endswith(".fif"):
        import mne

        surf = mne.read_bem_surfaces(path, verbose="error")[0]
        return np.asarray(surf["rr"], dtype=np.float64), np.asarray(surf["tris"], dtype=np.int64)
    from ..mesh.io import read_mesh

    mesh = read_mesh(path, unit=unit)
    return mesh.vertices * length_factor(unit, "scalp unit"), mesh.faces


def _over_surface(pos, center, V, F):
    """Sensors whose ray from ``center`` meets the surface."""
    import igl

    tree = igl.AABB()
    tree.init(V, F)
    d = pos - center
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    _, t, _ = tree.intersect_ray_first(V, F, np.repeat(center[None], len(pos), axis=0), np.ascontiguousarray(d))
    return np.isfinite(t) & (t >= 0)


def check_coregistration(montage, vertices, faces=None, *, surface_unit="mm", transform=None,
                         convert_units=False, max_distance=0.05, max_sphere_residual=0.1, scalp=None,
                         max_scalp_median=SCALP_MEDIAN_MAX):
    """Check that sensors sit where a scalp would around a surface.

    Parameters
    ----------
    montage : Montage
        Sensor positions (metres by construction of :class:`Montage`).
    vertices : array_like, shape (V, 3)
        Surface vertices in ``surface_unit``.
    faces : array_like of int, shape (F, 3), optional
        With faces, distances are to the surface; otherwise to the nearest vertex.
    surface_unit : {'m', 'cm', 'mm'}
        Unit of ``vertices``.
    transform : array_like, shape (4, 4), optional
        Rigid or affine map from the montage's frame to the surface's frame, acting on
        positions in metres (MNE's convention for ``-trans.fif``).
    convert_units : bool
        If the sensors and surface disagree by a power of ten, rescale the sensors
        instead of raising.
    max_distance : float
        Warn about sensors farther than this from the surface (m).
    max_sphere_residual : float
        Warn when the RMS radial residual of the sphere fit exceeds this fraction of
        its radius.
    scalp : (vertices (m), faces), optional
        The head surface the sensors sit on, in the surface's frame (e.g.
        :func:`fsaverage_scalp` for fsaverage): sensors a median of more than
        ``max_scalp_median`` (5 mm) from it are in the wrong frame.

    Returns
    -------
    report : CoregistrationReport

    Raises
    ------
    ValueError
        Sensors in one plane, an invalid transform, or a unit mismatch without
        ``convert_units``.

    Warns
    -----
    CoregistrationWarning
        For far sensors and poor sphere fits, with the numbers.
    """
    import igl

    if not isinstance(montage, Montage):
        raise TypeError(f"montage must be a Montage, got {type(montage).__name__}")
    V, F = validate_arrays(vertices, faces, "surface")
    V = V * length_factor(surface_unit, "surface_unit")
    kind = "identity"
    pos = montage.positions
    if transform is not None:
        kind = validate_transform(transform)
        T = np.asarray(transform, dtype=np.float64)
        pos = pos @ T[:3, :3].T + T[:3, 3]
    center, radius, residual = fit_sphere(pos, what=f"montage {montage.source!r}")
    surf_rms = float(np.sqrt(((V - V.mean(axis=0)) ** 2).sum(axis=1).mean()))
    ratio = radius / surf_rms
    factor = 1.0
    if not _RATIO[0] <= ratio <= _RATIO[1]:
        factor = _power_to(ratio, *_RATIO)
        head_ok = _HEAD_RADIUS[0] <= radius <= _HEAD_RADIUS[1]
        blame = (f"surface_unit={surface_unit!r} looks wrong (the sensors are head-sized)" if head_ok
                 else "the montage's unit looks wrong")
        msg = (f"sensors and surface disagree in scale: sensor sphere radius {radius:.4g} m, surface RMS radius "
               f"{surf_rms:.4g} m (ratio {ratio:.3g}, expected {_RATIO[0]}-{_RATIO[1]}); {blame}")
        if factor is None or not convert_units:
            hint = f"; pass convert_units=True to scale the sensors by {factor:g}" if factor else ""
            raise ValueError(msg + hint)
        pos = pos * factor
        center, radius, residual = center * factor, radius * factor, residual * factor
    notes = []
    if residual > max_sphere_residual * radius:
        notes.append(f"poor sphere fit to the sensors: RMS radial residual {residual * 1e3:.1f} mm is "
                     f"{100 * residual / radius:.1f}% of the radius {radius * 1e3:.1f} mm "
                     f"(threshold {100 * max_sphere_residual:.0f}%); spherical splines will be inaccurate")
    if F is not None:
        dist = np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(pos), V, F)[0])
        # a sensor over a part of the head the surface leaves out (the other hemisphere) is far from it rightly
        over = _over_surface(pos, center, V, F)
    else:
        dist = cKDTree(V).query(pos)[0]
        over = np.ones(len(pos), dtype=bool)
    far = np.flatnonzero((dist > max_distance) & over)
    if far.size:
        listed = ", ".join(f"{montage.names[i]} {dist[i] * 1e3:.1f} mm" for i in far[np.argsort(-dist[far])][:10])
        notes.append(f"{far.size} sensor(s) over the surface farther than {max_distance * 1e3:.0f} mm from it: "
                     f"{listed}{' ...' if far.size > 10 else ''}; wrong frame or transform?")
    scalp_dist = None
    if scalp is not None:
        SV, SF = validate_arrays(*scalp, "scalp")
        scalp_dist = np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(pos), SV, SF)[0])
        median = float(np.median(scalp_dist))
        if median > max_scalp_median:
            worst = np.argsort(-scalp_dist)[:5]
            notes.append(f"the sensors are a median {median * 1e3:.1f} mm from the scalp surface (right frames: "
                         f"under {max_scalp_median * 1e3:.0f} mm; farthest "
                         + ", ".join(f"{montage.names[i]} {scalp_dist[i] * 1e3:.1f} mm" for i in worst)
                         + "): the montage is in another frame; give the head -> MRI transform (--trans)")
    for note in notes:
        warnings.warn(note, CoregistrationWarning, stacklevel=2)
    return CoregistrationReport(montage.with_positions(pos), float(factor), kind, center, float(radius),
                                float(residual), dist, tuple(notes), over, scalp_dist)
