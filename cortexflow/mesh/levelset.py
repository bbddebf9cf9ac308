"""The level set of a closed triangle mesh on a narrow band of a grid.

:func:`mesh_level_set` finds the grid nodes within the band's half-width of the
mesh by coarse-to-fine pruning of grid cells against the triangles (distances from
libigl's AABB tree, only ever near the surface), then evaluates libigl's signed
distance, closest points and closest faces at those nodes alone. Work and memory
are proportional to the band, never to the bounding box.

The result carries a :class:`cortexflow.manifold.BandedManifold` whose normals
are the unit gradient of the level-set function and whose tags are the unit
outward normals at the closest points: nodes of opposite banks of a sulcus have
opposite tags, so the flows' stencils and interpolation never mix them. :func:`fold_report`
says where the banks come closer than the band's reach.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np

from ..core import TAG_MIN_DOT, BandedManifold, required_half_width
from ..core.grid import Band, Grid, nodes_near
from .checks import check_mesh, repair_mesh
from .subdivision import midpoint_subdivision, to_children

__all__ = ["MeshLevelSet", "FoldReport", "mesh_level_set", "default_spacing", "fold_report", "surface_gaps",
           "vertex_normals"]

_CHUNK = 250_000  # band nodes per batch of the smooth projection


@dataclass
class FoldReport:
    """Where two banks of the surface are closer than the band resolves.

    Attributes
    ----------
    spacing, reach : float
        Grid spacing and band half-width (mesh units).
    gap_outside, gap_inside : (V,) float64
        Distance from each vertex to the next crossing of the surface along the
        outward (across a sulcus) and inward (across a gyrus) vertex normal;
        ``inf`` where the ray leaves the mesh.
    bands_touch : (V,) bool
        ``min(gap) < 2 * reach``: the bands of the two banks meet, nodes there
        belong to whichever bank is closer.
    unresolved : (V,) bool
        ``min(gap) < 4 * spacing``: a cubic interpolation stencil (4 nodes wide) on
        one bank reaches nodes of the other; only the tags keep them apart and the
        accuracy there is lower.
    contact_nodes : (K,) int64
        Band nodes with an axis neighbour whose tag has a dot product below the
        manifold's ``tag_min_dot`` with theirs (the stencils are cut there; empty
        if the report was made without a band).
    contact_points : (K, 3) float64
        Their coordinates.
    """

    spacing: float
    reach: float
    gap_outside: np.ndarray
    gap_inside: np.ndarray
    bands_touch: np.ndarray
    unresolved: np.ndarray
    contact_nodes: np.ndarray
    contact_points: np.ndarray
    n_band: int = 0

    def to_arrays(self) -> dict:
        """The report as plain arrays (see :meth:`from_arrays`)."""
        return {name: np.asarray(getattr(self, name)) for name in self.__dataclass_fields__}

    @classmethod
    def from_arrays(cls, arrays) -> "FoldReport":
        scalars = {"spacing": float, "reach": float, "n_band": int}
        return cls(**{name: scalars[name](arrays[name]) if name in scalars else np.asarray(arrays[name])
                      for name in cls.__dataclass_fields__})

    def summary(self) -> dict:
        """Fractions as plain numbers (for logs, HDF5 attributes and JSON)."""
        return {"spacing": self.spacing, "reach": self.reach,
                "fraction_vertices_bands_touch": float(np.mean(self.bands_touch)),
                "fraction_vertices_unresolved": float(np.mean(self.unresolved)),
                "fraction_band_nodes_at_contact": len(self.contact_nodes) / self.n_band if self.n_band else 0.0}


@dataclass
class MeshLevelSet:
    """A mesh's signed distance on a narrow band, ready for the flows.

    Attributes
    ----------
    manifold : BandedManifold
        Closest points, unit normals (N, 3, 1) and tags (N, 3) of the band nodes.
    distance : (N,) float64
        Signed distance (negative inside, for outward-oriented faces).
    closest_face : (N,) int64
        Face of the closest point.
    barycentric : (N, 3) float64
        Barycentric coordinates of the closest point on that face.
    vertices, faces : arrays
        The (repaired) mesh the band was built from.
    spacing, half_width : float
        Grid spacing and band half-width in mesh units.
    unit : str
    folds : FoldReport
    n_polyhedral : int
        Nodes whose closest point stayed the polyhedral one (the smooth projection
        along interpolated vertex normals failed there; see Notes of
        :func:`mesh_level_set`).
    normal_subdivisions : int
        Midpoint subdivisions of the faces the projection's normal field was
        interpolated on (0 for the polyhedral projection).
    vertex_labels, node_labels : (V,) and (N,) int32, optional
        With a mask (:meth:`with_mask`): 1 inside, 0 outside; the manifold never mixes labels.
    """

    manifold: BandedManifold
    distance: np.ndarray
    closest_face: np.ndarray
    barycentric: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    spacing: float
    half_width: float
    unit: str
    folds: FoldReport
    n_polyhedral: int = 0
    normal_subdivisions: int = 0
    vertex_labels: np.ndarray | None = None
    node_labels: np.ndarray | None = None

    @property
    def band(self) -> Band:
        return self.manifold.band

    def with_mask(self, mask) -> "MeshLevelSet":
        """The same level set split by a vertex mask (V,) into two sheets that never exchange values
        (see :mod:`cortexflow.mesh.masks`): nodes take the label of their closest face's corner
        nearest to their closest point."""
        from dataclasses import replace

        from .masks import as_mask, node_labels

        inside = as_mask(mask, len(self.vertices), f"{self.manifold.name}: mask").astype(np.int32)
        labels = node_labels(self.faces, self.closest_face, self.barycentric, inside)
        m = self.manifold
        manifold = BandedManifold(m.band, m.closest, m.normals, tags=m.tags, name=m.name, tag_min_dot=m.tag_min_dot,
                                  labels=labels)
        return replace(self, manifold=manifold, vertex_labels=inside, node_labels=labels)

    def vertex_tags(self) -> np.ndarray:
        """The tags of the vertices when the band is sampled there: their normals."""
        return vertex_normals(self.vertices, self.faces)

    _ARRAYS = ("distance", "closest_face", "barycentric", "vertices", "faces")

    def to_arrays(self) -> dict:
        """Everything that defines the level set, as a flat dict of arrays (for a cache or an ``.npz``);
        :meth:`from_arrays` rebuilds it without recomputing anything."""
        out = {f"manifold.{k}": v for k, v in self.manifold.to_arrays().items()}
        out.update({f"folds.{k}": v for k, v in self.folds.to_arrays().items()})
        out.update({k: getattr(self, k) for k in self._ARRAYS})
        out.update(spacing=np.float64(self.spacing), half_width=np.float64(self.half_width),
                   unit=np.str_(self.unit), n_polyhedral=np.int64(self.n_polyhedral),
                   normal_subdivisions=np.int64(self.normal_subdivisions))
        return out

    @classmethod
    def from_arrays(cls, arrays) -> "MeshLevelSet":
        def part(prefix):
            return {k[len(prefix):]: arrays[k] for k in arrays if k.startswith(prefix)}

        return cls(BandedManifold.from_arrays(part("manifold.")), *(np.asarray(arrays[k]) for k in cls._ARRAYS),
                   float(arrays["spacing"]), float(arrays["half_width"]), str(arrays["unit"]),
                   FoldReport.from_arrays(part("folds.")), int(arrays["n_polyhedral"]),
                   int(arrays.get("normal_subdivisions", 0)))


def vertex_normals(vertices, faces) -> np.ndarray:
    """Unit area-weighted vertex normals (outward for outward-oriented faces)."""
    return np.asarray(igl.per_vertex_normals(vertices, faces, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA))


def _surface_gaps(vertices, faces, normals):
    """Distances along +normal and -normal from every vertex to the next crossing of the mesh."""
    tree = igl.AABB()
    tree.init(vertices, faces)
    scale = np.linalg.norm(vertices.max(0) - vertices.min(0))
    out = []
    for sign in (1.0, -1.0):
        d = sign * normals
        # start just off the surface so the ray does not hit the vertex's own faces
        _, t, _ = tree.intersect_ray_first(vertices, faces, vertices + 1e-7 * scale * d, np.ascontiguousarray(d))
        out.append(np.where(np.isfinite(t) & (t >= 0), t, np.inf))
    return out


def surface_gaps(vertices, faces):
    """(gap_outside, gap_inside): per vertex, the distance along the outward and the inward
    vertex normal to the next crossing of the surface (``inf`` where the ray leaves it)."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    return tuple(_surface_gaps(v, f, vertex_normals(v, f)))


