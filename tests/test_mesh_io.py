"""Reading and writing meshes and per-vertex data (round trips, welding, units, errors)."""
import gzip
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from cortexflow.mesh import MeshError, read_mesh, read_vertex_values, write_mesh
from cortexflow.mesh.io import convert_length
from cortexflow.mesh.meshlab import MeshlabError
from data_synth.surfaces import icosphere


@pytest.fixture
def brain_sized():
    # an icosphere the size of a hemisphere, in mm
    v, f = icosphere(2, radius=70.0)
    return v, f


@pytest.mark.parametrize("name", ["s.gii", "s.gii.gz", "lh.pial", "s.ply", "s.obj", "s.off"])
def test_mesh_round_trip(tmp_path, brain_sized, name):
    v, f = brain_sized
    path = tmp_path / name
    write_mesh(path, v, f)
    mesh = read_mesh(path)
    assert mesh.unit == "mm" and mesh.source == str(path)
    assert mesh.faces.shape == f.shape and mesh.vertices.shape == v.shape
    # GIFTI stores float32
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-4 * 70)
    np.testing.assert_array_equal(np.sort(np.sort(mesh.faces, 1), 0), np.sort(np.sort(f, 1), 0))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_gii_gz_is_gzip(tmp_path, brain_sized):
    write_mesh(tmp_path / "s.gii.gz", *brain_sized)
    with gzip.open(tmp_path / "s.gii.gz") as fh:
        assert b"GIFTI" in fh.read(2000)


def test_stl_is_welded(tmp_path, brain_sized):
    v, f = brain_sized
    write_mesh(tmp_path / "s.stl", v, f)
    mesh = read_mesh(tmp_path / "s.stl")
    assert len(mesh.vertices) == len(v)  # 3 F corners in the file, V vertices after welding
    edges = np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), 1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # closed and manifold again


def test_freesurfer_surface_read_by_magic_number(tmp_path, brain_sized):
    v, f = brain_sized
    nib.freesurfer.write_geometry(str(tmp_path / "rh.white"), v, f.astype(np.int32))
    mesh = read_mesh(tmp_path / "rh.white")
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-4)
    np.testing.assert_array_equal(mesh.faces, f)


def test_units_clearly_wrong_are_refused(tmp_path, brain_sized):
    v, f = brain_sized
    write_mesh(tmp_path / "metres.gii", v * 1e-3, f)  # a hemisphere in metres
    with pytest.raises(MeshError, match=r"metres.gii.*unit looks wrong.*unit='m'"):
        read_mesh(tmp_path / "metres.gii")
    assert read_mesh(tmp_path / "metres.gii", unit="m").unit == "m"
    np.testing.assert_allclose(convert_length(1.0, "m", "mm"), 1000.0)


def test_unknown_or_broken_files(tmp_path):
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(MeshError, match="x.xyz: unknown mesh format"):
        read_mesh(tmp_path / "x.xyz")
    (tmp_path / "bad.gii").write_text("<not gifti")
    with pytest.raises(MeshError, match="bad.gii: could not be read"):
        read_mesh(tmp_path / "bad.gii")
    with pytest.raises(MeshError, match="no such mesh file"):
        read_mesh(tmp_path / "missing.ply")


def test_a_broken_ply_names_the_file_and_pymeshlabs_reason(tmp_path):
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(MeshError, match="bad.ply: could not be read as a pymeshlab mesh") as err:
        read_mesh(tmp_path / "bad.ply")
    assert isinstance(err.value.__cause__, MeshlabError) and str(err.value.__cause__)


def test_pymeshlab_runs_outside_this_process(tmp_path, brain_sized):
    """pymeshlab's exit handlers read freed memory (cortexflow.mesh.meshlab), which aborted some
    processes at exit: reading, writing and checking meshes must never import it here. A process
    that did all three and ran a flow on a folded surface exits with status 0."""
    script = """
import sys
import numpy as np
from cortexflow.mesh import inspect_mesh, read_mesh, write_mesh
from cortexflow.mesh.smoothing import smooth_vertex_values
from data_synth.surfaces import folded_sphere
fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.02)
write_mesh(sys.argv[1], fs.vertices, fs.faces)
mesh = read_mesh(sys.argv[1], unit="m")
assert inspect_mesh(mesh.vertices, mesh.faces).self_intersecting_faces == 0
smooth_vertex_values(mesh.vertices, mesh.faces, (mesh.vertices[:, 2] > 0).astype(float), "heat", time=0.002,
                     spacing=0.05, unit="m")
assert "pymeshlab" not in sys.modules
"""
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path / "folded.ply")], capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr[-3000:]


def test_vertex_values_formats(tmp_path):
    rng = np.random.default_rng(0)
    V = 50
    a = rng.normal(size=(V, 3))
    np.save(tmp_path / "a.npy", a)
    np.testing.assert_array_equal(read_vertex_values(tmp_path / "a.npy", V), a)
    np.savetxt(tmp_path / "a.csv", a, delimiter=",", header="x,y,z", comments="")
    np.testing.assert_allclose(read_vertex_values(tmp_path / "a.csv", V), a)
    # GIFTI functional file: one data array per time point -> (T, V)
    ts = rng.normal(size=(4, V)).astype(np.float32)
    img = nib.gifti.GiftiImage(darrays=[nib.gifti.GiftiDataArray(x, intent="NIFTI_INTENT_TIME_SERIES")
                                        for x in ts])
    nib.save(img, tmp_path / "f.func.gii")
    np.testing.assert_allclose(read_vertex_values(tmp_path / "f.func.gii", V), ts)
    with gzip.open(tmp_path / "f.func.gii.gz", "wb") as fh:
        fh.write(img.to_bytes())
    np.testing.assert_allclose(read_vertex_values(tmp_path / "f.func.gii.gz", V), ts)
    # FreeSurfer morphometry (lh.thickness)
    th = rng.uniform(1, 4, size=V).astype(np.float32)
    nib.freesurfer.write_morph_data(str(tmp_path / "lh.thickness"), th)
    np.testing.assert_allclose(read_vertex_values(tmp_path / "lh.thickness", V), th)


def test_vertex_values_errors(tmp_path):
    np.save(tmp_path / "n.npy", np.array([1.0, np.nan, 2.0]))
    with pytest.raises(MeshError, match="n.npy: values: 1 entries are NaN"):
        read_vertex_values(tmp_path / "n.npy")
    np.save(tmp_path / "w.npy", np.zeros((7, 2)))
    with pytest.raises(MeshError, match=r"w.npy: values: shape \(7, 2\) has no axis of length 10"):
        read_vertex_values(tmp_path / "w.npy", 10)
