"""Mesh-intrinsic references for the flows: heat, total variation and Beltrami by linear finite
elements on a midpoint-subdivided polyhedron.

The subdivided mesh is the same polyhedron and carries the same piecewise-linear initial
function, so refining removes the coarse mesh's own discretisation error; the solution is
kept on the whole refined mesh (:class:`MeshSolution`), so it can be evaluated anywhere on the
polyhedron (at the band's closest points, for instance), not only at the original vertices.

Discretisation (P1 elements, gradients constant per face, lumped Voronoi mass M):

- heat: ``M u_t = -K u`` with K the cotangent stiffness matrix;
- total variation (the package's ``PHarmonic(1, epsilon)``): ``M u_t = -K(a) u``, the stiffness
  weighted per face by ``a = 1 / sqrt(|grad u|^2 + epsilon^2)``;
- Beltrami, one channel (``Beltrami(beta)``): ``u_t = gamma^-1/2 div(grad u / gamma^1/2)`` with
  ``gamma = 1 + beta^2 |grad u|^2``, i.e. ``M_g u_t = -K(gamma^-1/2) u`` where M_g is the mass
  weighted by the area-averaged ``gamma^1/2`` at the vertices.

``surface="butterfly"`` solves on a smooth surface through the same vertices instead: the same
subdivided connectivity and parameters (parent face, barycentric coordinates), with the new
vertices placed by pymeshlab's butterfly scheme level by level (interpolating: the original
vertices stay; smooth where the valences are regular, as on fsaverage's icosahedral meshes). It
tells an error that comes from the facets' sharp edges from one of the flow itself.

Time stepping is Crank-Nicolson; for the nonlinear flows the coefficients of a step are taken
at the extrapolated midpoint state (3 u_n - u_{n-1}) / 2 (second order; each step's symmetric
positive definite system solved by Jacobi-preconditioned conjugate gradients to a relative
residual of 1e-12; heat: one factorisation for all steps).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cortexflow.mesh.subdivision import Subdivision, midpoint_subdivision, to_children

__all__ = ["MeshSolution", "mesh_flow_reference", "butterfly_subdivision", "subdivided_values"]

FLOWS = ("heat", "tv", "beltrami")
SURFACES = ("polyhedron", "butterfly")
SOLVE_TOLERANCE = 1e-12  # relative residual of the nonlinear flows' conjugate-gradient solves


@dataclass
class MeshSolution:
    """A flow's solution on the subdivided polyhedron.

    Attributes
    ----------
    subdivision : cortexflow.mesh.subdivision.Subdivision
    n_faces : int
        Faces of the original mesh.
    u0, u : (V', m) arrays
        Initial values and the solution at the end time, at the refined vertices (the first V
        are the original vertices).
    """

    subdivision: Subdivision
    n_faces: int
    u0: np.ndarray
    u: np.ndarray

    def at_vertices(self, n_vertices: int) -> np.ndarray:
        """The solution at the original vertices, (V, m)."""
        return self.u[:n_vertices]

    def at(self, face, bary, which: str = "u") -> np.ndarray:
        """The piecewise-linear solution (or ``which="u0"``, the initial values) at points given by
        original face and barycentric coordinates, (P, m)."""
        cf, cb = to_children(face, bary, self.n_faces, self.subdivision.levels)
        values = self.u if which == "u" else self.u0
        return np.einsum("nkm,nk->nm", values[self.subdivision.faces[cf]], cb)


def _stiffness(cot, faces, n, weight):
    """Cotangent stiffness matrix (positive semidefinite) with one weight per face."""
    import scipy.sparse as sp

    # cot[f, k]: half the cotangent of the angle opposite edge k = (k+1, k+2) of face f
    i = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    j = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    w = (cot * weight[:, None]).T.reshape(-1)
    off = sp.coo_matrix((-w, (i, j)), shape=(n, n))
    off = (off + off.T).tocsr()
    return (sp.diags(-np.asarray(off.sum(axis=1)).ravel()) + off).tocsc()


def _face_gradients(v, f, u, area2):
    """Per-face gradients (F, 3, m) of the piecewise-linear function u (V, m)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    normal = np.cross(b - a, c - a) / area2[:, None]
    # grad of the hat function of a corner: (normal x opposite edge) / (2 area)
    grads = [np.cross(normal, c - b), np.cross(normal, a - c), np.cross(normal, b - a)]
    return sum(g[:, :, None] * u[f[:, k]][:, None, :] for k, g in enumerate(grads)) / area2[:, None, None]


def _butterfly_level(v, f):
    """One butterfly subdivision of (v, f) with the vertices numbered as :func:`midpoint_subdivision` does."""
    from cortexflow.mesh import meshlab

    vb, fb = meshlab.butterfly_level(v, f)
    n = len(v)
    unique = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    if len(vb) != n + len(unique) or not np.array_equal(vb[:n], v):
        raise RuntimeError("butterfly_subdivision: pymeshlab did not split every edge once and keep the vertices")
    # a new vertex is the one of its edge: its two neighbours among the old vertices
    pairs = np.concatenate([fb[:, [i, j]] for i in range(3) for j in range(3) if i != j])
    pairs = np.unique(pairs[(pairs[:, 0] >= n) & (pairs[:, 1] < n)], axis=0)
    ends = pairs[:, 1].reshape(-1, 2)
    if not np.array_equal(pairs[::2, 0], pairs[1::2, 0]) or len(ends) != len(vb) - n:
        raise RuntimeError("butterfly_subdivision: a new vertex is not on exactly one edge")
    rank = np.searchsorted(unique[:, 0] * n + unique[:, 1], ends.min(1) * n + ends.max(1))
    out = np.empty_like(vb)
    out[:n] = v
    out[n + rank] = vb[pairs[::2, 0]]
    return out


def butterfly_subdivision(vertices, faces, levels: int) -> Subdivision:
    """:func:`midpoint_subdivision`'s connectivity and parameters, vertices on the butterfly surface."""
    sub = midpoint_subdivision(vertices, faces, levels)
    v, f = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    for _ in range(levels):
        level = midpoint_subdivision(v, f, 1)
        v, f = _butterfly_level(v, f), level.faces
    return Subdivision(v, sub.faces, sub.parent, sub.corners, sub.levels)


def subdivided_values(sub: Subdivision, faces, values) -> np.ndarray:
    """The piecewise-linear function of vertex ``values`` (V, m) on ``faces`` at the vertices of ``sub``, (V', m):
    every corner's value from its parent face (any face of a vertex gives the same value)."""
    f0 = np.asarray(faces, dtype=np.int64)
    u0 = np.asarray(values, dtype=float)
    out = np.empty((len(sub.vertices), u0.shape[1]))
    for k in range(3):
        out[sub.faces[:, k]] = np.einsum("nk,nkm->nm", sub.corners[:, k], u0[f0[sub.parent]])
    return out


def mesh_flow_reference(vertices, faces, values, flow: str, time: float, refine: int = 2, steps: int = 80,
                        beta: float = 1.0, epsilon: float = 1e-2, surface: str = "polyhedron") -> MeshSolution:
    """Solve a flow on the polyhedron subdivided ``refine`` times, from its piecewise-linear values.

    Parameters
    ----------
    vertices, faces : arrays
    values : (V,) or (V, m) array
        Initial values at the vertices; channels are independent (one channel per column).
    flow : {"heat", "tv", "beltrami"}
    time : float
        In the mesh unit squared, as for :func:`cortexflow.regularize`.
    refine : int
        Midpoint subdivisions.
    steps : int
        Crank-Nicolson steps.
    beta, epsilon : float
        Beltrami's beta, total variation's epsilon.
    surface : {"polyhedron", "butterfly"}
        The polyhedron itself, or the butterfly surface through its vertices (module docstring).

    Returns
    -------
    MeshSolution
    """
    import igl
    import scipy.sparse as sp
    from scipy.sparse.linalg import cg, splu

    if flow not in FLOWS:
        raise ValueError(f"mesh_flow_reference: flow must be one of {FLOWS}, got {flow!r}")
    v0 = np.asarray(vertices, dtype=float)
    f0 = np.asarray(faces, dtype=np.int64)
    u0 = np.asarray(values, dtype=float).reshape(len(v0), -1)
    if surface not in SURFACES:
        raise ValueError(f"mesh_flow_reference: surface must be one of {SURFACES}, got {surface!r}")
    sub = (midpoint_subdivision if surface == "polyhedron" else butterfly_subdivision)(v0, f0, refine)
    v, f = sub.vertices, sub.faces
    cols = subdivided_values(sub, f0, u0)
    n = len(v)
    cot = np.asarray(igl.cotmatrix_entries(v, f))
    area2 = np.asarray(igl.doublearea(v, f))
    mass = np.asarray(igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal())
    dt = float(time) / steps
    out = cols.copy()
    if flow == "heat":
        K = _stiffness(cot, f, n, np.ones(len(f)))
        M = sp.diags(mass)
        lu = splu((M + 0.5 * dt * K).tocsc())
        B = (M - 0.5 * dt * K).tocsr()
        for _ in range(steps):
            out = lu.solve(B @ out)
        return MeshSolution(sub, len(f0), cols, out)
    # nonlinear flows: channel by channel (their coefficients depend on the channel)
    for j in range(out.shape[1]):
        u, prev = cols[:, j].copy(), None
        for _ in range(steps):
            mid = u if prev is None else 1.5 * u - 0.5 * prev
            g2 = np.sum(_face_gradients(v, f, mid[:, None], area2)[:, :, 0] ** 2, axis=1)
            if flow == "tv":
                weight, m_diag = 1.0 / np.sqrt(g2 + epsilon**2), mass
            else:
                root = np.sqrt(1.0 + beta**2 * g2)
                weight = 1.0 / root
                # area-weighted average of gamma^1/2 over a vertex's faces
                num = np.bincount(f.ravel(), weights=np.repeat(area2 * root, 3), minlength=n)
                den = np.bincount(f.ravel(), weights=np.repeat(area2, 3), minlength=n)
                m_diag = mass * num / den
            K = _stiffness(cot, f, n, weight)
            M = sp.diags(m_diag)
            # M + dt/2 K is symmetric positive definite and, at these steps, well conditioned: conjugate
            # gradients with its diagonal converge in tens of iterations where a factorisation per step
            # took 20 s on the pial surface subdivided twice
            A = (M + 0.5 * dt * K).tocsr()
            new, info = cg(A, (M - 0.5 * dt * K) @ u, x0=u, rtol=SOLVE_TOLERANCE, atol=0.0,
                           M=sp.diags(1.0 / A.diagonal()), maxiter=5000)
            if info != 0:
                raise RuntimeError(f"mesh_flow_reference: the {flow} step's conjugate gradients did not converge")
            prev, u = u, new
        out[:, j] = u
    return MeshSolution(sub, len(f0), cols, out)
