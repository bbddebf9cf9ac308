"""Midpoint subdivision that keeps track of the parent faces.

The subdivided mesh is the same polyhedron with more vertices: the original
vertices come first, then one vertex per edge midpoint, and every face splits into
its three corner triangles and the middle one. Points are carried between the two
meshes as (face, barycentric coordinates): :func:`to_children` finds the child face
of a point of a parent face, :meth:`Subdivision.to_parents` maps back.

:func:`cortexflow.mesh.mesh_level_set` uses it to define the normal field along
which band nodes are projected (see its Notes).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Subdivision", "midpoint_subdivision", "to_children"]

# Parent-barycentric coordinates of the corners of the four children of a face (a, b, c):
# [a, m_ab, m_ca], [b, m_bc, m_ab], [c, m_ca, m_bc], [m_ab, m_bc, m_ca] (rows: corners).
_CORNERS = np.array([
    [[1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5]],
    [[0.0, 1.0, 0.0], [0.0, 0.5, 0.5], [0.5, 0.5, 0.0]],
    [[0.0, 0.0, 1.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]],
    [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]],
])
_INVERSE = np.linalg.inv(_CORNERS)  # child barycentrics = parent barycentrics @ _INVERSE[child]


@dataclass
class Subdivision:
    """A mesh subdivided ``levels`` times at the edge midpoints.

    Attributes
    ----------
    vertices : (V', 3) float64
        The first V are the original vertices.
    faces : (F', 3) int64
    parent : (F',) int64
        Original face of every face.
    corners : (F', 3, 3) float64
        Barycentric coordinates in the parent face of each face's three corners.
    levels : int
    """

    vertices: np.ndarray
    faces: np.ndarray
    parent: np.ndarray
    corners: np.ndarray
    levels: int

    def to_parents(self, face, bary):
        """(face, barycentric) on the subdivided mesh -> (original face, barycentric there)."""
        face = np.asarray(face, dtype=np.int64)
        return self.parent[face], np.einsum("nk,nkj->nj", bary, self.corners[face])


def midpoint_subdivision(vertices, faces, levels: int = 1) -> Subdivision:
    """Subdivide every face into four at its edge midpoints, ``levels`` times."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    if int(levels) < 0:
        raise ValueError(f"midpoint_subdivision: levels must be >= 0, got {levels}")
    parent = np.arange(len(f), dtype=np.int64)
    corners = np.broadcast_to(np.eye(3), (len(f), 3, 3)).copy()
    for _ in range(int(levels)):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inverse.reshape(3, -1).T  # columns: edge ab, bc, ca
        v = np.vstack([v, 0.5 * (v[unique[:, 0]] + v[unique[:, 1]])])
        a, b, c = f.T
        m_ab, m_bc, m_ca = mid.T
        f = np.concatenate([np.stack([a, m_ab, m_ca], 1), np.stack([b, m_bc, m_ab], 1),
                            np.stack([c, m_ca, m_bc], 1), np.stack([m_ab, m_bc, m_ca], 1)])
        # child k of face i is face k * F + i; its corners in the parent's coordinates
        corners = np.concatenate([np.einsum("kj,nji->nki", _CORNERS[k], corners) for k in range(4)])
        parent = np.tile(parent, 4)
    return Subdivision(v, f, parent, corners, int(levels))


def to_children(face, bary, n_faces: int, levels: int):
    """(face, barycentric) on the original mesh of ``n_faces`` faces -> the same points on the
    mesh subdivided ``levels`` times by :func:`midpoint_subdivision`."""
    face = np.asarray(face, dtype=np.int64).copy()
    b = np.asarray(bary, dtype=float).copy()
    count = int(n_faces)
    for _ in range(int(levels)):
        b0, b1, b2 = b.T
        child = np.full(len(b), 3)
        child[b2 >= 0.5] = 2
        child[b1 >= 0.5] = 1
        child[b0 >= 0.5] = 0
        b = np.einsum("nj,nji->ni", b, _INVERSE[child])
        face = face + child * count
        count *= 4
    return face, b
