"""Whole recordings: linear flows as operators, the sensor subspace, surfaces of several parts."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.mesh import Mesh, mesh_parts, regularize_vertices, surface_level_set, untangle
from cortexflow.mesh.recording import regularize_operator, regularize_recording, subspace
from data_synth.surfaces import icosphere


@pytest.fixture(scope="module")
def two_spheres():
    """Two unit spheres 0.5 apart (one mesh, two parts), each on its own band."""
    v, f = icosphere(2)
    mesh = Mesh(np.vstack([v, v + [2.5, 0, 0]]), np.vstack([f, f + len(v)]), "m", "two spheres")
    return mesh, surface_level_set(mesh, 0.2)


def test_parts_are_the_components_and_each_has_its_band(two_spheres):
    mesh, ls = two_spheres
    assert ls.names == ("part 0", "part 1") and len(ls.levelsets) == 2
    assert [len(p.vertices) for p in ls.parts] == [162, 162]
    assert ls.band_size == sum(len(x.band) for x in ls.levelsets)
    back = type(ls).from_arrays(ls.to_arrays())
    assert back.names == ls.names and np.array_equal(back.parts[1].vertices, ls.parts[1].vertices)
    # the parts are built side by side; each is the level set of its part alone
    for part, built in zip(ls.parts, ls.levelsets):
        alone = surface_level_set(part.mesh, 0.2).levelsets[0]
        assert all(np.array_equal(a, b) for a, b in zip(alone.manifold.to_arrays().values(),
                                                        built.manifold.to_arrays().values()))


def test_nothing_crosses_between_parts(two_spheres):
    """A field on one part only stays on it, though the parts' bands touch."""
    mesh, ls = two_spheres
    frames = np.zeros((1, len(mesh.vertices), 1))
    frames[0, :162, 0] = mesh.vertices[:162, 2]
    out, results = regularize_vertices(ls, frames, cf.Heat(), 0.05)
    assert len(results) == 2
    assert np.all(out[0, 162:] == 0.0)
    assert np.abs(out[0, :162, 0] - np.exp(-2 * 0.05) * mesh.vertices[:162, 2]).max() < 0.02


def test_one_frame_step_on_two_parts_reports_both(two_spheres):
    """The pipeline's per-frame step on a surface of two parts: one diagnostics dict, energies summed."""
    from cortexflow.pipeline.steps import Regularizer

    mesh, ls = two_spheres
    frame = np.c_[mesh.vertices[:, 2] * np.where(np.arange(len(mesh.vertices)) < 162, 1.0, 2.0)]
    values, diag = Regularizer(ls, "beltrami", time=0.05, beta=1.0)(frame)
    _, results = regularize_vertices(ls, frame[None], cf.Beltrami(1.0), 0.05)
    assert values.shape == frame.shape and len(results) == 2
    assert diag["energy_initial"] == pytest.approx(sum(r.energies[0] for r in results))
    assert diag["energy_final"] < diag["energy_initial"] and diag["steps"] == max(r.steps for r in results)


def test_parts_by_name_and_faces_across_parts_refused():
    v, f = icosphere(1)
    mesh = Mesh(np.vstack([v, v + 3]), np.vstack([f, f + len(v)]), "m", "pair", ("lh", "rh"),
                np.repeat([0, 1], len(v)))
    assert [p.name for p in mesh_parts(mesh)] == ["lh", "rh"]
    bad = Mesh(mesh.vertices, mesh.faces, "m", "pair", ("lh", "rh"), np.repeat([0, 1], [len(v) + 1, len(v) - 1]))
    with pytest.raises(cf.mesh.MeshError, match="faces join vertices of different parts"):
        mesh_parts(bad)


def test_untangle_moves_only_the_crossed_faces_vertices():
    v, f = icosphere(3)
    tangled = v.copy()
    tangled[100] = v[200]  # one vertex dragged across the sphere: its fan's long faces cross others
    assert len(cf.mesh.checks.self_intersecting_faces(tangled, f)) > 0
    fixed, moved, shift = untangle(tangled, f)
    assert len(cf.mesh.checks.self_intersecting_faces(fixed, f)) == 0
    assert 100 in moved and len(moved) < 20 and shift > 0


def test_regularized_operator_equals_frame_by_frame(two_spheres):
    """Heat commutes with the sensor operator: R x equals the flow of Phi x, to 1e-10."""
    mesh, ls = two_spheres
    rng = np.random.default_rng(0)
    V, C, T = len(mesh.vertices), 6, 4
    phi = np.cos(mesh.vertices @ rng.standard_normal((3, C)))  # smooth columns
    X = rng.standard_normal((C, T))
    R, results = regularize_operator(ls, phi, cf.Heat(), 0.05)
    assert not any(r.limited for r in results)  # the limiter is nonlinear: the operator runs without it
    frames = (phi @ X).T[:, :, None]
    per_frame, _ = regularize_vertices(ls, frames, cf.Heat(), 0.05, limiter=False)
    for t in range(T):
        expected = per_frame[t, :, 0]
        assert np.linalg.norm(R @ X[:, t] - expected) <= 1e-10 * np.linalg.norm(expected)
    # the default frame-by-frame run is limited (it keeps each frame's range) and so is not R x
    limited, results = regularize_vertices(ls, frames, cf.Heat(), 0.05)
    assert all(r.limited for r in results)
    for t in range(T):
        assert limited[t].min() >= frames[t].min() - 1e-12 and limited[t].max() <= frames[t].max() + 1e-12
    with pytest.raises(ValueError, match="not linear"):
        regularize_operator(ls, phi, cf.Beltrami(1.0), 0.05)


