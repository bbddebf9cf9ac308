"""Checks and safe repairs of triangle meshes before they become level sets.

:func:`inspect_mesh` measures what can go wrong (duplicate and unreferenced
vertices, degenerate and duplicate faces, non-manifold edges, holes, components,
inconsistent or inward orientation, self-intersections); :func:`repair_mesh` fixes
what can be fixed without changing the surface (welding, dropping degenerate,
duplicate and unreferenced elements, re-orienting coherently and outward);
:func:`check_mesh` raises a :class:`MeshError` that says what to do about the rest.
A signed distance needs a closed, edge-manifold, consistently oriented surface
without self-intersections.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..utils.units import LENGTH_UNITS, length_factor
from .meshlab import self_intersecting_faces  # pymeshlab's test, in a child process

__all__ = ["MeshError", "MeshReport", "unique_rows", "validate_arrays", "inspect_mesh", "check_mesh", "repair_mesh",
           "check_units", "components", "self_intersecting_faces", "untangle"]


class MeshError(ValueError):
    """A mesh or a mesh file cannot be used as given; the message says why and what to do."""


@dataclass
class MeshReport:
    """What :func:`inspect_mesh` found. Counts are numbers of vertices, faces or edges."""

    n_vertices: int
    n_faces: int
    duplicate_vertices: int
    unreferenced_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    non_manifold_edges: int
    boundary_edges: int
    components: int
    orientation_consistent: bool
    signed_volume: float
    self_intersecting_faces: int | None

    @property
    def closed(self) -> bool:
        return self.boundary_edges == 0

    def problems(self, require_closed: bool = True) -> list[str]:
        """Human-readable problems that prevent a signed distance (empty if none)."""
        out = []
        fixable = "; repair_mesh() fixes this"
        if self.duplicate_vertices:
            out.append(f"{self.duplicate_vertices} duplicate vertices (unwelded mesh){fixable}")
        if self.degenerate_faces:
            out.append(f"{self.degenerate_faces} degenerate (zero-area or repeated-index) faces{fixable}")
        if self.duplicate_faces:
            out.append(f"{self.duplicate_faces} duplicate faces{fixable}")
        if self.non_manifold_edges:
            out.append(f"{self.non_manifold_edges} non-manifold edges (shared by more than two faces); split or "
                       f"remove the extra sheets, e.g. pymeshlab meshing_repair_non_manifold_edges")
        if require_closed and self.boundary_edges:
            out.append(f"the surface is open ({self.boundary_edges} boundary edges): a signed distance needs a "
                       f"closed surface; close the holes (e.g. pymeshlab meshing_close_holes) or use a closed "
                       f"surface such as FreeSurfer's lh.pial / lh.white")
        if not self.orientation_consistent:
            out.append(f"face orientation is inconsistent{fixable}")
        elif self.signed_volume < 0:
            out.append(f"faces point inward (negative enclosed volume){fixable}")
        if self.self_intersecting_faces:
            out.append(f"{self.self_intersecting_faces} faces intersect other faces: the inside/outside sign is "
                       f"undefined there; fix them (e.g. FreeSurfer's surface fix, or pymeshlab "
                       f"meshing_remove_faces_by_selection after compute_selection_by_self_intersections_per_face "
                       f"and hole closing) or pass allow_self_intersections=True")
        return out


def validate_arrays(vertices, faces, name: str = "mesh"):
    """Float (V, 3) vertices and int64 (F, 3) faces, or a :class:`MeshError` naming the field.

    The one check of mesh arrays for every stage (meshes, sensors, level sets);
    ``faces=None`` checks vertices alone (a point cloud) and returns None for them.
    """
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise MeshError(f"{name}: vertices: expected a non-empty (V, 3) array, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.number):
        raise MeshError(f"{name}: vertices: expected numbers, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=float)
    bad = ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        raise MeshError(f"{name}: vertices: {int(bad.sum())} vertices have NaN or infinite coordinates "
                        f"(first: vertex {int(np.flatnonzero(bad)[0])})")
    if faces is None:
        return v, None
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise MeshError(f"{name}: faces: expected a non-empty (F, 3) array of triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not (np.issubdtype(f.dtype, np.floating) and np.all(f == np.round(f))):
            raise MeshError(f"{name}: faces: expected integer vertex indices, got dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    out = (f < 0) | (f >= len(v))
    if out.any():
        row = int(np.flatnonzero(out.any(axis=1))[0])
        raise MeshError(f"{name}: faces: {int(out.any(axis=1).sum())} faces index vertices outside [0, {len(v)}) "
                        f"(first: face {row} = {f[row].tolist()})")
    return v, f


def check_units(vertices, unit: str, name: str = "mesh", extent=(0.01, 1.0)) -> None:
    """Refuse coordinates whose bounding-box diagonal, in metres, lies outside ``extent``.

    The default range (1 cm to 1 m) holds every brain or head surface; a cortex in
    metres read as millimetres (diagonal ~0.2 mm) or the reverse fails it.
    """
    try:
        factor = length_factor(unit, f"{name}: unit")
    except ValueError as err:
        raise MeshError(str(err)) from None
    v = np.asarray(vertices, dtype=float)
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    metres = diag * factor
    if not extent[0] <= metres <= extent[1]:
        guesses = [e.name for e in LENGTH_UNITS.entries() if extent[0] <= diag * e.target <= extent[1]]
        hint = f"; if the coordinates are in {guesses[0]}, pass unit={guesses[0]!r}" if guesses else ""
        raise MeshError(f"{name}: the bounding box is {diag:.4g} {unit} across ({metres:.3g} m), outside the "
                        f"{extent[0]:g}-{extent[1]:g} m expected of an anatomical surface: the unit looks "
                        f"wrong{hint}")


def unique_rows(a):
    """``np.unique(a, axis=0, return_index=True, return_inverse=True, return_counts=True)``
    by one lexicographic sort (several times faster than numpy's structured sort)."""
    a = np.asarray(a)
    order = np.lexsort(a.T[::-1])
    srt = a[order]
    new = np.ones(len(a), dtype=bool)
    new[1:] = np.any(srt[1:] != srt[:-1], axis=1)
    group = np.cumsum(new) - 1
    inverse = np.empty(len(a), dtype=np.int64)
    inverse[order] = group
    starts = np.flatnonzero(new)
    return srt[starts], order[starts], inverse, np.diff(np.r_[starts, len(a)])


def _degenerate_faces(v, f) -> np.ndarray:
    """Mask of faces with a repeated vertex or (relative to the mesh's size) zero area."""
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    scale = max(float(np.linalg.norm(v.max(0) - v.min(0))), np.finfo(float).tiny)
    return repeated | (area2 <= 1e-14 * scale**2)


def _face_volumes(v, f) -> np.ndarray:
    """Six times the signed volume of the tetrahedron of each face with the centroid (sum: 6 x enclosed)."""
    a, b, c = (v[f[:, i]] - v.mean(0) for i in range(3))
    return np.einsum("ij,ij->i", a, np.cross(b, c))


def _edges(faces):
    """Undirected edges (E, 2) with the number of faces on each, and the directed half-edges."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges, _, _, counts = unique_rows(np.sort(half, axis=1))
    return edges, counts, half


def inspect_mesh(vertices, faces, self_intersections: bool = True, name: str = "mesh") -> MeshReport:
    """Measure the defects of a mesh (see :class:`MeshReport`); raises only for unusable arrays."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    v, f = validate_arrays(vertices, faces, name)
    dup_v = len(v) - len(unique_rows(v)[0])
    unref = len(v) - len(np.unique(f))
    degenerate = int(np.sum(_degenerate_faces(v, f)))
    dup_f = len(f) - len(unique_rows(np.sort(f, axis=1))[0])
    edges, counts, half = _edges(f)
    # consistent orientation: every interior manifold edge is traversed once in each direction
    dir_counts = unique_rows(half)[3]
    consistent = bool(np.all(dir_counts == 1))
    n = len(v)
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    used = np.zeros(n, bool)
    used[f.ravel()] = True
    n_comp, labels = connected_components(adj, directed=False)
    n_comp = len(np.unique(labels[used]))
    volume = float(_face_volumes(v, f).sum() / 6.0)
    n_self = None
    if self_intersections:
        n_self = len(self_intersecting_faces(v, f))
    return MeshReport(len(v), len(f), dup_v, unref, degenerate, dup_f, int(np.sum(counts > 2)),
                      int(np.sum(counts == 1)), int(n_comp), consistent, volume, n_self)


def components(faces, n_vertices: int) -> np.ndarray:
    """(V,) connected-component label of every vertex (-1 for vertices no face uses), numbered in
    the order of their first vertex."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = connected_components(adj, directed=False)
    used = np.unique(f)
    found, first = np.unique(labels[used], return_index=True)
    rank = np.empty(len(found), dtype=np.int64)
    rank[np.argsort(used[first])] = np.arange(len(found))  # components by their first vertex
    out = np.full(n_vertices, -1, dtype=np.int64)
    out[used] = rank[np.searchsorted(found, labels[used])]
    return out


def untangle(vertices, faces, max_iter: int = 20, name: str = "mesh"):
    """Move the vertices of self-intersecting faces until no face intersects another.

    Each round moves the vertices of the intersecting faces halfway to the centroid of
    their neighbours (a local Laplacian step; after five rounds their one-ring too).
    Vertices are moved, never added or removed, so per-vertex data still match. Meant
    for a few crossed faces (e.g. 4 of nilearn's right fsaverage5 hemisphere); a mesh
    whose intersections survive ``max_iter`` rounds is refused.

    Returns
    -------
    vertices : (V, 3) float64
    moved : (K,) int64
        The vertices that moved.
    displacement : float
        The largest distance a vertex moved.
    """
    import igl

    v0, f = validate_arrays(vertices, faces, name)
    v = v0.copy()
    adj = igl.adjacency_matrix(f).tocsr()
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1)
    for rounds in range(max_iter + 1):
        bad = self_intersecting_faces(v, f)
        if not len(bad):
            moved = np.flatnonzero(np.any(v != v0, axis=1))
            return v, moved, float(np.max(np.linalg.norm(v - v0, axis=1), initial=0.0))
        if rounds == max_iter:
            break
        move = np.unique(f[bad])
        if rounds >= 5:
            move = np.union1d(move, adj[move].indices)
        centroid = (adj @ v) / degree[:, None]
        v[move] = 0.5 * v[move] + 0.5 * centroid[move]
    raise MeshError(f"{name}: {len(bad)} faces still intersect after {max_iter} rounds of untangling; fix the "
                    f"surface (e.g. FreeSurfer's surface fix)")


def check_mesh(vertices, faces, *, require_closed: bool = True, allow_self_intersections: bool = False,
               name: str = "mesh") -> MeshReport:
    """Inspect a mesh and raise :class:`MeshError` listing every problem that blocks a signed distance.

    Unreferenced vertices and several components are reported, not refused.
    """
    report = inspect_mesh(vertices, faces, self_intersections=not allow_self_intersections, name=name)
    problems = report.problems(require_closed)
    if problems:
        raise MeshError(f"{name}: " + "; ".join(problems))
    return report


def repair_mesh(vertices, faces, name: str = "mesh"):
    """Safe repairs: weld identical vertices, drop degenerate and duplicate faces and unreferenced
    vertices, orient faces coherently per component and outward.

    Nothing here moves a vertex or invents a face, so holes, non-manifold edges and
    self-intersections are left for :func:`check_mesh` to report.

    Returns
    -------
    vertices : (V', 3) float64
    faces : (F', 3) int64
    repairs : list of str
        What was changed (empty if nothing).
    """
    import igl

    v, f = validate_arrays(vertices, faces, name)
    repairs = []
    unique, _, inverse, _ = unique_rows(v)
    if len(unique) < len(v):
        repairs.append(f"welded {len(v) - len(unique)} duplicate vertices")
        v, f = unique, inverse[f]
    bad = _degenerate_faces(v, f)
    if bad.any():
        repairs.append(f"removed {int(bad.sum())} degenerate faces")
        f = f[~bad]
    keep = unique_rows(np.sort(f, axis=1))[1]
    if len(keep) < len(f):
        repairs.append(f"removed {len(f) - len(keep)} duplicate faces")
        f = f[np.sort(keep)]
    if len(f) == 0:
        raise MeshError(f"{name}: no faces are left after removing degenerate ones")
    used = np.unique(f)
    if len(used) < len(v):
        repairs.append(f"removed {len(v) - len(used)} unreferenced vertices")
        remap = np.full(len(v), -1, np.int64)
        remap[used] = np.arange(len(used))
        v, f = v[used], remap[f]
    _, counts, half = _edges(f)
    if np.all(counts <= 2):
        dir_counts = unique_rows(half)[3]
        oriented, comp = igl.bfs_orient(f)
        comp = np.asarray(comp, dtype=np.int64).reshape(-1)
        if not np.all(dir_counts == 1):
            f = np.asarray(oriented, dtype=np.int64)
            repairs.append("re-oriented faces coherently")
        # outward: positive enclosed volume per component (a cavity nested inside another component
        # would be flipped too; cortical surfaces have none)
        vol = np.bincount(comp, _face_volumes(v, f))
        inward = vol[comp] < 0
        if inward.any():
            f = np.where(inward[:, None], f[:, ::-1], f)
            repairs.append(f"flipped {int(np.sum(vol < 0))} inward-facing components")
    return v, np.ascontiguousarray(f), repairs
