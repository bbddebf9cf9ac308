"""Every export format is read back by its own library (nibabel, MNE, NumPy) and equals the HDF5 map;
nilearn displays the GIFTI export; long maps are written block by block."""
import json

import numpy as np
import pytest

from cortexflow.app import cli
from cortexflow.io.export import EXPORT_FORMATS, export_map, hemispheres, to_source_estimate

nib = pytest.importorskip("nibabel")


def _halves(data):
    return data[:, :10242], data[:, 10242:]


def test_gifti_one_file_per_hemisphere_with_metadata(two_hemisphere_file, tmp_path):
    path, _, _, _, times, data = two_hemisphere_file
    files = export_map(path, "regularized", "gifti", tmp_path / "eeg")
    assert [f.name for f in files] == ["eeg.lh.func.gii", "eeg.rh.func.gii"]
    for f, half, structure in zip(files, _halves(data), ("CortexLeft", "CortexRight")):
        img = nib.load(f)
        assert img.meta["AnatomicalStructurePrimary"] == structure
        assert img.meta["cortexflow_unit"] == "V" and json.loads(img.meta["cortexflow_parameters"])["flow"] == "heat"
        assert img.meta["TimeStep"] == "4"  # ms
        stacked = np.stack([d.data for d in img.darrays])
        np.testing.assert_allclose(stacked, half, rtol=1e-6, atol=1e-13)  # float32
        assert float(img.darrays[2].meta["time_s"]) == pytest.approx(times[2])


def test_mgh_and_mgz_overlays(two_hemisphere_file, tmp_path):
    path, *_, data = two_hemisphere_file
    for out, suffix in ((tmp_path / "thick", ".mgh"), (tmp_path / "thick.mgz", ".mgz")):
        files = export_map(path, None, "mgh", out)
        assert [f.name for f in files] == [f"lh.thick{suffix}", f"rh.thick{suffix}"]
        for f, half in zip(files, _halves(data)):
            img = nib.load(f)
            assert img.shape == (10242, 1, 1, 6) and img.header["tr"] == pytest.approx(4.0)  # ms per frame
            np.testing.assert_allclose(np.asarray(img.dataobj)[:, 0, 0, :].T, half, rtol=1e-6, atol=1e-13)


def test_cifti_dense_series_and_scalars(two_hemisphere_file, tmp_path):
    path, *_, times, data = two_hemisphere_file
    (series,) = export_map(path, None, "cifti", tmp_path / "eeg")
    assert series.name == "eeg.dtseries.nii"
    img = nib.load(series)
    time_axis, models = img.header.get_axis(0), img.header.get_axis(1)
    assert time_axis.start == pytest.approx(times[0]) and time_axis.step == pytest.approx(0.004)
    assert time_axis.unit == "SECOND"
    structures = [(name, sl) for name, sl, _ in models.iter_structures()]
    assert [s[0] for s in structures] == ["CIFTI_STRUCTURE_CORTEX_LEFT", "CIFTI_STRUCTURE_CORTEX_RIGHT"]
    assert structures[1][1].start == 10242 and len(models) == 20484
    np.testing.assert_allclose(np.asarray(img.dataobj), data, rtol=1e-6, atol=1e-13)
    assert img.header.matrix.metadata["cortexflow_unit"] == "V"
    # uneven frames have no series step: dense scalars named by their times
    (scalars,) = export_map(path, None, "cifti", tmp_path / "some", frames=[0, 1, 5])
    img = nib.load(scalars)
    assert scalars.name == "some.dscalar.nii" and img.shape == (3, 20484)
    assert "t=0.12 s" in img.header.get_axis(0).name[2]
    np.testing.assert_allclose(np.asarray(img.dataobj), data[[0, 1, 5]], rtol=1e-6, atol=1e-13)


