"""Vertex values <-> band: constant along normals, round trip O(h^2)."""
import numpy as np
import pytest

from cortexflow.mesh import mesh_level_set
from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band
from data_synth.surfaces import icosphere, real_spherical_harmonic


@pytest.fixture(scope="module")
def sphere5():
    return icosphere(5)


def test_vertex_values_are_constant_along_normals(sphere5):
    v, f = sphere5
    ls = mesh_level_set(v, f, spacing=0.1, unit="m")
    u = vertex_to_band(ls, v[:, 2])  # the linear function z
    # barycentric on the closest face: equals z at the closest point exactly
    np.testing.assert_allclose(u, ls.manifold.closest[:, 2], atol=1e-12)
    # and nearly the exact radial extension z / r of the sphere
    x = ls.band.points
    assert np.max(np.abs(u - x[:, 2] / np.linalg.norm(x, axis=1))) < 2e-3
    two = vertex_to_band(ls, np.stack([v[:, 2], -v[:, 0]], axis=1))
    assert two.shape == (len(ls.band), 2)
    np.testing.assert_allclose(two[:, 0], u)


def test_round_trip_is_second_order(sphere5):
    v, f = sphere5
    y = np.stack([real_spherical_harmonic(3, 1, v), real_spherical_harmonic(2, -2, v)], axis=1)
    errors = []
    for h in (0.2, 0.1):
        ls = mesh_level_set(v, f, spacing=h, unit="m")
        back = band_to_vertices(ls, vertex_to_band(ls, y))
        errors.append(np.max(np.abs(back - y)) / np.max(np.abs(y)))
    assert errors[1] < 2e-3
    assert errors[0] / errors[1] > 3.0  # O(h^2) (cubic interpolation: better, down to the mesh's own error)


def test_transfer_rejects_wrong_shapes(sphere5):
    v, f = sphere5
    ls = mesh_level_set(v, f, spacing=0.2, unit="m")
    with pytest.raises(ValueError, match=r"vertex_to_band: values: expected shape \(10242,\)"):
        vertex_to_band(ls, np.zeros(5))
    with pytest.raises(ValueError, match="band_to_vertices: u: 1 entries are NaN"):
        u = np.zeros(len(ls.band))
        u[3] = np.nan
        band_to_vertices(ls, u)