def test_operator_in_runs_of_fewer_columns_is_the_same(two_spheres):
    """The columns of a linear flow do not interact: runs of 4, 4 and 2 of 10 columns give R to rounding
    (what a memory limit does to the pipeline's operator, below)."""
    mesh, ls = two_spheres
    phi = np.cos(mesh.vertices @ np.random.default_rng(1).standard_normal((3, 10)))
    R, results = regularize_operator(ls, phi, cf.Heat(), 0.05)
    split, runs = regularize_operator(ls, phi, cf.Heat(), 0.05, columns=4)
    assert len(results) == 2 and len(runs) == 3 * 2  # three runs of the columns on each part
    assert np.abs(split - R).max() <= 1e-14 * np.abs(R).max()
    with pytest.raises(ValueError, match="columns"):
        regularize_operator(ls, phi, cf.Heat(), 0.05, columns=0)


def test_pipeline_splits_the_operator_to_fit_the_memory_limit(tmp_path, caplog):
    """A 16-channel heat recording under a memory limit that holds the band and a few columns but not
    all 16: the operator runs in groups of columns that fit, and the map is the unlimited run's. A rerun
    with the cache reports the steps it took from there."""
    import logging

    import h5py

    from cortexflow.mesh import write_mesh
    from cortexflow.mesh.budget import BAND_BYTES_PER_NODE, FLOW_BYTES_PER_NODE_CHANNEL
    from cortexflow.pipeline import run_pipeline
    from cortexflow.synthetic import fsaverage_montage

    v, f = icosphere(3, radius=0.08)
    write_mesh(tmp_path / "head.obj", v, f)
    names = list(fsaverage_montage().names[:16])
    signals = np.random.default_rng(2).standard_normal((16, 4)) * 1e-6
    np.save(tmp_path / "eeg.npy", signals)

    def run(label, limit=None, **more):
        cfg = {"run": {"output": str(tmp_path / f"{label}.h5"), "report": False, "figures": False, "cache": False,
                       **({"max_memory": str(int(limit))} if limit else {}), **more},
               "mesh": {"path": str(tmp_path / "head.obj"), "unit": "m"}, "levelset": {"spacing": 0.005},
               "sensors": {"montage": "fsaverage_1005", "channels": names},
               "signals": {"path": str(tmp_path / "eeg.npy"), "layout": "channels x time", "sfreq": 100.0,
                           "unit": "V", "channels": names},
               "regularize": {"flow": "heat", "time": 1e-5}}
        return run_pipeline(cfg, verbose="INFO")

    free = run("free")
    held = signals.nbytes + len(v) * 16 * 8
    band = free.levelset.band_size
    logger = logging.getLogger("cortexflow")  # its records do not propagate to the root's capture
    logger.addHandler(caplog.handler)
    try:
        tight = run("tight", held + band * (BAND_BYTES_PER_NODE + 4.5 * FLOW_BYTES_PER_NODE_CHANNEL))
    finally:
        logger.removeHandler(caplog.handler)
    assert "the operator's 16 columns in runs of 4" in caplog.text
    with h5py.File(free.output) as a, h5py.File(tight.output) as b:
        x, y = a["maps/regularized/data"][...], b["maps/regularized/data"][...]
    assert np.abs(x).max() > 0 and np.abs(x - y).max() <= 1e-12 * np.abs(x).max()
    # a rerun over the same output with its cache says what it took from there (the demo's summary
    # then times nothing instead of printing the cache's load time as the flow's)
    first, again = run("cached", cache=True), run("cached", cache=True, overwrite=True)
    assert first.cached == () and set(again.cached) == {"levelset", "operator", "recording"}


def test_heat_in_the_subspace_equals_heat_per_frame(two_spheres):
    mesh, ls = two_spheres
    rng = np.random.default_rng(1)
    V, C, T = len(mesh.vertices), 5, 40
    phi = np.cos(mesh.vertices @ rng.standard_normal((3, C)))
    X = rng.standard_normal((C, 3)) @ rng.standard_normal((3, T))  # rank 3
    f = regularize_recording(ls, phi, X, cf.Heat(), 0.05)
    assert f.rank == 3 and f.discarded < 1e-12
    assert not any(r.limited for r in f.results)
    per_frame, _ = regularize_vertices(ls, (phi @ X).T[:, :, None], cf.Heat(), 0.05, limiter=False)
    np.testing.assert_allclose(f.frames(0, T), per_frame, rtol=0, atol=1e-10 * np.abs(per_frame).max())


