"""Synthetic closed surfaces with known geometry, for tests and benchmarks.

- :func:`icosphere`: a subdivided icosahedron projected onto a sphere, with
  :func:`real_spherical_harmonic` as exact eigenfunctions of the Laplace-Beltrami
  operator (``Delta Y_lm = -l(l+1) Y_lm / R^2``).
- :func:`folded_sphere`: a sphere cut by ring-shaped sulci of exactly known gap
  and depth (a surface of revolution), the smallest "gyrified" surface on which two
  banks of a sulcus face each other closer than a narrow band's reach.

All outputs are plain arrays: vertices (V, 3) float64, faces (F, 3) int64,
oriented with outward normals.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cortexflow.synthetic import sphere_points  # noqa: F401  (re-exported: the benchmarks' sampler)

__all__ = ["icosphere", "real_spherical_harmonic", "FoldedSphere", "folded_sphere", "mesh_heat_reference",
           "sulcal_probe"]


def icosphere(subdivisions: int = 4, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """Icosahedron subdivided ``subdivisions`` times (midpoints) and projected onto a sphere.

    Returns
    -------
    vertices : (10 * 4**s + 2, 3) float64
    faces : (20 * 4**s, 3) int64, outward orientation
    """
    if subdivisions < 0:
        raise ValueError(f"icosphere: subdivisions must be >= 0, got {subdivisions}")
    t = (1.0 + np.sqrt(5.0)) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        v, f = _midpoint_subdivide(v, f)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * radius + np.asarray(center, dtype=float), f


def _midpoint_subdivide(v, f):
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = len(v) + inverse.reshape(3, -1).T  # columns: edge 01, 12, 20
    v = np.vstack([v, 0.5 * (v[unique[:, 0]] + v[unique[:, 1]])])
    a, b, c = f.T
    m01, m12, m20 = mid.T
    f = np.concatenate([np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
                        np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)])
    return v, f


def real_spherical_harmonic(l: int, m: int, points, center=(0.0, 0.0, 0.0)):
    """Orthonormal real spherical harmonic Y_lm evaluated at the directions of ``points``.

    ``m > 0`` gives the cosine type, ``m < 0`` the sine type. On a sphere of radius
    R, heat flow for time t multiplies Y_lm by ``exp(-l (l + 1) t / R**2)``.
    """
    from scipy.special import sph_harm_y

    if l < 0 or abs(m) > l:
        raise ValueError(f"real_spherical_harmonic: need l >= 0 and |m| <= l, got l={l}, m={m}")
    p = np.asarray(points, dtype=float) - np.asarray(center, dtype=float)
    r = np.linalg.norm(p, axis=1)
    theta = np.arccos(np.clip(p[:, 2] / r, -1.0, 1.0))
    phi = np.arctan2(p[:, 1], p[:, 0])
    y = sph_harm_y(l, abs(m), theta, phi)
    if m == 0:
        return y.real
    return np.sqrt(2.0) * (-1) ** m * (y.real if m > 0 else y.imag)


@dataclass(frozen=True)
class FoldedSphere:
    """A sphere with ring sulci and its ground truth.

    Attributes
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    gap : float
        Distance between the two flat banks of every sulcus.
    depth : float
        Radial extent of each bank, from the sphere down to the fundus.
    bank : (V,) int8
        ``+k`` on the upper (z larger) bank of sulcus k (1-based), ``-k`` on its lower
        bank, 0 elsewhere (crowns, lips and fundi).
    arclength : (V,) float64
        Arc length along the meridian profile from the north pole: the intrinsic
        coordinate; geodesic distance between points on one meridian.
    """

    vertices: np.ndarray
    faces: np.ndarray
    gap: float
    depth: float
    bank: np.ndarray
    arclength: np.ndarray


def folded_sphere(radius: float = 1.0, sulci=(0.0,), gap: float = 0.06, depth: float = 0.4,
                  lip_radius: float | None = None, spacing: float = 0.02) -> FoldedSphere:
    """A sphere of ``radius`` cut by horizontal ring sulci: two flat parallel banks ``gap`` apart.

    Each sulcus, centred at height ``z0`` (entries of ``sulci``), enters from the
    sphere at ``z0 +- gap/2`` through rounded lips of radius ``lip_radius``, runs
    inward as two annular banks of radial extent ``depth`` and closes with a
    half-circle fundus of radius ``gap/2``. The surface is a triangulated surface
    of revolution with edges close to ``spacing``.

    Parameters
    ----------
    radius, gap, depth, spacing : float
    sulci : sequence of float
        Heights of the sulci, increasing, well inside (-radius, radius).
    lip_radius : float, optional
        Default ``gap``.

    Returns
    -------
    FoldedSphere
    """
    lip = gap if lip_radius is None else float(lip_radius)
    sulci = np.sort(np.asarray(sulci, dtype=float))
    if gap <= 0 or depth <= 0 or spacing <= 0 or lip <= 0:
        raise ValueError("folded_sphere: gap, depth, spacing and lip_radius must be > 0")
    pieces = []  # (kind, data, bank label): 'arc' (centre, r, a0, a1) in the (rho, z) plane, 'line' (p0, p1)
    angle = np.pi / 2  # polar position on the big circle, measured from +rho axis in the (rho, z) plane
    for k, z0 in enumerate(sulci[::-1]):
        label = len(sulci) - k
        # upper lip: fillet of radius `lip` tangent to the sphere and to the line z = z0 + gap/2 (from above)
        zu = z0 + gap / 2
        cz = zu + lip
        crho = np.sqrt((radius - lip) ** 2 - cz ** 2)
        if not np.isfinite(crho) or crho - depth - gap / 2 <= 0.05 * radius:
            raise ValueError(f"folded_sphere: sulcus at z0={z0} does not fit (gap, depth, lip too large)")
        a_touch = np.arctan2(cz, crho)
        pieces.append(("arc", ((0.0, 0.0), radius, angle, a_touch), 0))
        pieces.append(("arc", ((crho, cz), lip, a_touch, -np.pi / 2), 0))
        rho_f = crho - depth
        pieces.append(("line", ((crho, zu), (rho_f, zu)), label))
        pieces.append(("arc", ((rho_f, z0), gap / 2, np.pi / 2, 3 * np.pi / 2), 0))
        zl = z0 - gap / 2
        cz2 = zl - lip
        crho2 = np.sqrt((radius - lip) ** 2 - cz2 ** 2)
        pieces.append(("line", ((rho_f, zl), (crho2, zl)), -label))
        a_touch2 = np.arctan2(cz2, crho2)
        pieces.append(("arc", ((crho2, cz2), lip, np.pi / 2, a_touch2), 0))
        if not np.isfinite(crho2) or a_touch2 > angle:
            raise ValueError(f"folded_sphere: sulcus at z0={z0} overlaps its neighbour or a pole")
        angle = a_touch2
    pieces.append(("arc", ((0.0, 0.0), radius, angle, -np.pi / 2), 0))
    rho, z, s, label = _sample_profile(pieces, spacing)
    vertices, faces, ring_of = _revolve(rho, z, spacing)
    return FoldedSphere(vertices, faces, float(gap), float(depth), label[ring_of].astype(np.int8), s[ring_of])


def _sample_profile(pieces, spacing):
    """Points along the profile at arc-length steps close to ``spacing``, pole to pole."""
    rho, z, s, lab = [], [], [], []
    total = 0.0
    for kind, data, label in pieces:
        if kind == "arc":
            (cr, cz), r, a0, a1 = data
            length = abs(a1 - a0) * r
            n = max(1, int(np.ceil(length / spacing)))
            a = a0 + (a1 - a0) * np.arange(n) / n
            pr, pz = cr + r * np.cos(a), cz + r * np.sin(a)
        else:
            (r0, z0), (r1, z1) = data
            length = np.hypot(r1 - r0, z1 - z0)
            n = max(1, int(np.ceil(length / spacing)))
            w = np.arange(n) / n
            pr, pz = r0 + (r1 - r0) * w, z0 + (z1 - z0) * w
        rho.append(pr)
        z.append(pz)
        s.append(total + length * np.arange(n) / n)
        lab.append(np.full(n, label))
        total += length
    rho, z, s, lab = (np.concatenate(a) for a in (rho, z, s, lab))
    # the profile starts on the axis (north pole); its end point, the south pole, closes it
    (cr, cz), r, _, a1 = pieces[-1][1]
    rho[0] = 0.0
    return np.r_[rho, 0.0], np.r_[z, cz + r * np.sin(a1)], np.r_[s, total], np.r_[lab, 0]


def _revolve(rho, z, spacing):
    """Triangulate the surface of revolution of a pole-to-pole profile (outward orientation)."""
    rings = []
    points = []
    for r, h in zip(rho, z):
        n = 1 if r < 1e-12 else max(6, int(np.ceil(2 * np.pi * r / spacing)))
        phi = 2 * np.pi * (np.arange(n) + 0.5 * (len(rings) % 2)) / n
        start = sum(len(p) for p in points)
        points.append(np.stack([r * np.cos(phi), r * np.sin(phi), np.full(n, h)], axis=1))
        rings.append((start, n, phi))
    faces = []
    for (sa, na, pa), (sb, nb, pb) in zip(rings[:-1], rings[1:]):
        faces.append(_zip_rings(sa, na, pa, sb, nb, pb))
    vertices = np.vstack(points)
    faces = np.vstack(faces).astype(np.int64)
    ring_of = np.repeat(np.arange(len(rings)), [r[1] for r in rings])
    # make the orientation outward: positive signed volume
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces, ring_of


def _zip_rings(sa, na, pa, sb, nb, pb):
    """Triangles between two consecutive rings (either may be a single pole point)."""
    if na == 1:
        j = np.arange(nb)
        return np.stack([np.full(nb, sa), sb + j, sb + (j + 1) % nb], axis=1)
    if nb == 1:
        i = np.arange(na)
        return np.stack([sa + i, np.full(na, sb), sa + (i + 1) % na], axis=1)
    tris = []
    i = j = 0
    while i < na or j < nb:
        # advance along the ring whose next point comes first in angle
        next_a = pa[(i + 1) % na] + 2 * np.pi * ((i + 1) // na)
        next_b = pb[(j + 1) % nb] + 2 * np.pi * ((j + 1) // nb)
        if j >= nb or (i < na and next_a <= next_b):
            tris.append((sa + i % na, sb + j % nb, sa + (i + 1) % na))
            i += 1
        else:
            tris.append((sa + i % na, sb + j % nb, sb + (j + 1) % nb))
            j += 1
    return np.array(tris, dtype=np.int64)


def mesh_heat_reference(vertices, faces, values, time: float, refine: int = 0, steps: int = 80):
    """Mesh-intrinsic heat flow, the reference for the band: exp(t Delta) by Crank-Nicolson on
    libigl's cotangent Laplacian with the Voronoi mass matrix.

    Parameters
    ----------
    vertices, faces : arrays
    values : (V,) or (V, m) array
        Initial values at the vertices (the mesh's piecewise-linear function).
    time : float
    refine : int
        Midpoint subdivisions before solving: the same polyhedral surface and the
        same piecewise-linear initial function on a finer mesh, which removes the
        coarse mesh's own discretisation error.
    steps : int
        Crank-Nicolson steps.

    Returns
    -------
    (V,) or (V, m) array at the original vertices.
    """
    import igl
    from scipy.sparse.linalg import splu

    v = np.asarray(vertices, dtype=float)
    u = np.asarray(values, dtype=float)
    cols = u.reshape(len(v), -1)
    f = np.asarray(faces, dtype=np.int64)
    if refine:
        # linear attributes ride along with the coordinates through midpoint subdivision
        both, f = igl.upsample(np.column_stack([v, cols]), f, int(refine))
        v, cols = both[:, :3].copy(), both[:, 3:]
    L = igl.cotmatrix(v, f).tocsc()
    M = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).tocsc()
    dt = float(time) / steps
    lu = splu((M - 0.5 * dt * L).tocsc())
    B = (M + 0.5 * dt * L).tocsr()
    out = cols.copy()
    for _ in range(steps):
        out = lu.solve(B @ out)
    return out[: len(vertices)].reshape(u.shape)


def sulcal_probe(vertices, faces, gap_outside, gap_range=(0.5, 3.0), n_seeds=30, bump_radius=4.0,
                 min_separation=15.0, seed=0):
    """Bumps on one bank of narrow sulci and the vertices of the opposite banks, for leak tests.

    Seeds are vertices whose outward ray meets the opposite bank within
    ``gap_range``; each carries a bump exp(-g^2 / (2 (bump_radius/2)^2)) in the
    graph-geodesic distance g, cut at ``bump_radius``. The opposite bank of a seed
    is the set of vertices within two gaps of the ray's hit point that are more than
    ``min_separation`` away from it along the mesh (so only a leak across the gap
    can reach them within a short diffusion time).

    Returns
    -------
    u0 : (V,) bumps
    opposite : (V,) bool
    seeds : (K,) int
    """
    import igl
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    graph = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(v), len(v))).tocsr()
    graph = graph.maximum(graph.T)
    normals = np.asarray(igl.per_vertex_normals(v, f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA))
    rng = np.random.default_rng(seed)
    candidates = rng.permutation(np.flatnonzero((gap_outside >= gap_range[0]) & (gap_outside <= gap_range[1])))
    u0 = np.zeros(len(v))
    opposite = np.zeros(len(v), dtype=bool)
    taken = np.zeros(len(v), dtype=bool)
    seeds = []
    for s in candidates:
        if len(seeds) == n_seeds:
            break
        if taken[s]:
            continue
        dist = dijkstra(graph, indices=s, limit=2 * min_separation)
        hit = v[s] + gap_outside[s] * normals[s]
        across = (np.linalg.norm(v - hit, axis=1) <= 2 * gap_outside[s]) & (dist > min_separation)
        if not across.any() or (taken & across).any() or (opposite & (dist <= min_separation)).any():
            continue
        near = dist <= bump_radius
        u0[near] = np.maximum(u0[near], np.exp(-dist[near] ** 2 / (2 * (bump_radius / 2) ** 2)))
        opposite |= across
        taken |= dist <= min_separation
        seeds.append(s)
    return u0, opposite, np.array(seeds, dtype=np.int64)
