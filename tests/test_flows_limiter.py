"""The maximum-principle limiter: bounded extension, range clip, defaults, refusals, no loss of order."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.kernels.bounded import central_lines
from cortexflow.mesh import mesh_level_set
from cortexflow.mesh.smoothing import smooth_vertex_values
from data_synth.surfaces import folded_sphere, sphere_points

SPHERE = cf.ImplicitManifold.sphere()
FLOWS = [cf.Heat(), cf.Isotropic(), cf.PHarmonic(1.5, 1e-2), cf.TotalVariation(1e-2), cf.Beltrami(10.0)]
IDS = ["heat", "isotropic", "p=1.5", "tv", "beltrami"]


@pytest.fixture(scope="module")
def sphere_band():
    return cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)


def _cap(bm):
    return bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float))


def test_bounded_extension_stays_in_each_cell_range(sphere_band):
    bm = sphere_band
    u = _cap(bm)
    plain, bounded = bm.extend(u), bm.extend(u, bounded=True)
    assert plain.min() < -0.03 and plain.max() > 1.03  # the cubic overshoots next to the jump
    # every bounded value lies in the range of its cell's 2^3 nodes
    lines = central_lines(3)
    starts = bm.plan.line_start[:, lines]
    cell = u[(starts[:, :, None] + np.arange(1, 3)).reshape(len(bm), -1)]
    assert np.all(bounded >= cell.min(1) - 1e-15) and np.all(bounded <= cell.max(1) + 1e-15)
    # and equals the cubic (to rounding) wherever the cubic is inside that range
    inside = (plain >= cell.min(1) - 1e-12) & (plain <= cell.max(1) + 1e-12)
    assert inside.mean() > 0.8  # all but the nodes next to the edge
    np.testing.assert_allclose(bounded[inside], plain[inside], rtol=0, atol=1e-12)


@pytest.mark.parametrize("flow", FLOWS, ids=IDS)
def test_every_scalar_flow_keeps_a_sharp_cap_in_range(sphere_band, flow):
    bm = sphere_band
    u0 = _cap(bm)
    points = sphere_points(5000)
    res = cf.regularize(bm, u0, flow, 0.01, record_energy=False)
    assert res.limited
    at_points = bm.sample(res.u, points, bounded=True)
    for values in (res.u, at_points):
        assert values.min() >= -1e-12 and values.max() <= 1 + 1e-12
    assert np.ptp(at_points) > 0.9  # the edge is still there, not clipped away


@pytest.mark.parametrize("flow", [cf.TotalVariation(1e-2), cf.Beltrami(10.0)], ids=["tv", "beltrami"])
def test_without_the_limiter_edge_preserving_flows_leave_the_range(sphere_band, flow):
    """The test above can fail: the same runs unlimited overshoot the cap by percents."""
    bm = sphere_band
    res = cf.regularize(bm, _cap(bm), flow, 0.01, record_energy=False, limiter=False)
    assert not res.limited
    assert res.u.min() < -0.01 or res.u.max() > 1.01


def test_limiter_is_per_channel(sphere_band):
    bm = sphere_band
    cap = _cap(bm)
    u0 = np.stack([cap, 3.0 - 2.0 * cap, 0.5 * cap], axis=1)
    res = cf.regularize(bm, u0, cf.TotalVariation(1e-2), 0.01, record_energy=False)
    assert res.limited
    for j in range(3):
        assert res.u[:, j].min() >= u0[:, j].min() - 1e-12 and res.u[:, j].max() <= u0[:, j].max() + 1e-12
    single = cf.regularize(bm, u0[:, 1], cf.TotalVariation(1e-2), 0.01, record_energy=False)
    np.testing.assert_allclose(single.u[:, 0], res.u[:, 1], rtol=0, atol=1e-12)


def test_defaults_and_refusals(sphere_band):
    bm = sphere_band
    u3 = np.stack([_cap(bm)] * 3, axis=1)
    assert not cf.regularize(bm, u3, cf.Beltrami(2.0), 0.001, record_energy=False).limited  # coupled channels
    with pytest.raises(ValueError, match="breaks the coupling of the beltrami flow's 3 channels"):
        cf.regularize(bm, u3, cf.Beltrami(2.0), 0.001, limiter=True)
    unit = bm.extend_function(lambda x: x / np.linalg.norm(x, axis=1, keepdims=True))
    res = cf.regularize(bm, unit, cf.Heat(), 0.001, constraint=cf.flows.constraints.UnitNorm(), record_energy=False)
    assert not res.limited
    with pytest.raises(ValueError, match="cannot be combined with a value constraint"):
        cf.regularize(bm, unit, cf.Heat(), 0.001, constraint=cf.flows.constraints.UnitNorm(), limiter=True)
    with pytest.raises(TypeError, match="limiter must be True, False or None"):
        cf.regularize(bm, u3[:, 0], cf.Heat(), 0.001, limiter="on")
    assert not cf.regularize(bm, u3[:, 0], cf.Heat(), 0.001, limiter=False, record_energy=False).limited


class _Unbounded(cf.GraphDomain):
    bounded_extension = False


def test_a_domain_without_a_bounded_extension_runs_unlimited():
    grid = cf.Grid([0, 0], 1.0 / 16, [16, 16])
    graph = cf.GraphDomain(grid, lambda x: 0.1 * np.sin(2 * np.pi * x[:, 0]))
    u0 = (graph.closest[:, 0] > 0.5).astype(float)
    assert cf.regularize(graph, u0, cf.TotalVariation(0.05), 0.001, record_energy=False).limited
    plain = _Unbounded(grid, lambda x: 0.1 * np.sin(2 * np.pi * x[:, 0]))
    assert not cf.regularize(plain, u0, cf.TotalVariation(0.05), 0.001, record_energy=False).limited
    with pytest.raises(ValueError, match="needs a bounded extension"):
        cf.regularize(plain, u0, cf.TotalVariation(0.05), 0.001, limiter=True)


def test_no_loss_of_order_where_the_clip_acts_at_smooth_extrema():
    """u0 = a.x for a direction off the grid axes: its extrema fall inside grid cells, where the
    clip changes the extension by O(h^2). The error and the order stay those of the unlimited run."""
    a = np.array([0.31, 0.52, 0.795])
    a /= np.linalg.norm(a)
    points = sphere_points(3000)
    exact = np.exp(-1.0) * points @ a
    errors = {True: [], False: []}
    for h in (0.1, 0.05):
        bm = cf.BandedManifold.from_implicit(SPHERE, h, [-1] * 3, [1] * 3, hops=1)
        u0 = bm.extend_function(lambda x: x @ a)
        for limited in (True, False):
            res = cf.regularize(bm, u0, cf.Heat(), 0.5, record_energy=False, limiter=limited)
            got = bm.sample(res.u, points, bounded=limited)[:, 0]
            errors[limited].append(np.max(np.abs(got - exact)) / np.max(np.abs(exact)))
    order = np.log(errors[True][0] / errors[True][1]) / np.log(2)
    assert order >= 1.8, errors
    assert errors[True][1] <= 1.1 * errors[False][1], errors


def test_folded_surface_with_a_sharp_edge_stays_in_range():
    """The light version of the fsaverage5 case: a narrow sulcus (tagged stencils and the
    least-squares fallback rows) and an indicator whose edge runs across both banks."""
    fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.02)
    v, f = fs.vertices, fs.faces
    u0 = (v[:, 0] > 0.1).astype(float) * 2.0 + 0.5
    for flow in ("tv", "beltrami"):
        out, _ = smooth_vertex_values(v, f, u0, flow, time=0.002, spacing=0.05, unit="m", beta=10.0)
        assert out.min() >= 0.5 - 1e-12 and out.max() <= 2.5 + 1e-12, (flow, out.min(), out.max())
    ls = mesh_level_set(v, f, spacing=0.05, unit="m")
    assert len(ls.manifold._extension_fallback().targets) > 0  # the fallback rows were exercised


@pytest.mark.slow
@pytest.mark.parametrize("flow", ["heat", "tv", "beltrami"])
def test_fsaverage5_thickness_with_its_medial_wall_stays_in_range(flow):
    """FreeSurfer thickness (medial wall at 0) on fsaverage5 at 1.5 mm for t = 4 mm^2
    (benchmarks/bench_stiff.py --case range prints the same runs with the limiter off)."""
    from nilearn import datasets

    fs = datasets.load_fsaverage("fsaverage5")
    pial = fs["pial"].parts["left"]
    v, f = np.asarray(pial.coordinates, float), np.asarray(pial.faces, np.int64)
    thickness = np.asarray(datasets.load_fsaverage_data("fsaverage5", data_type="thickness").data.parts["left"],
                           float)
    out, _ = smooth_vertex_values(v, f, thickness, flow, time=4.0, spacing=1.5, beta=10.0)
    assert out.min() >= thickness.min() - 1e-12 and out.max() <= thickness.max() + 1e-12