def _normal_levels(vertices, faces, spacing: float) -> int:
    """Default ``normal_subdivisions``: the most that keep the subdivided median edge at least two spacings long."""
    ratio = float(np.median(igl.edge_lengths(vertices, faces))) / (2 * spacing)
    return int(np.floor(np.log2(ratio))) if ratio >= 1 else 0


def default_spacing(vertices, faces, gaps=None) -> float:
    """A grid spacing that resolves the mesh: half the median edge length, made finer (down to
    an eighth of it) where 5% of the vertices see the opposite bank closer than four spacings.

    On fsaverage5's left pial surface (median edge 3.0 mm, 5% of the gaps below 3.0 mm)
    this gives 0.75 mm. ``gaps``: :func:`surface_gaps` if already computed.
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    edge = float(np.median(igl.edge_lengths(v, f)))
    gaps = np.minimum(*(surface_gaps(v, f) if gaps is None else gaps))
    gaps = gaps[np.isfinite(gaps)]
    h = edge / 2
    if len(gaps):
        h = min(h, float(np.quantile(gaps, 0.05)) / 4)
    return float(np.clip(h, edge / 8, edge / 2))


def _band_nodes(vertices, faces, grid: Grid, reach: float):
    """Nodes within ``reach`` of the mesh, their signed distances, closest faces and points.

    Candidates come from the coarse-to-fine pruning of :func:`cortexflow.core.grid.nodes_near`
    (unsigned distances from libigl's AABB tree); the candidates get the signed distance.
    """
    tree = igl.AABB()
    tree.init(vertices, faces)
    cells = nodes_near(grid, lambda c: np.sqrt(tree.squared_distance(vertices, faces, c)[0]), reach)
    points = grid.coordinates(cells)
    sd, face, closest, _ = igl.signed_distance(points, vertices, faces, igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    keep = np.abs(sd) <= reach
    flat = grid.flat_index(cells[keep])
    order = np.argsort(flat)
    return flat[order], sd[keep][order], face[keep][order].astype(np.int64), closest[keep][order]


def _barycentric(points, vertices, faces, face):
    """Barycentric coordinates (N, 3) of points in the plane of their faces."""
    a, b, c = (vertices[faces[face, i]] for i in range(3))
    e1, e2, w = b - a, c - a, points - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((e1, e1), (e1, e2), (e2, e2)))
    d20, d21 = np.einsum("ij,ij->i", w, e1), np.einsum("ij,ij->i", w, e2)
    den = d00 * d11 - d01 * d01
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - w1 - w2, w1, w2], axis=1)


def _cross(a, b):
    """Cross products of (3, N) column stacks."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _smooth_projection(x, vertices, faces, vnormals, face, closest, sd, iters=5, hops=6, tol=1e-7):
    """Refine polyhedral closest points to points c on the mesh with x - c along the
    interpolated vertex normal at c (Phong projection).

    The polyhedral closest-point map tilts by the angle between adjacent faces, an
    error of order distance x edge length that does not vanish as the grid is
    refined; along interpolated normals it is of order distance x edge^2. Newton on
    (barycentric coordinates, normal offset) per face, moving to the neighbouring
    face when the solution leaves the face. Nodes where that fails (focal points,
    no convergence, the search running out of hops) keep the polyhedral closest point.

    Returns the face (N,) and barycentric coordinates (N, 3) of the new closest
    points, and a mask (N,) of the nodes where the refinement failed.
    """
    tt = np.asarray(igl.triangle_triangle_adjacency(faces)[0], dtype=np.int64)
    face = face.copy()
    bary = _barycentric(closest, vertices, faces, face)
    s = sd.copy()
    done = np.zeros(len(x), dtype=bool)
    failed = np.zeros(len(x), dtype=bool)
    scale = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    # (3, N) component stacks: every operation below runs on contiguous rows
    xt = np.ascontiguousarray(x.T)
    vt, nt = np.ascontiguousarray(vertices.T), np.ascontiguousarray(vnormals.T)
    for _ in range(hops):
        todo = np.flatnonzero(~done)
        if not len(todo):
            break
        fi = faces[face[todo]].T
        a, b, c = vt[:, fi[0]], vt[:, fi[1]], vt[:, fi[2]]
        na, m1, m2 = nt[:, fi[0]], nt[:, fi[1]] - nt[:, fi[0]], nt[:, fi[2]] - nt[:, fi[0]]
        e1, e2 = b - a, c - a
        target = xt[:, todo] - a
        w1, w2 = bary[todo, 1].copy(), bary[todo, 2].copy()
        st = s[todo]
        ok = np.ones(len(todo), dtype=bool)
        for _ in range(iters):
            n = na + w1 * m1 + w2 * m2
            r = target - (w1 * e1 + w2 * e2 + st * n)
            c0, c1 = e1 + st * m1, e2 + st * m2
            x12 = _cross(c1, n)
            det = (c0 * x12).sum(0)
            ok &= np.abs(det) > 1e-12 * (e1 * e1).sum(0) * np.sqrt((e2 * e2).sum(0))
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            w1 += (r * x12).sum(0) * inv
            w2 += (c0 * _cross(r, n)).sum(0) * inv
            st += (c0 * _cross(c1, r)).sum(0) * inv
        n = na + w1 * m1 + w2 * m2
        r = target - (w1 * e1 + w2 * e2 + st * n)
        ok &= np.sqrt((r * r).sum(0)) <= 1e-9 * scale
        full = np.stack([1 - w1 - w2, w1, w2], axis=1)
        inside = ok & np.all(full >= -tol, axis=1)
        bary[todo[ok]] = full[ok]
        s[todo[ok]] = st[ok]
        done[todo[inside]] = True
        # leave across the edge opposite the most negative coordinate (TT column j is edge (j, j+1))
        leave = ok & ~inside
        move = todo[leave]
        k = np.argmin(full[leave], axis=1)
        nxt = tt[face[move], (k + 1) % 3]
        face[move] = np.where(nxt >= 0, nxt, face[move])
        p = np.einsum("nij,ni->nj", vertices[faces[face[move]]], np.clip(full[leave], 0, None))
        bary[move] = _barycentric(p, vertices, faces, face[move])
        failed[todo[~ok]] = True
        done[todo[~ok]] = True
    return face, bary, ~done | failed


def mesh_level_set(vertices, faces, spacing: float | None = None, *, half_width: float | None = None,
                   unit: str = "mm", repair: bool = True, allow_self_intersections: bool = False,
                   projection: str = "smooth", tag_by: str = "normal", tag_min_dot: float = TAG_MIN_DOT,
                   normal_subdivisions: int | None = None, name: str = "mesh", gaps=None) -> MeshLevelSet:
    """The narrow-band level set of a closed triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) array
    faces : (F, 3) int array
    spacing : float, optional
        Grid spacing in mesh units; default :func:`default_spacing`.
    half_width : float, optional
        Band half-width in units of ``spacing``; default
        ``cortexflow.manifold.required_half_width(3, 2)`` (about 4.74), which closes
        the stencils of every flow.
    unit : str
        Length unit of the coordinates (recorded, not converted).
    repair : bool
        Apply :func:`cortexflow.mesh.checks.repair_mesh` first (welding, degenerate
        faces, orientation). The band's vertices/faces are the repaired ones.
    allow_self_intersections : bool
        Build the band even if faces intersect (the sign is unreliable there).
    projection : {"smooth", "polyhedral"}
        How band nodes project onto the mesh. "smooth" (default): along the
        interpolated vertex normals (Phong projection), which makes closest points
        and normals vary smoothly across edges, so that a coarse mesh of a smooth
        surface acts like the smooth surface. "polyhedral": libigl's exact closest
        points on the triangles (the level sets of the true distance to the
        polyhedron).
    tag_by : {"normal", "face"}
        Tags that keep opposite banks apart: the node's unit normal (default; it
        turns smoothly across the mesh's edges, so only genuinely opposite sheets
        are separated) or the outward normal of the closest face (which also cuts
        the stencils at every crease sharper than 90 degrees).
    tag_min_dot : float
        Nodes whose tags have a smaller dot product are never mixed (default 0:
        sheets whose normals are more than 90 degrees apart face each other).
    normal_subdivisions : int, optional
        Midpoint subdivisions of the faces over which the smooth projection's normal
        field is interpolated linearly (see Notes). Default: the most that keep the
        subdivided median edge at least two spacings long (fsaverage5's pial surface:
        1 from h = 0.76 mm to 0.38 mm, 0 above), 0 for meshes finer than that.
    name : str
        For messages.
    gaps : tuple of (V,) arrays, optional
        :func:`surface_gaps` of the (repaired) mesh, if already computed.

    Returns
    -------
    MeshLevelSet

    Notes
    -----
    The smooth projection moves each node along a continuous field of normals to
    the point of the mesh it projects to. Interpolating the vertex normals over
    whole faces tilts that field away from the face normals everywhere, by up to
    half the angle between adjacent faces; data constant along tilted normals
    diffuse as if the face were shorter in the direction of the tilt (by the
    cosine of the tilt), so a coarse, sharply folded polyhedron's heat flow comes
    out too fast and locally distorted. With one midpoint subdivision the field is
    interpolated over the four sub-triangles, with the area-weighted normal of the
    two adjacent faces at every edge midpoint: the middle sub-triangle is nearly
    orthogonal to its face, the tilt is confined to half an edge around the edges
    and vertices, and the field still turns over at least two grid spacings, which
    the cubic extension resolves. Closest points stay on the given faces either way.

    Raises
    ------
    MeshError
        The mesh is empty, has NaN coordinates or bad indices, is open,
        non-manifold or self-intersecting (see :func:`cortexflow.mesh.checks.check_mesh`).

    Examples
    --------
    >>> from data_synth.surfaces import icosphere
    >>> v, f = icosphere(4)
    >>> ls = mesh_level_set(v, f, spacing=0.1, unit="m")
    >>> bool(abs(ls.distance).max() <= ls.half_width)
    True
    """
    if projection not in ("smooth", "polyhedral"):
        raise ValueError(f"{name}: projection must be 'smooth' or 'polyhedral', got {projection!r}")
    if tag_by not in ("normal", "face"):
        raise ValueError(f"{name}: tag_by must be 'normal' or 'face', got {tag_by!r}")
    if repair:
        vertices, faces, _ = repair_mesh(vertices, faces, name)
    check_mesh(vertices, faces, require_closed=True, allow_self_intersections=allow_self_intersections, name=name)
    v = np.ascontiguousarray(vertices, dtype=float)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if gaps is None:
        gaps = surface_gaps(v, f)  # the ray casts serve the spacing and the fold report
    h = default_spacing(v, f, gaps) if spacing is None else float(spacing)
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"{name}: spacing must be a positive number, got {spacing!r}")
    width = required_half_width(3, 2) if half_width is None else float(half_width)
    reach = width * h
    grid = Grid.covering(v.min(0), v.max(0), h, margin=reach + 3 * h)
    flat, sd, face, closest = _band_nodes(v, f, grid, reach)
    band = Band(grid, flat)
    x = band.points
    levels = 0
    face_s, bary_s, lost = face.copy(), np.zeros((len(x), 3)), np.ones(len(x), dtype=bool)
    normals = np.zeros((len(x), 3))
    if projection == "smooth":
        levels = _normal_levels(v, f, h) if normal_subdivisions is None else int(normal_subdivisions)
        if levels < 0:
            raise ValueError(f"{name}: normal_subdivisions must be >= 0, got {normal_subdivisions!r}")
        sub = midpoint_subdivision(v, f, levels)
        vn = vertex_normals(sub.vertices, sub.faces)
        start, _ = to_children(face, _barycentric(closest, v, f, face), len(f), levels)
        # in chunks: the Newton temporaries are a few dozen (3, n) arrays
        for i in range(0, len(x), _CHUNK):
            part = slice(i, i + _CHUNK)
            fs, bs, lost[part] = _smooth_projection(x[part], sub.vertices, sub.faces, vn, start[part], closest[part],
                                                    sd[part], hops=6 << levels)
            # grad d: the interpolated normal the node was projected along
            normals[part] = np.einsum("nij,ni->nj", vn[sub.faces[fs]], bs)
            face_s[part], bary_s[part] = sub.to_parents(fs, bs)
    bary_p = np.clip(_barycentric(closest, v, f, face), 0.0, None)
    bary = np.where(lost[:, None], bary_p / bary_p.sum(1, keepdims=True), bary_s)
    face = np.where(lost, face, face_s)
    closest = np.einsum("nij,ni->nj", v[f[face]], bary)
    face_normals = np.asarray(igl.per_face_normals(v, f, np.array([0.0, 0.0, 1.0])))[face]
    # for the few polyhedral fall-backs (x - c) / d, or the face normal on the surface itself
    on_surface = np.abs(sd) < 1e-9 * h
    poly = np.where(on_surface[:, None], face_normals, (x - closest) / np.where(on_surface, 1.0, sd)[:, None])
    normals = np.where(lost[:, None], poly, normals)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    tags = normals if tag_by == "normal" else face_normals
    manifold = BandedManifold(band, closest, normals[:, :, None], tags=tags, name=name, tag_min_dot=tag_min_dot)
    folds = fold_report(v, f, h, reach, band=band, tags=tags, min_dot=manifold.tag_min_dot, gaps=gaps)
    return MeshLevelSet(manifold, sd, face, bary, v, f, h, width, unit, folds, int(lost.sum()), levels)


def fold_report(vertices, faces, spacing: float, reach: float, band: Band | None = None,
                tags=None, min_dot: float = TAG_MIN_DOT, gaps=None) -> FoldReport:
    """Where the banks of a surface come closer than a band of ``reach`` on a grid of ``spacing``.

    Per vertex, rays along the outward and inward vertex normal measure the gap to
    the next bank; with a band and its tags, nodes whose axis neighbours carry a tag
    with a dot product below ``min_dot`` mark where the two banks' bands meet.
    ``gaps``: :func:`surface_gaps` if already computed.
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    out_gap, in_gap = surface_gaps(v, f) if gaps is None else gaps
    gap = np.minimum(out_gap, in_gap)
    contact = np.zeros(0, dtype=np.int64)
    if band is not None and tags is not None:
        nb = band.neighbors
        dots = np.einsum("nj,nkj->nk", tags, tags[np.maximum(nb, 0)])
        contact = np.flatnonzero(np.any((nb >= 0) & (dots < min_dot), axis=1))
    points = band.points[contact] if band is not None else np.zeros((0, 3))
    return FoldReport(float(spacing), float(reach), out_gap, in_gap, gap < 2 * reach, gap < 4 * spacing,
                      contact, points, len(band) if band is not None else 0)
