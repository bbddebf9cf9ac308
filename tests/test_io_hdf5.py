"""The HDF5 writer and reader: layout, crash safety, refusal to overwrite."""
import json
import os
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

import cortexflow
from cortexflow import io as cio


def _write(path, n_frames=4, V=6, m=2, *, finish=True, key="k1", overwrite=False, inputs=None):
    w = cio.Writer(path, key=key, config={"regularize": {"flow": "heat", "time": 1.0}}, inputs=inputs or {},
                   overwrite=overwrite)
    if not w.resumed:
        w.write_surface(np.arange(V * 3, dtype=float).reshape(V, 3), [[0, 1, 2], [2, 3, 4]], unit="mm")
        w.write_sensors(["Fz", "Cz"], np.eye(2, 3), np.ones((n_frames, 2)), unit="V", sfreq=250.0)
        w.write_times(np.arange(n_frames) / 250.0)
        w.write_levelset([0, 0, 0], [0.5] * 3, [10, 10, 10], [1, 5, 7], [-0.1, 0.0, 0.2])
        w.create_map("regularized", n_frames, V, m, unit="V", step="regularize",
                     parameters={"flow": "heat", "time": 1.0}, diagnostics=True, energy_samples=5)
        w.set_warnings(["a warning"])
        w.mark_ready()
    for i in range(n_frames):
        w.write_frame("regularized", i, np.full((V, m), float(i)),
                      {"energy_initial": 2.0, "energy_final": 1.0, "seconds": 0.1, "steps": 3,
                       "energy": [2.0, 1.5, 1.0], "energy_time": [0.0, 0.5, 1.0]})
    if finish:
        w.finish()
    return w


def test_layout_readable_by_plain_h5py(tmp_path):
    src = tmp_path / "values.npy"
    np.save(src, np.zeros(3))
    path = tmp_path / "out.h5"
    _write(path, inputs={"values": src})
    assert not cio.partial_path(path).exists() and not (tmp_path / "out.h5.tmp").exists()
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "cortexflow"
        assert f.attrs["format_version"] == cio.FORMAT_VERSION
        assert f.attrs["cortexflow_version"] == cortexflow.__version__
        assert json.loads(f.attrs["config"])["regularize"]["flow"] == "heat"
        assert json.loads(f.attrs["inputs"])["values"]["sha256"] == cio.sha256(src)
        d = f["maps/regularized/data"]
        assert d.shape == (4, 6, 2) and d.chunks == (4, 6, 2) and d.compression is None and d.dtype == np.float64
        assert d.attrs["unit"] == "V" and f["maps/regularized"].attrs["unit"] == "V"
        assert f["maps/regularized"].attrs["step"] == "regularize"
        assert f["surface/vertices"].shape == (6, 3) and f["surface"].attrs["unit"] == "mm"
        assert f["sensors/data"].shape == (4, 2) and f["sensors/data"].attrs["sampling_rate"] == 250.0
        assert f["times"].attrs["unit"] == "s"
        assert list(f["levelset/band_indices"][...]) == [1, 5, 7]
        np.testing.assert_array_equal(f["diagnostics/regularized/energy_final"][...], 1.0)


def test_reader_api(tmp_path):
    path = tmp_path / "out.h5"
    _write(path)
    res = cio.read(path)
    assert res.complete and res.warnings == ["a warning"]
    m = res.maps["regularized"]
    assert m.data.shape == (4, 6, 2) and m.unit == "V" and m.parameters == {"flow": "heat", "time": 1.0}
    np.testing.assert_array_equal(m.data[:, 0, 0], [0, 1, 2, 3])
    assert m.done.all()
    np.testing.assert_allclose(m.diagnostics["energy"][0], [2.0, 1.75, 1.5, 1.25, 1.0])
    assert res.sensors["names"] == ["Fz", "Cz"] and res.sensors["sampling_rate"] == 250.0
    np.testing.assert_allclose(res.times, np.arange(4) / 250.0)
    with pytest.raises(KeyError, match="no map named"):
        cio.read(path, maps=["nope"])


def test_refuses_to_overwrite(tmp_path):
    path = tmp_path / "out.h5"
    _write(path)
    before = path.read_bytes()
    with pytest.raises(cio.OutputExistsError, match="overwrite"):
        _write(path)
    assert path.read_bytes() == before
    _write(path, overwrite=True)
    assert cio.read(path).complete


def test_error_inside_writer_leaves_nothing(tmp_path):
    path = tmp_path / "out.h5"
    with pytest.raises(RuntimeError, match="boom"):
        with cio.Writer(path, key="k", config={}) as w:
            w.create_map("m", 2, 3, 1)
            w.mark_ready()
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_finish_refuses_unfinished_frames(tmp_path):
    path = tmp_path / "out.h5"
    w = cio.Writer(path, key="k", config={})
    w.create_map("m", 3, 2, 1)
    w.mark_ready()
    w.write_frame("m", 0, np.zeros((2, 1)))
    with pytest.raises(RuntimeError, match="2 unfinished frames"):
        w.finish()
    w.close()
    assert not path.exists()


