import numpy as np
import pytest

from cortexflow.sensors import fit_sphere, interpolation_operator, spline_g, spline_operator
from data_synth.eeg import fsaverage_montage

interp = pytest.importorskip("mne.channels.interpolation")


@pytest.fixture(scope="module")
def sensors():
    return fsaverage_montage().positions


@pytest.mark.parametrize("alpha", [1e-5, 1e-8])
def test_equals_mne_interpolation_matrix(sensors, alpha):
    rng = np.random.default_rng(1)
    center = fit_sphere(sensors)[0]
    targets = center + rng.normal(size=(40, 3)) * 0.05
    ours = spline_operator(sensors, targets, sphere=center, regularization=alpha)
    theirs = interp._make_interpolation_matrix(sensors - center, targets - center, alpha=alpha)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6)
    assert np.abs(ours - theirs).max() < 1e-6 * np.abs(theirs).max()


@pytest.mark.parametrize("stiffness, n_terms", [(4, 50), (3, 7), (2.5, 100)])
def test_g_equals_mne(stiffness, n_terms):
    x = np.linspace(-1, 1, 101)
    np.testing.assert_allclose(spline_g(x, stiffness, n_terms), interp._calc_g(x, stiffness, n_terms), rtol=1e-12)


def test_scd_equals_mne_csd(sensors):
    mne = pytest.importorskip("mne")
    names = fsaverage_montage().names
    center, radius, _ = fit_sphere(sensors)
    info = mne.create_info(list(names), 100.0, "eeg")
    info.set_montage(mne.channels.make_dig_montage(dict(zip(names, sensors)), coord_frame="head"))
    ident = mne.EvokedArray(np.eye(len(names)), info, verbose="error")
    csd = mne.preprocessing.compute_current_source_density(ident, sphere=(*center, radius), verbose="error").data
    ours = spline_operator(sensors, sensors, sphere=(*center, radius), scd=True)
    np.testing.assert_allclose(ours, csd, rtol=0, atol=1e-6 * np.abs(csd).max())


def test_spline_reproduces_constants_and_interpolates(sensors):
    op = spline_operator(sensors, sensors, regularization=0.0)
    np.testing.assert_allclose(op, np.eye(len(sensors)), atol=1e-6)
    rng = np.random.default_rng(2)
    np.testing.assert_allclose(spline_operator(sensors, rng.normal(size=(10, 3))).sum(axis=1), 1.0, atol=1e-10)


def test_fit_sphere_recovers_cap():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(64, 3))
    d[:, 2] = np.abs(d[:, 2])  # upper half only, like a cap
    pts = np.array([0.01, -0.02, 0.04]) + 0.09 * d / np.linalg.norm(d, axis=1, keepdims=True)
    c, r, res = fit_sphere(pts)
    np.testing.assert_allclose(c, [0.01, -0.02, 0.04], atol=1e-12)
    assert r == pytest.approx(0.09) and res < 1e-12


def test_spline_parameter_errors(sensors):
    with pytest.raises(ValueError, match="stiffness"):
        spline_operator(sensors, sensors, stiffness=1)
    with pytest.raises(ValueError, match="n_terms"):
        spline_operator(sensors, sensors, n_terms=0)
    with pytest.raises(ValueError, match="sphere"):
        spline_operator(sensors, sensors, sphere=(0, 0))


def test_operator_through_public_api_uses_mm_vertices(sensors):
    from data_synth.eeg import fsaverage5_cortex

    V, _ = fsaverage5_cortex("white_matter")
    montage = fsaverage_montage()
    a = interpolation_operator(montage, V[:500], method="spline").matrix
    b = interpolation_operator(montage, V[:500] * 1e-3, method="spline", surface_unit="m").matrix
    np.testing.assert_allclose(a, b, atol=1e-12)
