"""The pipeline steps used alone."""
import numpy as np
import pytest

from cortexflow.mesh import Mesh, vertex_normals
from cortexflow.pipeline import Regularizer, build_levelset, load_mesh, load_values
from data_synth.surfaces import icosphere


@pytest.fixture(scope="module")
def sphere_levelset():
    v, f = icosphere(2)
    return build_levelset(Mesh(v, f, "m", "sphere"), spacing=0.2)


def test_builtin_fsaverage5():
    mesh = load_mesh("fsaverage5:pial_left")
    assert mesh.vertices.shape == (10242, 3) and mesh.unit == "mm"
    thickness = load_values("fsaverage5:thickness_left", mesh)
    assert thickness.shape == (1, 10242, 1) and 1.5 < np.median(thickness) < 3.5  # mm


@pytest.mark.parametrize("name", ["fsaverage5:pial_middle", "fsaverage5:wm_left", "fsaverage5:"])
def test_builtin_names_checked(name):
    with pytest.raises(ValueError, match=r"expected fsaverage5:<surface>\[_<hemi>\]"):
        load_mesh(name)


def test_builtin_whole_cortex_has_two_parts_without_crossed_faces():
    from cortexflow.mesh import inspect_mesh, mesh_parts

    mesh = load_mesh("fsaverage5:pial")
    assert mesh.part_names == ("left", "right") and mesh.vertices.shape == (20484, 3)
    parts = mesh_parts(mesh)
    assert [p.name for p in parts] == ["left", "right"] and [len(p.vertices) for p in parts] == [10242, 10242]
    for p in parts:  # nilearn's right hemisphere has 4 crossed faces; the built-in one none
        assert inspect_mesh(p.mesh.vertices, p.mesh.faces).self_intersecting_faces == 0
    right = load_mesh("fsaverage5:pial_right")
    np.testing.assert_array_equal(right.vertices, mesh.vertices[10242:])
    thickness = load_values("fsaverage5:thickness", mesh)
    assert thickness.shape == (1, 20484, 1)
    with pytest.raises(ValueError, match="built-in surfaces are in millimetres"):
        load_mesh("fsaverage5:pial", unit="m")


def test_regularizer_arguments(sphere_levelset):
    with pytest.raises(ValueError, match="exactly one of time"):
        Regularizer(sphere_levelset, "heat")
    with pytest.raises(ValueError, match="exactly one of time"):
        Regularizer(sphere_levelset, "heat", time=1.0, fwhm=1.0)
    with pytest.raises(ValueError, match="fwhm is defined for the heat flow only"):
        Regularizer(sphere_levelset, "tv", fwhm=1.0)
    with pytest.raises(ValueError, match="constraint must be one of"):
        Regularizer(sphere_levelset, "heat", time=1.0, constraint="positive")
    reg = Regularizer(sphere_levelset, "heat", fwhm=0.1)
    assert reg.time == pytest.approx(0.1**2 / (16 * np.log(2)))
    with pytest.raises(ValueError, match="scheme must be one of"):
        Regularizer(sphere_levelset, "heat", time=1.0, scheme="implicit")


def test_regularizer_runs_the_scheme_asked_for(sphere_levelset):
    """The scheme reaches the flow: Chebyshev exp(t A) (unlimited) against the default limited RKL2 run."""
    frame = sphere_levelset.vertices[:, 2:3]  # a degree-1 harmonic: decays like exp(-2 t)
    exact = np.exp(-2 * 0.05) * frame
    reg = Regularizer(sphere_levelset, "heat", time=0.05, scheme="chebyshev")
    assert reg.parameters["scheme"] == "chebyshev"
    cheb, diag = reg(frame)
    assert diag["steps"] == 1
    rkl2, diag = Regularizer(sphere_levelset, "heat", time=0.05)(frame)
    assert diag["steps"] >= 10
    for values in (cheb, rkl2):
        assert np.max(np.abs(values - exact)) < 0.05 * np.max(np.abs(exact))


