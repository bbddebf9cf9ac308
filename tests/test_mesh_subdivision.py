"""Midpoint subdivision with parent faces, and the level set's normal field interpolated on it."""
import numpy as np
import pytest

from cortexflow.mesh import MeshLevelSet, mesh_level_set
from cortexflow.mesh.subdivision import midpoint_subdivision, to_children
from data_synth.surfaces import icosphere


@pytest.mark.parametrize("levels", [0, 1, 2])
def test_subdivision_is_the_same_polyhedron_and_points_map_both_ways(levels):
    v, f = icosphere(1)
    sub = midpoint_subdivision(v, f, levels)
    assert len(sub.faces) == len(f) * 4 ** levels
    np.testing.assert_array_equal(sub.vertices[:len(v)], v)
    # every corner of a child is the point of its parent face at the recorded coordinates
    np.testing.assert_allclose(sub.vertices[sub.faces], np.einsum("nkj,njd->nkd", sub.corners, v[f[sub.parent]]),
                               atol=1e-14)
    rng = np.random.default_rng(0)
    face = rng.integers(len(f), size=500)
    bary = rng.dirichlet(np.ones(3), size=500)
    child, cb = to_children(face, bary, len(f), levels)
    assert np.all(cb >= -1e-12)
    np.testing.assert_allclose(np.einsum("nkd,nk->nd", sub.vertices[sub.faces[child]], cb),
                               np.einsum("nkd,nk->nd", v[f[face]], bary), atol=1e-12)
    back_face, back_bary = sub.to_parents(child, cb)
    np.testing.assert_array_equal(back_face, face)
    np.testing.assert_allclose(back_bary, bary, atol=1e-12)


def test_normal_field_on_subdivided_faces_keeps_closest_points_on_the_given_faces():
    v, f = icosphere(2)  # median edge about 0.3: at h = 0.05 the default subdivides once
    ls = mesh_level_set(v, f, spacing=0.05, unit="m")
    assert ls.normal_subdivisions == 1
    assert mesh_level_set(v, f, spacing=0.1, unit="m").normal_subdivisions == 0
    assert ls.n_polyhedral <= 0.001 * len(ls.band)
    c = ls.manifold.closest
    np.testing.assert_allclose(np.einsum("nij,ni->nj", v[f[ls.closest_face]], ls.barycentric), c, atol=1e-12)
    assert np.all(ls.barycentric >= -1e-6)
    # grad d: unit, outward and along x - c, as with the normals interpolated over whole faces
    x, nrm = ls.band.points, ls.manifold.normals[:, :, 0]
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)
    far = np.abs(ls.distance) > 0.01
    off = x[far] - c[far]
    cos = np.einsum("ij,ij->i", off, nrm[far]) / np.linalg.norm(off, axis=1)
    np.testing.assert_allclose(np.abs(cos), 1.0, atol=1e-6)
    radial = c / np.linalg.norm(c, axis=1, keepdims=True)
    assert np.min(np.einsum("ij,ij->i", nrm, radial)) > 0.98
    assert MeshLevelSet.from_arrays(ls.to_arrays()).normal_subdivisions == 1
    with pytest.raises(ValueError, match="normal_subdivisions must be >= 0"):
        mesh_level_set(v, f, spacing=0.1, unit="m", normal_subdivisions=-1)
