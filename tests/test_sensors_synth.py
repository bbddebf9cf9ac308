import numpy as np
import pytest
from numpy.polynomial import legendre

from cortexflow.sensors import fit_sphere
from data_synth.eeg import SphereHead, fsaverage_montage, simulate_eeg, sphere_leadfield

R, SIGMA = 0.09, 0.33


@pytest.fixture(scope="module")
def electrodes():
    d = np.random.default_rng(0).normal(size=(30, 3))
    return R * d / np.linalg.norm(d, axis=1, keepdims=True)


def _monopole_series(electrodes, r0, n_terms=600):
    """Neumann function of the insulated sphere on its boundary (Legendre series)."""
    b = np.linalg.norm(r0)
    n = np.arange(1, n_terms + 1)
    coef = (2 * n + 1) / n * (b / R) ** n / R
    return legendre.legval(electrodes @ r0 / (R * b), np.r_[0.0, coef]) / (4 * np.pi * SIGMA)


def test_homogeneous_formula_equals_series_gradient(electrodes):
    r0 = np.array([0.01, 0.02, 0.05])
    lead = sphere_leadfield(electrodes, r0[None], SphereHead(np.zeros(3), R, SIGMA))[:, 0]
    h = 1e-7
    numeric = np.stack([(_monopole_series(electrodes, r0 + h * e) - _monopole_series(electrodes, r0 - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(lead, numeric, rtol=0, atol=1e-7 * np.abs(lead).max())


def test_centred_dipole_is_three_times_infinite_medium(electrodes):
    q = np.array([0.0, 0.0, 1e-8])
    lead = sphere_leadfield(electrodes, [[0.0, 0.0, 1e-9]], SphereHead(np.zeros(3), R, SIGMA))[:, 0]
    expected = 3 * electrodes @ q / (4 * np.pi * SIGMA * R**3)
    np.testing.assert_allclose(lead @ q, expected, rtol=1e-6)


def test_mne_sphere_with_equal_conductivities_matches(electrodes):
    pytest.importorskip("mne")
    center = np.array([0.0, 0.01, 0.03])
    dipoles = center + np.array([[0.01, 0.02, 0.04], [0.0, -0.03, 0.02]])
    ours = sphere_leadfield(center + electrodes, dipoles, SphereHead(center, R, SIGMA))
    head = SphereHead(center, R, SIGMA, "mne-sphere", shells=((0.95, 1.0), (SIGMA, SIGMA)))
    theirs = sphere_leadfield(center + electrodes, dipoles, head)
    np.testing.assert_allclose(theirs, ours, rtol=0, atol=1e-6 * np.abs(ours).max())


def test_simulation_ground_truth_and_noise():
    eeg = simulate_eeg(n_dipoles=2, n_times=400, noise=1e-6, seed=3)
    assert eeg.signals.data.shape == eeg.clean.shape == (64, 400)
    np.testing.assert_allclose(eeg.potentials_at(eeg.montage.positions), eeg.clean, rtol=1e-10, atol=1e-20)
    # the same potentials from points in millimetres and at other radii on the same rays
    pts = eeg.head.center + 0.5 * (eeg.montage.positions - eeg.head.center)
    np.testing.assert_allclose(eeg.potentials_at(pts * 1e3, unit="mm"), eeg.clean, rtol=1e-10, atol=1e-20)
    residual = eeg.signals.data - eeg.clean
    assert residual.std() == pytest.approx(1e-6, rel=0.05)
    # dipoles are normal to the cortex, 20 nA m, and strictly inside the head
    np.testing.assert_allclose(np.linalg.norm(eeg.dipole_moments, axis=1), 20e-9, rtol=1e-6)
    assert np.all(np.linalg.norm(eeg.dipole_positions - eeg.head.center, axis=1) < eeg.head.radius - 0.01)
    # microvolt-scale scalp potentials
    assert 1e-7 < np.abs(eeg.clean).max() < 1e-4


def test_simulation_input_errors():
    with pytest.raises(ValueError, match="outside the head sphere"):
        sphere_leadfield(np.eye(3) * R, [[0.0, 0.0, 0.2]], SphereHead(np.zeros(3), R))
    with pytest.raises(ValueError, match="time_courses must have shape"):
        simulate_eeg(n_dipoles=2, n_times=10, time_courses=np.zeros((3, 10)))
    with pytest.raises(ValueError, match="model must be"):
        sphere_leadfield(np.eye(3) * R, [[0.0, 0.0, 0.01]], SphereHead(np.zeros(3), R, model="bem"))


def test_fsaverage_montage_is_a_real_64_channel_cap():
    import mne

    m = fsaverage_montage()
    assert len(m) == 64 and m.names[0] == "Fp1"
    assert set(m.names) == set(mne.channels.make_standard_montage("biosemi64").ch_names)
    # the positions are fsaverage_1005's own, in metres, on a head-sized sphere around the fsaverage5 brain
    ref = mne.channels.make_standard_montage("fsaverage_1005").get_positions()["ch_pos"]
    np.testing.assert_array_equal(m.positions, np.array([ref[n] for n in m.names]))
    centre, radius, residual = fit_sphere(m.positions)
    assert 0.07 < radius < 0.11 and residual < 0.1 * radius
    cz, oz, t7, t8 = (m.positions[m.names.index(n)] for n in ("Cz", "Oz", "T7", "T8"))
    assert cz[2] > oz[2] and cz[2] > t7[2] and t7[0] < 0 < t8[0]  # Cz on top, T7 left, T8 right
