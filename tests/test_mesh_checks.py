"""Mesh checks: every bad mesh gives a clear error; safe repairs fix what they claim."""
import numpy as np
import pytest

from cortexflow.mesh import MeshError, check_mesh, check_units, inspect_mesh, mesh_level_set, repair_mesh, write_mesh
from data_synth.surfaces import icosphere


@pytest.fixture(scope="module")
def sphere():
    return icosphere(2)


def _non_manifold(v, f):
    # a fin: a third face on an existing edge
    a, b = f[0, 0], f[0, 1]
    return np.vstack([v, [[2.0, 2.0, 2.0]]]), np.vstack([f, [[a, b, len(v)]]])


def _self_intersecting(v, f):
    return np.vstack([v, v + [0.5, 0, 0]]), np.vstack([f, f + len(v)])


@pytest.mark.parametrize("case, match", [
    ("empty vertices", r"vertices: expected a non-empty \(V, 3\) array"),
    ("empty faces", r"faces: expected a non-empty \(F, 3\) array"),
    ("nan", r"vertices: 1 vertices have NaN or infinite coordinates \(first: vertex 7\)"),
    ("out of range", r"faces: 1 faces index vertices outside \[0, 162\) \(first: face 3"),
    ("open", r"the surface is open \(\d+ boundary edges\).*close the holes"),
    ("non-manifold", r"non-manifold edges \(shared by more than two faces\)"),
    ("self-intersecting", r"faces intersect other faces.*allow_self_intersections=True"),
])
def test_bad_meshes_are_refused(sphere, case, match, tmp_path):
    v, f = sphere
    if case == "empty vertices":
        v = np.zeros((0, 3))
    elif case == "empty faces":
        f = np.zeros((0, 3), int)
    elif case == "nan":
        v = v.copy()
        v[7, 1] = np.nan
    elif case == "out of range":
        f = f.copy()
        f[3, 2] = len(v)
    elif case == "open":
        f = f[:-2]
    elif case == "non-manifold":
        v, f = _non_manifold(v, f)
    elif case == "self-intersecting":
        v, f = _self_intersecting(v, f)
    with pytest.raises(MeshError, match=match) as info:
        mesh_level_set(v, f, spacing=0.2, unit="m", name="cortex.gii")
    assert str(info.value).startswith("cortex.gii: ")
    assert list(tmp_path.iterdir()) == []


def test_write_mesh_leaves_nothing_on_bad_arrays(tmp_path):
    with pytest.raises(MeshError, match=r"x.gii: vertices: expected a non-empty \(V, 3\) array"):
        write_mesh(tmp_path / "x.gii", np.zeros((3, 2)), np.zeros((1, 3), int))
    assert list(tmp_path.iterdir()) == []


def test_self_intersections_can_be_allowed(sphere):
    v, f = _self_intersecting(*sphere)
    report = inspect_mesh(v, f)
    assert report.self_intersecting_faces > 0 and report.components == 2
    ls = mesh_level_set(v, f, spacing=0.2, unit="m", allow_self_intersections=True)
    assert len(ls.band) > 0


def test_units_check():
    v, _ = icosphere(1, radius=0.07)  # a hemisphere-sized sphere in metres
    check_units(v, "m")
    with pytest.raises(MeshError, match=r"lh.pial: the bounding box is 0.2425 mm across.*unit looks wrong; if the coordinates are in m, pass unit='m'"):
        check_units(v, "mm", name="lh.pial")


def test_repairs_orientation_welding_and_degenerate_faces(sphere):
    v, f = sphere
    mixed = f.copy()
    mixed[::3] = mixed[::3, ::-1]
    rep = inspect_mesh(v, mixed)
    assert not rep.orientation_consistent
    with pytest.raises(MeshError, match="orientation is inconsistent; repair_mesh"):
        check_mesh(v, mixed)
    v2, f2, done = repair_mesh(v, mixed)
    rep2 = check_mesh(v2, f2)
    assert rep2.signed_volume > 0 and "re-oriented faces coherently" in done
    # inward (flipped) mesh: flipped back
    _, f3, done = repair_mesh(v, f[:, ::-1])
    assert done == ["flipped 1 inward-facing components"] and np.array_equal(f3, f)
    # unwelded copy of every corner + a degenerate face + an unreferenced vertex
    soup = v[f].reshape(-1, 3)
    faces = np.arange(len(soup)).reshape(-1, 3)
    soup = np.vstack([soup, [[9.0, 9, 9]]])
    faces = np.vstack([faces, [[0, 0, 1]]])
    rep = inspect_mesh(soup, faces)
    assert rep.duplicate_vertices > 0 and rep.degenerate_faces == 1 and rep.unreferenced_vertices == 1
    v4, f4, done = repair_mesh(soup, faces)
    assert len(v4) == len(v) and len(f4) == len(f) and len(done) == 3
    check_mesh(v4, f4)


def test_synthetic_folded_sphere_is_clean():
    from data_synth.surfaces import folded_sphere

    fs = folded_sphere(sulci=(-0.4, 0.3), gap=0.05, depth=0.3, spacing=0.03)
    rep = check_mesh(fs.vertices, fs.faces)
    assert rep.components == 1 and rep.signed_volume > 0 and rep.self_intersecting_faces == 0
    assert set(np.unique(fs.bank)) == {-2, -1, 0, 1, 2}
    # banks are flat and exactly a gap apart
    for k in (1, 2):
        upper, lower = fs.vertices[fs.bank == k, 2], fs.vertices[fs.bank == -k, 2]
        np.testing.assert_allclose(upper.min() - lower.max(), fs.gap, atol=1e-12)
        assert np.ptp(upper) < 1e-12 and np.ptp(lower) < 1e-12
