import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cortexflow.sensors import CoregistrationWarning, Montage, check_coregistration, validate_transform
from data_synth.eeg import fsaverage5_cortex, fsaverage_montage


@pytest.fixture(scope="module")
def cortex():
    return fsaverage5_cortex("pial")  # millimetres


@pytest.fixture(scope="module")
def montage():
    return fsaverage_montage()  # metres, same frame


def test_fsaverage_montage_on_fsaverage5_is_clean(cortex, montage):
    V, F = cortex
    with warnings.catch_warnings():
        warnings.simplefilter("error", CoregistrationWarning)
        rep = check_coregistration(montage, V, F, surface_unit="mm")
    assert rep.transform_kind == "identity" and rep.unit_factor == 1.0 and rep.warnings == ()
    # scalp electrodes sit 1-4 cm above the pial surface
    assert 0.01 < rep.distances.min() and rep.distances.max() < 0.04
    assert 0.08 < rep.sphere_radius < 0.11


def test_millimetres_read_as_metres_is_refused_or_converted(cortex, montage):
    V, F = cortex
    wrong = Montage(montage.names, montage.positions * 1000, "mm-as-m")
    with pytest.raises(ValueError, match=r"disagree in scale.*montage's unit looks wrong.*convert_units=True.*0.001"):
        check_coregistration(wrong, V, F)
    rep = check_coregistration(wrong, V, F, convert_units=True)
    assert rep.unit_factor == pytest.approx(1e-3)
    np.testing.assert_allclose(rep.montage.positions, montage.positions)


def test_wrong_surface_unit_is_named(cortex, montage):
    V, F = cortex
    with pytest.raises(ValueError, match=r"surface_unit='m' looks wrong"):
        check_coregistration(montage, V, F, surface_unit="m")


def test_rigid_and_affine_transforms_are_applied(cortex, montage):
    V, F = cortex
    R = Rotation.from_euler("xyz", [10, -5, 20], degrees=True).as_matrix()
    t = np.array([0.01, -0.02, 0.005])
    moved = Montage(montage.names, (montage.positions - t) @ R, "moved")  # inverse of x -> R x + t
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    rep = check_coregistration(moved, V, F, transform=T)
    assert rep.transform_kind == "rigid"
    np.testing.assert_allclose(rep.montage.positions, montage.positions, atol=1e-12)
    S = np.diag([1.02, 0.98, 1.0, 1.0])
    assert validate_transform(S) == "affine"


@pytest.mark.parametrize("T, match", [
    (np.r_[np.eye(4)[:3], [[0.1, 0, 0, 1]]], "projective"),
    (np.diag([1.0, 1.0, 0.0, 1.0]), "singular"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "mirrors"),
    (np.eye(3), "4x4"),
])
def test_invalid_transforms(cortex, montage, T, match):
    V, F = cortex
    with pytest.raises(ValueError, match=match):
        check_coregistration(montage, V, F, transform=T)


def test_planar_sensors_are_refused(cortex, montage):
    V, F = cortex
    flat = montage.positions.copy()
    flat[:, 2] = 0.05
    with pytest.raises(ValueError, match="lie in one plane"):
        check_coregistration(Montage(montage.names, flat, "layout"), V, F)


def test_far_sensors_and_poor_sphere_fit_warn_with_numbers(cortex, montage):
    V, F = cortex
    pos = montage.positions.copy()
    pos[montage.names.index("Cz")] *= 1.8
    with pytest.warns(CoregistrationWarning, match=r"1 sensor\(s\) over the surface farther than 50 mm.*Cz \d+\.\d mm"):
        check_coregistration(Montage(montage.names, pos, "far"), V, F, max_sphere_residual=1.0)
    rng = np.random.default_rng(0)
    bumpy = montage.positions * rng.uniform(0.75, 1.25, (len(montage), 1))
    with pytest.warns(CoregistrationWarning, match=r"poor sphere fit.*residual \d+\.\d mm is \d+\.\d%"):
        check_coregistration(Montage(montage.names, bumpy, "bumpy"), V, F, max_distance=1.0)


def test_bad_surface_arrays_are_refused(cortex, montage):
    V, F = cortex
    with pytest.raises(ValueError, match="faces index vertices"):
        check_coregistration(montage, V, F + len(V))
    with pytest.raises(ValueError, match=r"surface: vertices: expected a non-empty \(V, 3\) array"):
        check_coregistration(montage, V[:, :2], None)
