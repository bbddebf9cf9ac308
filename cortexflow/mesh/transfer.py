"""Data transfer between mesh vertices and the band of a :class:`MeshLevelSet`.

Vertices to band: every node takes the barycentric interpolant of the vertex values
at its closest point (on its closest face), which makes band data constant along
the normals: exactly the closest-point extension of the piecewise-linear mesh
function. Band to vertices: the band manifold's cubic interpolation at the
vertices, with the vertex normals as tags so that a vertex never reads nodes of the
opposite bank of a sulcus. A round trip is exact up to O(h^2) (tests).
"""
from __future__ import annotations

import numpy as np

from .levelset import MeshLevelSet

__all__ = ["vertex_to_band", "band_to_vertices"]


def _as_2d(values, length, what):
    arr = np.asarray(values, dtype=float)
    if arr.ndim not in (1, 2) or arr.shape[0] != length:
        raise ValueError(f"{what}: expected shape ({length},) or ({length}, m), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: {int(np.sum(~np.isfinite(arr)))} entries are NaN or infinite")
    return arr


def vertex_to_band(level_set: MeshLevelSet, values) -> np.ndarray:
    """Band data (N,) or (N, m) from vertex values (V,) or (V, m), constant along normals."""
    vals = _as_2d(values, len(level_set.vertices), "vertex_to_band: values")
    corners = level_set.faces[level_set.closest_face]  # (N, 3)
    w = level_set.barycentric
    if level_set.node_labels is not None:  # a node reads the corners of its own label only
        w = w * (level_set.vertex_labels[corners] == level_set.node_labels[:, None])
        w = w / w.sum(axis=1, keepdims=True)
    # The three corners summed in a fixed order: a frame's band values do not depend on how
    # many frames are moved together (einsum's order does).
    cols = vals if vals.ndim == 2 else vals[:, None]
    out = cols[corners[:, 0]] * w[:, 0:1] + cols[corners[:, 1]] * w[:, 1:2] + cols[corners[:, 2]] * w[:, 2:3]
    return out if vals.ndim == 2 else out[:, 0]


def band_to_vertices(level_set: MeshLevelSet, u, bounded: bool = False) -> np.ndarray:
    """Vertex values (V,) or (V, m) from band data (N,) or (N, m) by tagged cubic interpolation;
    ``bounded`` keeps every value inside the data's range over its cell (for limited flows)."""
    u = _as_2d(u, len(level_set.band), "band_to_vertices: u")
    return level_set.manifold.sample(u, level_set.vertices, point_tags=level_set.vertex_tags(),
                                     point_labels=level_set.vertex_labels, bounded=bounded)
