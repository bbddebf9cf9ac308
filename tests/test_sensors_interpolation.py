import h5py
import numpy as np
import pytest
import scipy.sparse as sp

from cortexflow.sensors import (METHODS, Montage, Signals, apply_operator, fit_sphere, interpolation_operator,
                                leave_one_out, project_to_surface)
from data_synth.eeg import fsaverage_montage, simulate_eeg
from data_synth.surfaces import icosphere, real_spherical_harmonic

DEGREES = (1, 2, 3, 4)


@pytest.fixture(scope="module")
def montage():
    return fsaverage_montage()


@pytest.fixture(scope="module")
def scalp(montage):
    center, radius, _ = fit_sphere(montage.positions)
    V, F = icosphere(3, radius, center)
    return center, V, F


@pytest.fixture(scope="module")
def harmonic_errors(montage, scalp):
    """Relative RMS leave-one-out error per method and degree (mean over orders m)."""
    center, V, F = scalp
    lm = [(l, m) for l in DEGREES for m in range(-l, l + 1)]
    Y = np.stack([real_spherical_harmonic(l, m, montage.positions, center) for l, m in lm], axis=1)
    degree = np.array([l for l, _ in lm])
    out = {}
    for method in METHODS:
        P = leave_one_out(montage, Y, method, vertices=V, faces=F, surface_unit="m")
        err = np.sqrt(((P - Y) ** 2).mean(axis=0) / (Y**2).mean(axis=0))
        out[method] = np.array([err[degree == l].mean() for l in DEGREES])
    return out


@pytest.mark.parametrize("method", ["spline", "surface-harmonic", "surface-biharmonic"])
def test_solved_methods_reproduce_constants(montage, scalp, method):
    """Splines and surface interpolants solve a system: their rows sum to 1 only if the solve is right."""
    _, V, F = scalp
    op = interpolation_operator(montage, V, F, method, surface_unit="m")
    assert op.shape == (len(V), len(montage)) and op.ch_names == montage.names
    np.testing.assert_allclose(np.asarray(op.matrix.sum(axis=1)).ravel(), 1.0, atol=1e-8)