def test_resume_and_key_mismatch(tmp_path):
    path = tmp_path / "out.h5"
    w = cio.Writer(path, key="k1", config={})
    w.create_map("m", 3, 2, 1)
    w.mark_ready()
    w.write_frame("m", 1, np.ones((2, 1)))
    w.close()
    with pytest.raises(cio.PartialMismatchError, match="different configuration"):
        cio.Writer(path, key="other", config={})
    w = cio.Writer(path, key="k1", config={})
    assert w.resumed and list(w.done("m")) == [False, True, False]
    w.close()


def test_not_a_cortexflow_file(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(cio.FormatError, match="not an HDF5 file"):
        cio.read(junk)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    with pytest.raises(cio.FormatError, match="not a cortexflow file"):
        cio.read(other)
    with h5py.File(other, "a") as f:
        f.attrs["format"] = "cortexflow"
        f.attrs["format_version"] = "99.0"
    with pytest.raises(cio.FormatError, match="99.0"):
        cio.read(other)


_KILLED_WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from cortexflow import io as cio
    w = cio.Writer(sys.argv[1], key="k", config={})
    w.create_map("m", 400, 5000, 3)
    w.mark_ready()
    for i in range(400):
        w.write_frame("m", i, np.full((5000, 3), float(i)))
        print(i, flush=True)
""")


def test_sigkill_keeps_every_finished_frame(tmp_path):
    path = tmp_path / "out.h5"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    reported = -1
    for line in proc.stdout:
        reported = int(line)
        if reported >= 30:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not path.exists()
    partial = cio.read(cio.partial_path(path), maps=["m"])
    assert not partial.complete
    done = partial.maps["m"].done
    assert done[: reported + 1].all() and done.sum() < 400
    for i in np.flatnonzero(done):  # every frame marked done holds exactly what was written
        assert np.all(partial.maps["m"].data[i] == i)
    w = cio.Writer(path, key="k", config={})
    assert w.resumed and np.array_equal(w.done("m"), done)
    for i in np.flatnonzero(~done):
        w.write_frame("m", i, np.full((5000, 3), float(i)))
    w.finish()
    np.testing.assert_array_equal(cio.read(path).maps["m"].data[:, 0, 0], np.arange(400))


def test_describe_complete_and_partial(tmp_path):
    path = tmp_path / "out.h5"
    _write(path)
    text = cio.describe(path)
    assert "map 'regularized': 4 x 6 x 2" in text and "2 channels (Fz, Cz)" in text and "warning: a warning" in text
    w = _write(tmp_path / "part.h5", finish=False)
    w.close()
    with h5py.File(cio.partial_path(tmp_path / "part.h5"), "r+") as f:
        f["maps/regularized/done"][2] = 0  # as if killed before frame 2 finished
    text = cio.describe(cio.partial_path(tmp_path / "part.h5"))
    assert "PARTIAL" in text and "3 of 4 frames done" in text


def test_read_selected_frames_and_rms(tmp_path):
    path = tmp_path / "out.h5"
    _write(path)
    part = cio.read(path, frames=[1, 3])
    np.testing.assert_array_equal(part.maps["regularized"].data[:, 0, 0], [1, 3])
    assert part.sensors["data"].shape == (2, 2) and len(part.times) == 4 and len(part.maps["regularized"].done) == 4
    assert cio.read(path, frames=[]).maps["regularized"].data.shape == (0, 6, 2)
    np.testing.assert_allclose(cio.frame_rms(path, "regularized", block=3), [0, 1, 2, 3])


def test_chunks_serve_frames_and_time_courses():
    """About 1 MiB per chunk; a frame spans few chunks, a vertex's time course T / 128 of them."""
    T, V = 15000, 20484
    kt, kv, m = cio.map_chunks(T, V, 1, 4)
    assert (kt, m) == (128, 1) and kt * kv * 4 <= 1.1 * 2**20
    assert -(-V // kv) <= 12 and -(-T // kt) == 118
    assert cio.map_chunks(3, V, 3, 8)[0] == 3  # short maps: all their frames in a chunk


@pytest.mark.parametrize("dtype, compress", [("float32", False), ("float64", True)])
def test_blocks_factors_parts_dtype_and_time_courses(tmp_path, dtype, compress):
    rng = np.random.default_rng(0)
    V, T, r = 300, 50, 4
    spatial, temporal = rng.standard_normal((V, r)), rng.standard_normal((r, T))
    frames = (spatial @ temporal).T[:, :, None]
    path = tmp_path / "rec.h5"
    w = cio.Writer(path, key="k", config={}, dtype=dtype, compress=compress)
    part_of = np.repeat([0, 1], V // 2)
    w.write_surface(rng.standard_normal((V, 3)), [[0, 1, 2], [150, 151, 152]], parts=(["left", "right"], part_of))
    for name in ("left", "right"):
        w.write_levelset([0, 0, 0], [1.0] * 3, [4, 4, 4], [1, 2], [0.0, 0.5], part=name,
                         vertices=np.flatnonzero(part_of == ["left", "right"].index(name)))
    w.create_map("regularized", T, V, 1, unit="V", step="regularize", attrs={"coupling": "joint", "rank": r})
    w.write_factors("regularized", spatial, temporal, np.arange(r, 0, -1.0))
    w.mark_ready()
    for start in range(0, T, 16):  # blocks of frames as they are formed
        w.write_frames("regularized", start, frames[start:start + 16])
    w.finish()
    assert not cio.partial_path(path).exists() and not (tmp_path / "rec.h5.tmp").exists()
    res = cio.read(path)
    m = res.maps["regularized"]
    assert m.data.dtype == np.dtype(dtype) and m.attrs == {"coupling": "joint", "rank": r}
    np.testing.assert_allclose(m.data, frames, rtol=1e-6 if dtype == "float32" else 0, atol=1e-6)
    np.testing.assert_array_equal(m.factors["spatial"], spatial)
    np.testing.assert_array_equal(m.factors["singular_values"], [4, 3, 2, 1])
    assert res.part_names == ["left", "right"] and np.array_equal(res.part_of, part_of)
    assert set(res.levelsets) == {"left", "right"} and res.levelset is None
    one = cio.read(path, maps=["regularized"], vertices=[7]).maps["regularized"].data
    np.testing.assert_allclose(one[:, 0, 0], frames[:, 7, 0], rtol=1e-6, atol=1e-6)
    both = cio.read(path, frames=[2, 5], vertices=[7, 9]).maps["regularized"].data
    assert both.shape == (2, 2, 1)
    with h5py.File(path) as f:
        assert (f["maps/regularized/data"].compression == "gzip") == compress
    text = cio.describe(path)
    assert "parts left, right" in text and "(coupling joint, rank 4)" in text and "level set left" in text


def test_unknown_dtype_refused(tmp_path):
    with pytest.raises(ValueError, match="dtype must be one of 'float64', 'float32'"):
        cio.Writer(tmp_path / "x.h5", key="k", config={}, dtype="float16")


def _damaged_copies(tmp_path):
    """A good file and copies damaged in the ways a disk, a copy or a hand can damage them."""
    good = tmp_path / "good.h5"
    _write(good)
    data = good.read_bytes()
    out = {"truncated": data[: len(data) // 2], "zeroed tail": data[: len(data) - 2000] + bytes(2000)}
    for name, content in out.items():
        (tmp_path / f"{name}.h5").write_bytes(content)
    edits = {"no surface faces": lambda f: f["surface"].__delitem__("faces"),
             "config not JSON": lambda f: f.attrs.__setitem__("config", "{not json"),
             "no done mask": lambda f: f["maps/regularized"].__delitem__("done")}
    for name, edit in edits.items():
        path = tmp_path / f"{name}.h5"
        path.write_bytes(data)
        with h5py.File(path, "r+") as f:
            edit(f)
    return list(out) + list(edits)


def test_damaged_files_raise_one_format_error(tmp_path):
    for name in _damaged_copies(tmp_path):
        path = tmp_path / f"{name}.h5"
        for reader in (cio.read, cio.describe, lambda p: cio.frame_rms(p, "regularized")):
            try:
                reader(path)
            except cio.FormatError as err:
                assert str(err).startswith(f"{path}: "), err
            except Exception as err:  # noqa: BLE001 - the point: nothing but FormatError
                pytest.fail(f"{name}: {type(err).__name__}: {err}")
    with pytest.raises(cio.FormatError, match="damaged or incomplete"):
        cio.read(tmp_path / "no surface faces.h5")


def test_links_to_other_files_are_refused(tmp_path):
    good = tmp_path / "good.h5"
    _write(good)
    secret = tmp_path / "secret.h5"
    with h5py.File(secret, "w") as f:
        f["data"] = np.arange(10.0)
    linked = tmp_path / "linked.h5"
    linked.write_bytes(good.read_bytes())
    with h5py.File(linked, "r+") as f:
        f["extra"] = h5py.ExternalLink(str(secret), "/data")
    with pytest.raises(cio.FormatError, match="/extra is an external link"):
        cio.read(linked)
    virtual = tmp_path / "virtual.h5"
    virtual.write_bytes(good.read_bytes())
    with h5py.File(virtual, "r+") as f:
        layout = h5py.VirtualLayout(shape=(10,), dtype=float)
        layout[:] = h5py.VirtualSource(str(secret), "data", shape=(10,))
        f.create_virtual_dataset("times2", layout)
    with pytest.raises(cio.FormatError, match="keeps its data in other files"):
        cio.describe(virtual)


def test_describe_reads_no_map_data(tmp_path, monkeypatch):
    path = tmp_path / "out.h5"
    _write(path)
    read = []
    original = h5py.Dataset.__getitem__

    def spy(self, key):
        read.append(self.name)
        return original(self, key)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy)
    cio.describe(path)
    assert read and not [n for n in read if n.endswith("/data") and n.startswith("/maps/")], read


def test_selection_outside_the_file_is_the_callers_mistake(tmp_path):
    path = tmp_path / "out.h5"
    _write(path)
    with pytest.raises(IndexError, match="frames \\[7\\] outside the file's 4 frames"):
        cio.read(path, frames=[7])