def test_subspace_rank_and_bad_signals():
    rng = np.random.default_rng(2)
    X = rng.standard_normal((8, 2)) @ rng.standard_normal((2, 100)) + 1e-6 * rng.standard_normal((8, 100))
    U, S, Vt, discarded = subspace(X)
    assert len(S) == 8 and discarded == 0.0
    U, S, Vt, discarded = subspace(X, rank_tolerance=1e-3)
    assert len(S) == 2 and 0 < discarded < 1e-5
    np.testing.assert_allclose(Vt @ Vt.T, np.eye(2), atol=1e-12)
    with pytest.raises(ValueError, match="rank 0"):
        subspace(np.zeros((4, 10)))
    with pytest.raises(ValueError, match="NaN"):
        subspace(np.full((4, 10), np.nan))
    with pytest.raises(ValueError, match="rank_tolerance must be"):
        subspace(X, rank_tolerance=2.0)


def test_flat_or_nan_signals_fail_before_any_level_set(tmp_path, monkeypatch):
    """Bad signals are refused before the heavy work, and nothing is written."""
    from cortexflow.mesh import write_mesh
    from cortexflow.pipeline import runner, steps
    from cortexflow.synthetic import fsaverage_montage

    v, f = icosphere(2, radius=0.08)
    write_mesh(tmp_path / "head.obj", v, f)
    montage = fsaverage_montage()
    names = list(montage.names[:8])
    monkeypatch.setattr(steps, "build_levelset", lambda *a, **k: pytest.fail("the level set was built"))
    for label, data, message in (("flat", np.zeros((8, 20)), "rank 0"), ("nan", np.full((8, 20), np.nan), "NaN")):
        np.save(tmp_path / f"{label}.npy", data)
        cfg = {"run": {"output": str(tmp_path / f"{label}.h5")}, "mesh": {"path": str(tmp_path / "head.obj"),
                                                                         "unit": "m"},
               "sensors": {"montage": "fsaverage_1005", "channels": names},
               "signals": {"path": str(tmp_path / f"{label}.npy"), "layout": "channels x time", "sfreq": 100.0,
                           "unit": "V", "channels": names},
               "regularize": {"flow": "beltrami", "time": 1e-4, "beta": 1e6}}
        with pytest.raises(ValueError, match=message):
            runner.run_pipeline(cfg)
        assert not (tmp_path / f"{label}.h5").exists() and not (tmp_path / f"{label}.h5.partial").exists()


@pytest.mark.parametrize("flow", [cf.Beltrami(3.0), cf.PHarmonic(1.5, 0.05, stencil="projected"),
                                  cf.TotalVariation(0.05, stencil="projected")], ids=str)
def test_joint_form_keeps_the_per_frame_meaning_of_the_parameters(flow):
    """T equal frames under the joint form of a flow (beta / sqrt(T); epsilon sqrt(T) and a longer
    time for p-harmonic) evolve exactly as one frame under the flow."""
    from cortexflow.mesh.recording import joint_flow

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.15, [-1] * 3, [1] * 3)
    rng = np.random.default_rng(6)
    u = bm.extend((bm.closest[:, 2:3] > 0.2) + 0.2 * rng.standard_normal((len(bm), 1)))
    T = 9
    joint, time = joint_flow(flow, 0.01, T)
    assert joint.joint
    one = cf.regularize(bm, u, flow, 0.01, limiter=False)
    together = cf.regularize(bm, np.repeat(u, T, axis=1), joint, time)
    assert together.steps == one.steps
    assert np.max(np.abs(together.u - one.u)) <= 1e-10 * np.max(np.abs(one.u))


def test_joint_recording_in_the_subspace_equals_the_joint_flow_of_all_frames(two_spheres):
    """regularize_recording with a joint flow: the rank-r route equals the flow of all T frames."""
    from cortexflow.mesh.recording import joint_flow

    mesh, ls = two_spheres
    rng = np.random.default_rng(7)
    C, T = 5, 30
    phi = np.cos(2 * mesh.vertices @ rng.standard_normal((3, C)))
    X = rng.standard_normal((C, T))
    flow, time = joint_flow(cf.Beltrami(2.0), 0.02, T)
    f = regularize_recording(ls, phi, X, flow, time)
    assert f.rank == C
    full, _ = regularize_vertices(ls, (phi @ X)[None], flow, time)
    expected = full[0].T[:, :, None]
    np.testing.assert_allclose(f.frames(0, T), expected, rtol=0, atol=1e-9 * np.abs(expected).max())


def test_beltrami_frames_share_one_run_each_as_if_alone(two_spheres):
    """Frames of a Beltrami flow run together (one metric per frame): the same bits as one by one."""
    mesh, ls = two_spheres
    rng = np.random.default_rng(8)
    frames = (mesh.vertices[None, :, 2:3] > 0.2) + 0.2 * rng.standard_normal((3, len(mesh.vertices), 1))
    together, results = regularize_vertices(ls, frames, cf.Beltrami(3.0), 0.01)
    assert len(results) == 2  # one run per part
    for t in range(3):
        alone, _ = regularize_vertices(ls, frames[t:t + 1], cf.Beltrami(3.0), 0.01)
        assert np.array_equal(alone[0], together[t])