@pytest.mark.parametrize("method, k, power", [("nearest", None, 2.0), ("idw", None, 2.0), ("idw", 4, 3.0)])
def test_weighted_methods_match_a_brute_force_evaluation(montage, scalp, method, k, power):
    """Nearest and inverse-distance weights against their definition, sensor by sensor."""
    center, V, F = scalp
    op = interpolation_operator(montage, V, F, method, surface_unit="m", k=k, power=power)
    assert sorted(METHODS) == sorted(["spline", "surface-harmonic", "surface-biharmonic", "nearest", "idw"])
    e_s = montage.positions - center
    e_s /= np.linalg.norm(e_s, axis=1, keepdims=True)
    e_v = V - center
    e_v /= np.linalg.norm(e_v, axis=1, keepdims=True)
    chord = np.linalg.norm(e_v[:, None, :] - e_s[None, :, :], axis=2)  # (V, C)
    expected = np.zeros_like(chord)
    for i, row in enumerate(chord):
        if method == "nearest":
            expected[i, np.argmin(row)] = 1.0
            continue
        near = np.argsort(row)[: (len(row) if k is None else k)]
        w = 1.0 / row[near] ** power
        expected[i, near] = w / w.sum()
    np.testing.assert_allclose(op.matrix.toarray(), expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("method", ["surface-harmonic", "surface-biharmonic"])
def test_surface_methods_interpolate_at_projections(montage, scalp, method):
    _, V, F = scalp
    op = interpolation_operator(montage, V, F, method, surface_unit="m")
    B, _ = project_to_surface(montage.positions, V, F)
    np.testing.assert_allclose(B @ op.matrix, np.eye(len(montage)), atol=1e-8)


def test_radial_and_nearest_projection_agree_on_a_sphere(montage, scalp):
    center, V, F = scalp
    a, pa = project_to_surface(montage.positions, V, F, "nearest")
    b, pb = project_to_surface(montage.positions, V, F, "radial", origin=center)
    # on a fine sphere both land within a fraction of a triangle of each other
    assert np.linalg.norm(pa - pb, axis=1).max() < 0.01


def test_fast_surface_leave_one_out_equals_refitting(montage):
    center, radius, _ = fit_sphere(montage.positions)
    V, F = icosphere(2, radius, center)
    values = np.random.default_rng(0).normal(size=(len(montage), 2))
    for method in ("surface-harmonic", "surface-biharmonic"):
        fast = leave_one_out(montage, values, method, vertices=V, faces=F, surface_unit="m")
        B, _ = project_to_surface(montage.positions, V, F)
        slow = np.empty_like(values)
        for i, name in enumerate(montage.names):
            op = interpolation_operator(montage.exclude([name]), V, F, method, surface_unit="m")
            slow[i] = B[i] @ (op.matrix @ np.delete(values, i, axis=0))
        np.testing.assert_allclose(fast, slow, rtol=1e-6, atol=1e-9)


def test_leave_one_out_harmonics_rank_the_methods(harmonic_errors):
    e = harmonic_errors
    # splines reproduce low degrees almost exactly and beat every baseline at every degree
    assert e["spline"][0] < 1e-3 and e["spline"][1] < 0.05
    for method in ("nearest", "idw", "surface-harmonic"):
        assert np.all(e["spline"] < e[method]), method
    # the biharmonic surface interpolant is smooth, the harmonic one has point singularities
    assert np.all(e["surface-biharmonic"] < e["surface-harmonic"])
    assert np.all(e["surface-biharmonic"] < e["idw"])
    assert np.all(e["idw"] < e["nearest"])
    # errors grow with the degree for every method
    for method, err in e.items():
        assert np.all(np.diff(err) > 0), method


def test_synthetic_dipoles_held_out_sensors(montage, scalp):
    _, V, F = scalp
    eeg = simulate_eeg(montage, n_dipoles=3, n_times=60, noise=0.1e-6, model="mne-sphere", seed=1)
    truth = eeg.clean
    err = {}
    for method in METHODS:
        P = leave_one_out(eeg.montage, eeg.signals.data, method, vertices=V, faces=F, surface_unit="m")
        err[method] = np.linalg.norm(P - truth) / np.linalg.norm(truth)
    assert err["spline"] < 0.35
    assert err["spline"] < err["nearest"] and err["surface-biharmonic"] < err["nearest"]
    assert err["idw"] < err["nearest"] < 1.0


def test_apply_operator_streams_chunks_into_any_array(tmp_path, montage, scalp):
    _, V, F = scalp
    op = interpolation_operator(montage, V, F, "spline", surface_unit="m")
    data = np.random.default_rng(0).normal(size=(len(montage), 1001)) * 1e-6
    full = op.matrix @ data
    np.testing.assert_allclose(apply_operator(op, data, chunk=100), full, rtol=1e-12, atol=1e-20)
    single = apply_operator(op, data, chunk=300, out=np.empty(full.shape, dtype=np.float32))
    np.testing.assert_allclose(single, full, rtol=1e-5, atol=1e-12)
    with h5py.File(tmp_path / "maps.h5", "w") as fh:
        dset = fh.create_dataset("maps", shape=full.shape, dtype="f8")
        apply_operator(op, data, chunk=256, out=dset)
        np.testing.assert_allclose(dset[()], full, rtol=1e-12, atol=1e-20)
    nn = interpolation_operator(montage, V, F, "nearest", surface_unit="m")
    assert sp.issparse(nn.matrix)
    np.testing.assert_allclose(apply_operator(nn, data, chunk=7), nn.matrix @ data)


def test_apply_operator_matches_signals_by_name(montage, scalp):
    _, V, _ = scalp
    op = interpolation_operator(montage, V, method="idw", surface_unit="m")
    data = np.random.default_rng(1).normal(size=(len(montage), 5)) * 1e-6
    order = np.arange(len(montage))[::-1]
    shuffled = Signals(data[order], 100.0, [montage.names[i].upper() for i in order])
    np.testing.assert_allclose(apply_operator(op, shuffled), op.matrix @ data)
    with pytest.raises(ValueError, match=r"missing from the signals: \['Fp1'\]"):
        apply_operator(op, Signals(data[1:], 100.0, montage.names[1:]))
    with pytest.raises(ValueError, match=r"shape \(n_channels=64"):
        apply_operator(op, data[:63])
    bad = data.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        apply_operator(op, bad)


def test_surface_component_without_sensors_is_refused(montage, scalp):
    center, V, F = scalp
    far_V = V + [1.0, 0, 0]
    V2, F2 = np.vstack([V, far_V]), np.vstack([F, F + len(V)])
    with pytest.raises(ValueError, match=r"1 connected component\(s\).*no sensor.*\[642\]"):
        interpolation_operator(montage, V2, F2, "surface-harmonic", surface_unit="m")


def test_operator_argument_errors(montage, scalp):
    _, V, F = scalp
    with pytest.raises(ValueError, match="method must be one of"):
        interpolation_operator(montage, V, F, "kriging")
    with pytest.raises(ValueError, match="needs the surface's faces"):
        interpolation_operator(montage, V, None, "surface-biharmonic")
    with pytest.raises(ValueError, match="surface_unit"):
        interpolation_operator(montage, V, F, surface_unit="inch")
    with pytest.raises(ValueError, match=r"surface: vertices: expected a non-empty \(V, 3\) array"):
        interpolation_operator(montage, V[:, :2])
    with pytest.raises(TypeError, match="Montage"):
        interpolation_operator(montage.positions, V)
    with pytest.raises(ValueError, match="faces index vertices"):
        interpolation_operator(montage, V, F + len(V), "surface-harmonic")
    flat = Montage(montage.names, np.c_[montage.positions[:, :2], np.zeros(len(montage))])
    with pytest.raises(ValueError, match="lie in one plane"):
        interpolation_operator(flat, V, surface_unit="m")


def test_scd_only_for_splines(montage, scalp):
    _, V, F = scalp
    with pytest.raises(ValueError, match="scd=True"):
        interpolation_operator(montage, V, F, "idw", scd=True, surface_unit="m")
    scd = interpolation_operator(montage, V, F, "spline", scd=True, surface_unit="m").matrix
    # the Laplacian of a constant vanishes
    np.testing.assert_allclose(scd.sum(axis=1), 0.0, atol=1e-8 * np.abs(scd).max())


def test_radial_projection_names_the_sensors_whose_rays_miss(montage):
    center, radius, _ = fit_sphere(montage.positions)
    V, F = icosphere(2, 0.5 * radius, center)
    cap = V[:, 2] > center[2]  # keep the upper half: rays through low sensors miss it
    keep = np.flatnonzero(cap)
    remap = -np.ones(len(V), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    F_cap = remap[F[np.all(cap[F], axis=1)]]
    low = [n for n, p in zip(montage.names, montage.positions) if p[2] < center[2] - 0.01]
    with pytest.raises(ValueError, match=rf"rays from the centre .* through .*'{low[0]}'.* miss the surface"):
        interpolation_operator(montage, V[keep], F_cap, "surface-harmonic", surface_unit="m", projection="radial")
