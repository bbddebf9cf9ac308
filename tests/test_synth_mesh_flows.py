"""The FEM references of the benchmarks (data_synth.mesh_flows) against known solutions."""
import numpy as np
import pytest

from cortexflow.mesh.subdivision import midpoint_subdivision
from data_synth.mesh_flows import butterfly_subdivision, mesh_flow_reference
from data_synth.surfaces import icosphere, mesh_heat_reference, real_spherical_harmonic


def test_heat_reference_matches_the_cotangent_one_and_the_sphere():
    v, f = icosphere(3)
    y = real_spherical_harmonic(2, 1, v)
    t = 0.05
    sol = mesh_flow_reference(v, f, y, "heat", t, refine=1)
    np.testing.assert_allclose(sol.at_vertices(len(v))[:, 0], mesh_heat_reference(v, f, y, t, refine=1), atol=1e-10)
    exact = np.exp(-6 * t) * y
    assert np.linalg.norm(sol.at_vertices(len(v))[:, 0] - exact) <= 0.05 * np.linalg.norm(exact - y)
    # the solution anywhere on a face: at a corner it is the vertex value
    corner = np.eye(3)[np.zeros(len(f), dtype=int)]
    np.testing.assert_allclose(sol.at(np.arange(len(f)), corner)[:, 0], sol.u[f[:, 0], 0], atol=1e-12)


@pytest.mark.parametrize("flow", ["beltrami", "tv"])
def test_nonlinear_references_reduce_to_heat_where_they_should(flow):
    v, f = icosphere(3)
    y = real_spherical_harmonic(1, 0, v)
    heat = mesh_flow_reference(v, f, y, "heat", 0.05, refine=0, steps=20).u
    # Beltrami with beta -> 0 is the heat flow; TV with a large epsilon is heat slowed by 1 / epsilon
    if flow == "beltrami":
        out = mesh_flow_reference(v, f, y, "beltrami", 0.05, refine=0, steps=20, beta=1e-4).u
    else:
        out = mesh_flow_reference(v, f, y, "tv", 0.05 * 100.0, refine=0, steps=20, epsilon=100.0).u
    np.testing.assert_allclose(out, heat, atol=1e-5)
    # and a steep Beltrami flow (beta large) moves less than heat
    slow = mesh_flow_reference(v, f, y, "beltrami", 0.05, refine=0, steps=20, beta=10.0).u
    assert np.linalg.norm(slow - y[:, None]) < 0.5 * np.linalg.norm(heat - y[:, None])


def test_butterfly_reference_is_on_a_smoother_surface_through_the_same_vertices():
    """The butterfly subdivision keeps the vertices, the connectivity and the parameters of the midpoint one
    and puts the new vertices on a smooth surface: on an icosphere much nearer the sphere."""
    v, f = icosphere(2)
    mid, smooth = midpoint_subdivision(v, f, 2), butterfly_subdivision(v, f, 2)
    np.testing.assert_array_equal(smooth.faces, mid.faces)
    np.testing.assert_array_equal(smooth.parent, mid.parent)
    np.testing.assert_array_equal(smooth.vertices[:len(v)], v)
    off_mid = np.abs(np.linalg.norm(mid.vertices, axis=1) - 1).max()
    off_smooth = np.abs(np.linalg.norm(smooth.vertices, axis=1) - 1).max()
    assert off_smooth < 0.2 * off_mid
    # and its area (what the intrinsic flows feel) is nearer the sphere's
    areas = [0.5 * np.linalg.norm(np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]],
                                           m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]]), axis=1).sum()
             for m in (mid, smooth)]
    assert abs(areas[1] - 4 * np.pi) < 0.2 * abs(areas[0] - 4 * np.pi)
    y = real_spherical_harmonic(2, 1, v)
    t = 0.05
    with pytest.raises(ValueError, match="surface must be one of"):
        mesh_flow_reference(v, f, y, "heat", t, surface="loop")