def test_more_stages_take_fewer_longer_steps_of_the_same_flow(sphere_levelset):
    """max_stages reaches the flow: a long heat run (stability-bound at 12 stages per step) takes fewer,
    longer steps with 30 stages, never fewer than 10, to nearly the same result."""
    frame = 1.0 + sphere_levelset.vertices[:, 2:3]  # the degree-1 part decays like exp(-2 t)
    exact = 1.0 + np.exp(-2 * 8.0) * sphere_levelset.vertices[:, 2:3]
    with pytest.raises(ValueError, match="max_stages must be an integer >= 2, got 1"):
        Regularizer(sphere_levelset, "heat", time=8.0, max_stages=1)
    reg = Regularizer(sphere_levelset, "heat", time=8.0, max_stages=30)
    assert reg.parameters["max_stages"] == 30
    fast, fast_diag = reg(frame)
    default, default_diag = Regularizer(sphere_levelset, "heat", time=8.0)(frame)
    assert 10 <= fast_diag["steps"] < default_diag["steps"] / 2
    assert np.max(np.abs(fast - default)) < 1e-3 and np.max(np.abs(fast - exact)) < 0.01


def test_tangent_constraint_keeps_vectors_tangent(sphere_levelset):
    v, f = sphere_levelset.vertices, sphere_levelset.faces
    n = vertex_normals(v, f)
    rng = np.random.default_rng(0)
    field = rng.normal(size=v.shape)
    field -= np.sum(field * n, axis=1, keepdims=True) * n
    free, _ = Regularizer(sphere_levelset, "beltrami", time=0.01, beta=1.0)(field)
    tangent, diag = Regularizer(sphere_levelset, "beltrami", time=0.01, beta=1.0, constraint="tangent")(field)
    normal_part = lambda u: np.abs(np.sum(u * n, axis=1)).max() / np.linalg.norm(u, axis=1).max()
    assert normal_part(tangent) < 0.05 and diag["residual"] < 1e-8
    assert normal_part(tangent) < normal_part(free)


def test_tangent_and_unit_constraints_together_by_name(sphere_levelset):
    """By name, "tangent+unit" gives unit tangent fields (and "unit, tangent" the same constraint)."""
    from cortexflow.flows.constraints import Combined, Tangent, UnitNorm, constraint_from_names

    assert [type(c) for c in constraint_from_names("unit, tangent").parts] == [Tangent, UnitNorm]
    assert isinstance(constraint_from_names("tangent+unit"), Combined)
    v, f = sphere_levelset.vertices, sphere_levelset.faces
    n = vertex_normals(v, f)
    rng = np.random.default_rng(3)
    field = np.cross(n, rng.normal(size=3)) + 0.2 * rng.normal(size=v.shape)  # neither tangent nor unit
    with pytest.warns(UserWarning, match="violate the constraint"):
        out, diag = Regularizer(sphere_levelset, "beltrami", time=0.01, beta=1.0, constraint="tangent+unit")(field)
    assert diag["residual"] < 1e-10
    # at the vertices (sampled from the band) both hold to the interpolation error, except next to the
    # zeros a unit tangent field on a sphere must have (the hairy-ball theorem)
    assert np.quantile(np.abs(np.linalg.norm(out, axis=1) - 1), 0.95) < 0.05
    assert np.quantile(np.abs(np.sum(out * n, axis=1)), 0.95) < 0.05


def test_values_whose_shape_does_not_say_their_axes_need_a_layout(tmp_path):
    v, f = icosphere(1)
    mesh = Mesh(v, f, "mm", "ico")
    V = len(v)
    rows = np.arange(V * 3, dtype=float).reshape(V, 3)
    np.save(tmp_path / "vk.npy", rows)
    with pytest.raises(ValueError, match="3 channels of one frame, or 3 frames"):
        load_values(tmp_path / "vk.npy", mesh)
    assert load_values(tmp_path / "vk.npy", mesh, layout="vertices x channels").shape == (1, V, 3)
    frames = load_values(tmp_path / "vk.npy", mesh, layout="vertices x time")
    assert frames.shape == (3, V, 1) and frames[2, 5, 0] == rows[5, 2]
    np.save(tmp_path / "vv.npy", np.ones((V, V)))
    with pytest.raises(ValueError, match="does not say which axis"):
        load_values(tmp_path / "vv.npy", mesh)
    assert load_values(tmp_path / "vv.npy", mesh, layout="time x vertices").shape == (V, V, 1)
    with pytest.raises(ValueError, match="puts the vertices on axis 1"):
        load_values(tmp_path / "vk.npy", mesh, layout="time x vertices")
