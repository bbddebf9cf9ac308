"""The montage from the recording itself, the head -> MRI transform (-trans.fif or 4x4 text), and the
coregistration check that tells a wrong frame from a right one (sensors against a scalp surface)."""
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cortexflow.app import cli
from cortexflow.io import read
from cortexflow.pipeline.steps import load_mesh
from cortexflow.sensors import (CoregistrationWarning, check_coregistration, fsaverage_scalp, read_montage,
                                read_transform)

mne = pytest.importorskip("mne")

# a rigid head -> MRI transform: 12 degrees about z, 8 degrees about x, a 2-3 cm shift
T = np.eye(4)
T[:3, :3] = Rotation.from_euler("zx", [12, 8], degrees=True).as_matrix()
T[:3, 3] = [0.004, -0.02, 0.03]


@pytest.fixture(scope="module")
def montage():
    biosemi = read_montage("biosemi64")
    return read_montage("fsaverage_1005").pick(biosemi.names)  # in fsaverage's MRI frame


@pytest.fixture(scope="module")
def recording(montage, tmp_path_factory):
    """A FIF recording of 16 channels whose digitization holds their positions in a head frame, and the
    transforms."""
    d = tmp_path_factory.mktemp("recording")
    montage = montage.pick(montage.names[::4])
    inv = np.linalg.inv(T)
    head = montage.positions @ inv[:3, :3].T + inv[:3, 3]
    info = mne.create_info(list(montage.names), 250.0, "eeg")
    t = np.arange(50) / 250.0
    data = 1e-5 * np.sin(2 * np.pi * 10 * t)[None, :] * np.linspace(-1, 1, len(montage.names))[:, None]
    raw = mne.io.RawArray(data, info, verbose="error")
    raw.set_montage(mne.channels.make_dig_montage(dict(zip(montage.names, head)), coord_frame="head"),
                    verbose="error")
    raw.save(d / "sub-01_raw.fif", verbose="error")
    mne.write_trans(d / "sub-01-trans.fif", mne.transforms.Transform("head", "mri", T), verbose="error")
    np.savetxt(d / "head_to_mri.txt", T)
    return d


def test_montage_from_the_recording_and_the_transforms(montage, recording):
    dig = read_montage(recording / "sub-01_raw.fif")
    montage = montage.pick(dig.names)
    assert dig.names == montage.names[:16] and len(dig) == 16
    for path in (recording / "sub-01-trans.fif", recording / "head_to_mri.txt"):
        np.testing.assert_allclose(read_transform(path), T, atol=1e-7)
    # an MRI -> head file is inverted
    mne.write_trans(recording / "inverse-trans.fif", mne.transforms.Transform("mri", "head", np.linalg.inv(T)),
                    verbose="error")
    np.testing.assert_allclose(read_transform(recording / "inverse-trans.fif"), T, atol=1e-7)
    back = dig.positions @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(back, montage.positions, atol=1e-6)


def test_bad_transforms_and_montages(recording, tmp_path):
    (tmp_path / "mm.txt").write_text("1 0 0 4\n0 1 0 -20\n0 0 1 30\n0 0 0 1\n")
    with pytest.raises(ValueError, match="over 1 m.*metres"):
        read_transform(tmp_path / "mm.txt")
    (tmp_path / "short.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="4x4"):
        read_transform(tmp_path / "short.txt")
    info = mne.create_info(["Cz", "Pz"], 100.0, "eeg")
    mne.io.RawArray(np.zeros((2, 10)), info, verbose="error").save(tmp_path / "nodig_raw.fif", verbose="error")
    with pytest.raises(ValueError, match="no digitized EEG positions"):
        read_montage(tmp_path / "nodig_raw.fif")


@pytest.mark.parametrize("surface", ["fsaverage5:pial_left", "fsaverage5:pial"])
def test_scalp_check_tells_a_wrong_frame_from_a_right_one(montage, surface):
    """fsaverage_1005 (the right frame) is silent, also on one hemisphere alone; biosemi64's own head frame
    (21 mm off at the median) is flagged."""
    mesh = load_mesh(surface)
    scalp = fsaverage_scalp()
    with warnings.catch_warnings():
        warnings.simplefilter("error", CoregistrationWarning)
        right = check_coregistration(montage, mesh.vertices, mesh.faces, scalp=scalp)
    assert right.warnings == () and np.median(right.scalp_distances) < 0.003
    biosemi = read_montage("biosemi64")
    assert np.median(np.linalg.norm(biosemi.positions - montage.positions, axis=1)) == pytest.approx(0.021, abs=5e-4)
    with pytest.warns(CoregistrationWarning, match=r"median 9\.2 mm from the scalp.*another frame.*--trans"):
        wrong = check_coregistration(biosemi, mesh.vertices, mesh.faces, scalp=scalp)
    assert len(wrong.warnings) == 1


def test_map_with_the_recordings_montage_and_trans(recording, tmp_path, capsys):
    """`map` with no --montage takes the FIF's digitization; --trans brings it into the MRI frame (silent
    check); without --trans the check says the frame is wrong. The report lists every sensor."""
    out = tmp_path / "eeg.h5"
    argv = ["map", "fsaverage5:pial_left", "--signals", str(recording / "sub-01_raw.fif"), "--out", str(out),
            "--flow", "heat", "--time", "1", "--spacing", "4"]
    assert cli.main(argv + ["--trans", str(recording / "sub-01-trans.fif")]) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert "scalp" not in captured.out + captured.err and "farther than" not in captured.out + captured.err
    res = read(out)
    np.testing.assert_allclose(res.sensors["positions"], read_montage("fsaverage_1005").pick(
        res.sensors["names"]).positions, atol=1e-6)
    assert np.median(res.sensors["distance_to_scalp"]) < 0.003
    assert "not a source estimate" in res.maps["interpolated"].attrs["description"]
    html = out.with_suffix(".html").read_text()
    assert "Sensors and coregistration" in html and "<td>Fp1</td>" in html and "not a source estimate" in html
    assert html.count("off the scalp") == 0
    assert cli.main(argv + ["--overwrite", "--no-report"]) == 0
    text = capsys.readouterr()
    assert "from the scalp surface" in text.out + text.err
    assert any("another frame" in w for w in read(out).warnings)