def test_mne_source_estimate_stc_and_h5(two_hemisphere_file, tmp_path):
    mne = pytest.importorskip("mne")
    path, *_, times, data = two_hemisphere_file
    files = export_map(path, None, "stc", tmp_path / "eeg")
    assert [f.name for f in files] == ["eeg-lh.stc", "eeg-rh.stc"]
    stc = mne.read_source_estimate(tmp_path / "eeg")
    assert [len(v) for v in stc.vertices] == [10242, 10242]
    assert stc.tmin == pytest.approx(times[0]) and stc.tstep == pytest.approx(0.004, rel=1e-6)
    np.testing.assert_allclose(stc.data.T, data, rtol=1e-6, atol=1e-13)
    # the block writer's bytes are MNE's own writer's
    ours = to_source_estimate(path)
    ours.save(tmp_path / "mne", ftype="stc", overwrite=True, verbose="error")
    assert (tmp_path / "mne-lh.stc").read_bytes() == (tmp_path / "eeg-lh.stc").read_bytes()
    (h5,) = export_map(path, None, "stc", tmp_path / "eeg-stc.h5")
    back = mne.read_source_estimate(h5)
    assert back.subject == "fsaverage"
    np.testing.assert_allclose(back.data.T, data, rtol=1e-6, atol=1e-13)


def test_npy_with_sidecar_and_frames(two_hemisphere_file, tmp_path):
    path, *_, times, data = two_hemisphere_file
    arr, side = export_map(path, None, "npy", tmp_path / "m", frames=slice(2, 5))
    np.testing.assert_allclose(np.load(arr)[..., 0], data[2:5], rtol=1e-6, atol=1e-13)
    meta = json.loads(side.read_text())
    assert meta["unit"] == "V" and meta["frames"] == [2, 3, 4] and meta["times"] == pytest.approx(times[2:5])
    assert [h["hemi"] for h in meta["hemispheres"]] == ["lh", "rh"]


