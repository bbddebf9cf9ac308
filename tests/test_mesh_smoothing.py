"""The whole path mesh -> band -> flow -> vertices against exact and mesh-intrinsic references."""
import igl
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import expm_multiply

from cortexflow import BandedManifold, Heat, regularize
from cortexflow.mesh import mesh_level_set
from cortexflow.mesh.smoothing import as_frames, fwhm_to_time, smooth_vertex_values
from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band
from data_synth.surfaces import folded_sphere, icosphere, real_spherical_harmonic


def cotan_heat(vertices, faces, u0, time):
    """Mesh-intrinsic reference: exp(t M^-1 L) u0 with libigl's cotangent Laplacian and Voronoi mass."""
    L = igl.cotmatrix(vertices, faces)
    M = igl.massmatrix(vertices, faces, igl.MASSMATRIX_TYPE_VORONOI)
    return expm_multiply(time * (sp.diags(1.0 / M.diagonal()) @ L), u0)


def test_spherical_harmonics_decay_exactly():
    v, f = icosphere(6)
    y = np.stack([real_spherical_harmonic(1, 0, v), real_spherical_harmonic(2, 1, v)], axis=1)
    t = 0.1
    out, info = smooth_vertex_values(v, f, y, "heat", time=t, spacing=0.05, unit="m")
    assert out.shape == (1, len(v), 2)
    for j, l in enumerate((1, 2)):
        exact = np.exp(-l * (l + 1) * t) * y[:, j]
        assert np.max(np.abs(out[0, :, j] - exact)) / np.max(np.abs(exact)) <= 2e-3
    assert info["spacing"] == 0.05 and info["band_size"] > 40_000 and info["flow"] == "heat"
    assert info["folds"]["fraction_vertices_unresolved"] == 0.0


def test_frames_and_fwhm():
    v, f = icosphere(3)
    y = real_spherical_harmonic(1, 1, v)
    frames = np.stack([y, 2 * y])[:, :, None]  # (T=2, V, 1)
    t = fwhm_to_time(0.3)
    assert t == pytest.approx(0.09 / (16 * np.log(2)))
    out, info = smooth_vertex_values(v, f, frames, "heat", fwhm=0.3, spacing=0.1, unit="m")
    assert info["time"] == pytest.approx(t) and info["fwhm"] == 0.3
    assert out.shape == (2, len(v), 1)
    np.testing.assert_allclose(out[1], 2 * out[0], rtol=1e-10, atol=1e-12)
    single, _ = smooth_vertex_values(v, f, y, "heat", time=t, spacing=0.1, unit="m")
    np.testing.assert_allclose(single[0], out[0], atol=1e-12)
    # degree-1 harmonic on the unit sphere: e^{-2t}, up to the coarse mesh's error
    np.testing.assert_allclose(single[0, :, 0], np.exp(-2 * t) * y, atol=2e-2 * np.abs(y).max())
    with pytest.raises(ValueError, match="either time or fwhm"):
        smooth_vertex_values(v, f, y, "heat", time=1.0, fwhm=0.3, unit="m")
    with pytest.raises(ValueError, match="fwhm is defined for the heat flow only"):
        smooth_vertex_values(v, f, y, "tv", fwhm=0.3, unit="m")
    with pytest.raises(ValueError, match=r"expected shape \(642,\), \(642, m\), \(T, 642\) or \(T, 642, m\)"):
        as_frames(np.zeros((3, 5)), len(v))


def test_no_leak_across_a_narrow_sulcus():
    # gap 0.06 is just over one grid spacing; the band reaches 0.24 on either side of each bank
    fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.02)
    v, f = fs.vertices, fs.faces
    rho = np.hypot(v[:, 0], v[:, 1])
    u0 = ((fs.bank == 1) & (rho > 0.65) & (rho < 0.85)).astype(float)
    t = 0.005
    ls = mesh_level_set(v, f, spacing=0.05, unit="m")
    assert ls.folds.unresolved[fs.bank != 0].mean() > 0.98
    band = band_to_vertices(ls, regularize(ls.manifold, vertex_to_band(ls, u0), Heat(), t).u)[:, 0]
    ref = cotan_heat(v, f, u0, t)
    lower = fs.bank == -1
    assert band[lower].max() <= ref[lower].max() + 0.02 * np.ptp(u0)
    # the indicator did diffuse along its own bank
    rim = (fs.bank == 1) & (((rho > 0.6) & (rho < 0.64)) | ((rho > 0.86) & (rho < 0.9)))
    assert band[rim].mean() > 0.1 and ref[rim].mean() > 0.1
    # and the test can fail: without bank tags the same band mixes the banks
    bm = ls.manifold
    untagged = BandedManifold(bm.band, bm.closest, bm.normals)
    leak = untagged.sample(regularize(untagged, vertex_to_band(ls, u0), Heat(), t).u, v)[:, 0]
    assert np.max(np.abs(leak[lower] - ref[lower])) > 0.03 * np.ptp(u0)
