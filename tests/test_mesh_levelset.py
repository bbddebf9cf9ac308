"""Narrow-band level sets of meshes: distances, closest points, orientation, band extent, folds."""
import igl
import numpy as np
import pytest

from cortexflow.mesh import MeshError, default_spacing, mesh_level_set
from data_synth.surfaces import folded_sphere, icosphere


@pytest.fixture(scope="module")
def sphere4():
    v, f = icosphere(4)
    return v, f, mesh_level_set(v, f, spacing=0.1, unit="m")


def test_signed_distance_matches_the_sphere(sphere4):
    v, f, ls = sphere4
    x = ls.band.points
    r = np.linalg.norm(x, axis=1)
    # the icosphere lies between its smallest face-plane distance and the sphere
    n = igl.per_face_normals(v, f, np.array([0.0, 0.0, 1.0]))
    inner = np.min(np.einsum("ij,ij->i", n, v[f[:, 0]]))
    assert np.max(np.abs(ls.distance - (r - 1.0))) <= (1.0 - inner) + 1e-12
    assert 1.0 - inner < 2e-3  # so the check above is tight
    assert np.all(np.abs(ls.distance) <= ls.half_width * ls.spacing)


def test_band_is_the_shell_and_nothing_else(sphere4):
    _, _, ls = sphere4
    w = ls.half_width * ls.spacing
    shell = 4 / 3 * np.pi * ((1 + w) ** 3 - (1 - w) ** 3)
    assert abs(len(ls.band) * ls.spacing**3 / shell - 1) < 0.03
    # grid box is bounded by the mesh box plus the band margin, nodes only in the shell
    assert np.all(ls.band.grid.shape <= np.ceil((2 + 2 * w + 6 * ls.spacing) / ls.spacing) + 2)


def test_closest_points_and_normals(sphere4):
    v, f, ls = sphere4
    x = ls.band.points
    radial = x / np.linalg.norm(x, axis=1, keepdims=True)
    bm = ls.manifold
    c = bm.closest
    # closest points lie on the mesh (on their face)
    corners = v[f[ls.closest_face]]
    np.testing.assert_allclose(np.einsum("nij,ni->nj", corners, ls.barycentric), c, atol=1e-12)
    assert np.all(ls.barycentric >= -1e-6)
    # smooth projection: far closer to the sphere's radial projection than the polyhedral one
    poly = mesh_level_set(v, f, spacing=0.1, unit="m", projection="polyhedral")
    err_smooth = np.max(np.linalg.norm(c / np.linalg.norm(c, axis=1, keepdims=True) - radial, axis=1))
    pc = poly.manifold.closest
    err_poly = np.max(np.linalg.norm(pc / np.linalg.norm(pc, axis=1, keepdims=True) - radial, axis=1))
    assert err_smooth < 0.25 * err_poly
    assert ls.n_polyhedral == 0
    # normals: unit, outward, along x - c; tags: the unit outward normals
    nrm = bm.normals[:, :, 0]
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)
    assert np.min(np.einsum("ij,ij->i", nrm, radial)) > 0.99
    off = x - c
    far = np.abs(ls.distance) > 0.01
    cos = np.einsum("ij,ij->i", off[far], nrm[far]) / np.linalg.norm(off[far], axis=1)
    np.testing.assert_allclose(np.abs(cos), 1.0, atol=1e-6)
    assert np.min(np.einsum("ij,ij->i", bm.tags, radial)) > 0.99


def test_flipped_orientation_is_handled(sphere4):
    v, f, ls = sphere4
    flipped = mesh_level_set(v, f[:, ::-1], spacing=0.1, unit="m")
    np.testing.assert_allclose(flipped.distance, ls.distance, atol=1e-12)
    np.testing.assert_allclose(flipped.manifold.tags, ls.manifold.tags, atol=1e-12)
    with pytest.raises(MeshError, match="faces point inward"):
        mesh_level_set(v, f[:, ::-1], spacing=0.1, unit="m", repair=False)


def test_default_spacing_follows_edges_and_folds():
    v, f = icosphere(4)
    edge = np.median(igl.edge_lengths(v, f))
    assert default_spacing(v, f) == pytest.approx(edge / 2)
    fs = folded_sphere(gap=0.03, spacing=0.03)
    edge = np.median(igl.edge_lengths(fs.vertices, fs.faces))
    h = default_spacing(fs.vertices, fs.faces)
    assert edge / 8 <= h < edge / 2


def test_fold_report_on_known_sulcus():
    fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.03)
    ls = mesh_level_set(fs.vertices, fs.faces, spacing=0.05, unit="m")
    rep = ls.folds
    bank = fs.bank != 0
    # the ray from a bank vertex crosses the sulcus: the gap is the known one
    np.testing.assert_allclose(np.median(rep.gap_outside[bank]), fs.gap, rtol=1e-3)
    assert np.mean(rep.unresolved[bank]) > 0.98 and np.mean(rep.bands_touch[bank]) > 0.98
    rho = np.hypot(fs.vertices[:, 0], fs.vertices[:, 1])
    far = (np.abs(fs.vertices[:, 2]) > 0.5) & (fs.bank == 0)
    assert not np.any(rep.unresolved[far])
    # band nodes where tags differ by more than 90 degrees (the core's stencils are cut there):
    # about half between the banks, the rest at the lips (radius = gap < spacing), nowhere else
    p = rep.contact_points
    z = np.abs(p[:, 2])
    assert np.mean(z < fs.gap / 2 + ls.spacing) > 0.4
    assert np.all(z < fs.gap / 2 + fs.gap + rep.reach)
    assert np.all(np.hypot(p[:, 0], p[:, 1]) > rho[fs.bank == 1].min() - fs.gap - rep.reach)
    s = rep.summary()
    assert 0 < s["fraction_band_nodes_at_contact"] < 0.2