def test_nilearn_displays_the_gifti_export(two_hemisphere_file, tmp_path):
    """nilearn reads the exported file and draws it on the surface: the faces take many colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from nilearn import plotting, surface

    path, vertices, faces, *_ = two_hemisphere_file
    lh, _ = export_map(path, None, "gifti", tmp_path / "eeg", frames=[3])
    values = surface.load_surf_data(str(lh))
    assert values.shape == (10242,)
    fig = plotting.plot_surf((vertices[:10242], faces[:20480]), values, engine="matplotlib", cmap="RdBu_r")
    colors = fig.axes[0].collections[0].get_facecolors()
    assert len(colors) == 20480 and len(np.unique(np.round(colors, 3), axis=0)) > 50
    plt.close(fig)


def test_block_writing_matches_whole(two_hemisphere_file, tmp_path):
    """Blocks of one frame give the same files as one block (what bounds memory on long recordings)."""
    path, *_ = two_hemisphere_file
    for fmt in ("gifti", "mgh", "cifti", "stc", "npy"):
        a = export_map(path, None, fmt, tmp_path / f"a_{fmt}")
        b = export_map(path, None, fmt, tmp_path / f"b_{fmt}", block=1)
        for fa, fb in zip(a, b):
            if fa.suffix != ".json":
                assert fa.read_bytes() == fb.read_bytes(), fa.name


def test_hemispheres_from_names_and_bad_requests(two_hemisphere_file, tmp_path):
    path, *_ = two_hemisphere_file
    assert [h for h, _ in hemispheres(path)] == ["lh", "rh"]
    with pytest.raises(KeyError, match="no map named 'nope'"):
        export_map(path, "nope", "gifti")
    with pytest.raises(ValueError, match="format"):
        export_map(path, None, "nifti")
    with pytest.raises(ValueError, match="frames must"):
        export_map(path, None, "npy", tmp_path / "x", frames=[3, 1])
    with pytest.raises(ValueError, match="only for a surface of one part"):
        export_map(path, None, "stc", tmp_path / "x", hemi="lh")


def test_export_command(two_hemisphere_file, tmp_path, capsys):
    path, *_ = two_hemisphere_file
    assert cli.main(["export", str(path), "--map", "regularized", "--format", "cifti", "--out",
                     str(tmp_path / "cmd"), "--frames", "0:4"]) == 0
    assert "cmd.dtseries.nii" in capsys.readouterr().out
    assert nib.load(tmp_path / "cmd.dtseries.nii").shape == (4, 20484)
    assert cli.main(["export", str(path), "--format", "mgh", "--frames", "1,3", "--out", str(tmp_path / "o.mgz"),
                     "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert nib.load(tmp_path / "lh.o.mgz").shape == (10242, 1, 1, 2)
    assert cli.main(["export", str(path), "--format", "stl"]) == cli.EXIT_BAD_INPUT
    assert cli.main(["export", str(path), "--format", "npy", "--frames", "x"]) == cli.EXIT_BAD_INPUT


def test_registry_names():
    assert EXPORT_FORMATS.names == ("gifti", "mgh", "cifti", "stc", "npy")


def test_one_hemisphere_named_by_its_mesh_or_by_hemi(tmp_path):
    from cortexflow.io import Writer
    from data_synth.surfaces import icosphere

    mne = pytest.importorskip("mne")
    v, f = icosphere(2, radius=50.0)
    for mesh, name in (("/data/sub-01/surf/rh.pial", "named.h5"), ("brain.obj", "unnamed.h5")):
        with Writer(tmp_path / name, key="k", config={"mesh": {"path": mesh}}) as w:
            w.write_surface(v, f)
            w.create_map("input", 1, len(v), 1, unit="mm")
            w.write_frames("input", 0, v[None, :, :1])
            w.mark_ready()
            w.finish()
    (gii,) = export_map(tmp_path / "named.h5", None, "gifti", tmp_path / "n")
    assert gii.name == "n.rh.func.gii" and nib.load(gii).meta["AnatomicalStructurePrimary"] == "CortexRight"
    with pytest.raises(ValueError, match="needs the hemisphere of every part.*hemi="):
        export_map(tmp_path / "unnamed.h5", None, "cifti", tmp_path / "u")
    (lh, rh) = export_map(tmp_path / "unnamed.h5", None, "stc", tmp_path / "u", hemi="lh")
    stc = mne.read_source_estimate(lh)
    assert [len(x) for x in stc.vertices] == [len(v), 0] and stc.tstep == 1.0


def test_vector_maps_and_unnamed_parts(tmp_path):
    """A vector map goes to GIFTI as (V, 3) arrays and is refused, with the reason, by one-value formats;
    the parts of a surface that names no hemisphere get numbered files."""
    from cortexflow.io import Writer
    from data_synth.surfaces import icosphere

    v, f = icosphere(2, radius=50.0)
    V2, F2 = np.vstack([v, v + [120.0, 0, 0]]), np.vstack([f, f + len(v)])
    with Writer(tmp_path / "vec.h5", key="k", config={"mesh": {"path": "brain.obj"}}) as w:
        w.write_surface(V2, F2, parts=(["part 0", "part 1"], np.repeat([0, 1], len(v))))
        w.create_map("field", 2, len(V2), 3, unit="a.u.")
        w.write_frames("field", 0, np.stack([V2, 2 * V2]))
        w.mark_ready()
        w.finish()
    files = export_map(tmp_path / "vec.h5", "field", "gifti", tmp_path / "vec")
    assert [p.name for p in files] == ["vec.part0.func.gii", "vec.part1.func.gii"]
    img = nib.load(files[1])
    assert img.darrays[1].data.shape == (len(v), 3) and img.darrays[1].intent == 1007  # NIFTI_INTENT_VECTOR
    np.testing.assert_allclose(img.darrays[1].data, 2 * V2[len(v):], rtol=1e-6)
    with pytest.raises(ValueError, match="3 values per vertex.*gifti or npy"):
        export_map(tmp_path / "vec.h5", "field", "mgh", tmp_path / "vec")
