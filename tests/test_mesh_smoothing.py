"""The whole path mesh -> band -> flow -> vertices against exact and mesh-intrinsic references."""
import numpy as np
import pytest

from cortexflow import BandedManifold, Beltrami, Heat, JointBeltrami, PHarmonic, TotalVariation, regularize
from cortexflow.mesh import default_spacing, mesh_level_set, regularize_vertices
from cortexflow.mesh.smoothing import as_frames, fwhm_to_time, smooth_vertex_values
from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band
from cortexflow.pipeline.steps import load_mesh
from data_synth.surfaces import (folded_sphere, icosphere, mesh_heat_reference, real_spherical_harmonic,
                                 sulcal_probe)


def test_spherical_harmonics_decay_exactly():
    v, f = icosphere(6)
    y = np.stack([real_spherical_harmonic(1, 0, v), real_spherical_harmonic(2, 1, v)], axis=1)
    t = 0.1
    out, info = smooth_vertex_values(v, f, y, "heat", time=t, spacing=0.05, unit="m")
    assert out.shape == (1, len(v), 2)
    for j, l in enumerate((1, 2)):
        exact = np.exp(-l * (l + 1) * t) * y[:, j]
        assert np.max(np.abs(out[0, :, j] - exact)) / np.max(np.abs(exact)) <= 2e-3
    assert info["spacing"] == 0.05 and info["band_size"] > 40_000 and info["flow"] == "heat"
    assert info["folds"]["fraction_vertices_unresolved"] == 0.0


def test_frames_and_fwhm():
    v, f = icosphere(3)
    y = real_spherical_harmonic(1, 1, v)
    frames = np.stack([y, 2 * y])[:, :, None]  # (T=2, V, 1)
    t = fwhm_to_time(0.3)
    assert t == pytest.approx(0.09 / (16 * np.log(2)))
    out, info = smooth_vertex_values(v, f, frames, "heat", fwhm=0.3, spacing=0.1, unit="m")
    assert info["time"] == pytest.approx(t) and info["fwhm"] == 0.3
    assert out.shape == (2, len(v), 1)
    np.testing.assert_allclose(out[1], 2 * out[0], rtol=1e-10, atol=1e-12)
    single, _ = smooth_vertex_values(v, f, y, "heat", time=t, spacing=0.1, unit="m")
    np.testing.assert_allclose(single[0], out[0], atol=1e-12)
    # degree-1 harmonic on the unit sphere: e^{-2t}, up to the coarse mesh's error
    np.testing.assert_allclose(single[0, :, 0], np.exp(-2 * t) * y, atol=2e-2 * np.abs(y).max())
    with pytest.raises(ValueError, match="exactly one of time"):
        smooth_vertex_values(v, f, y, "heat", time=1.0, fwhm=0.3, unit="m")
    with pytest.raises(ValueError, match="fwhm is defined for the heat flow only"):
        smooth_vertex_values(v, f, y, "tv", fwhm=0.3, unit="m")
    with pytest.raises(ValueError, match=r"expected shape \(642,\), \(642, m\), \(T, 642\) or \(T, 642, m\)"):
        as_frames(np.zeros((3, 5)), len(v))


def test_a_tolerance_reaches_the_vertices():
    v, f = icosphere(3)
    y = real_spherical_harmonic(2, 1, v)
    fixed, _ = smooth_vertex_values(v, f, y, "heat", time=0.05, spacing=0.1, unit="m")
    out, info = smooth_vertex_values(v, f, y, "heat", time=0.05, spacing=0.1, unit="m", tolerance=1e-4)
    assert info["tolerance"] == 1e-4
    assert 0 < np.max(np.abs(out - fixed)) < 1e-3 * np.max(np.abs(y))


def test_no_leak_across_a_narrow_sulcus():
    # gap 0.06 is just over one grid spacing; the band reaches 0.24 on either side of each bank
    fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.02)
    v, f = fs.vertices, fs.faces
    rho = np.hypot(v[:, 0], v[:, 1])
    u0 = ((fs.bank == 1) & (rho > 0.65) & (rho < 0.85)).astype(float)
    t = 0.005
    ls = mesh_level_set(v, f, spacing=0.05, unit="m")
    assert ls.folds.unresolved[fs.bank != 0].mean() > 0.98
    band = band_to_vertices(ls, regularize(ls.manifold, vertex_to_band(ls, u0), Heat(), t).u)[:, 0]
    ref = mesh_heat_reference(v, f, u0, t)
    lower = fs.bank == -1
    assert band[lower].max() <= ref[lower].max() + 0.02 * np.ptp(u0)
    # the indicator did diffuse along its own bank
    rim = (fs.bank == 1) & (((rho > 0.6) & (rho < 0.64)) | ((rho > 0.86) & (rho < 0.9)))
    assert band[rim].mean() > 0.1 and ref[rim].mean() > 0.1
    # and the test can fail: without bank tags the same band's stencils read the other bank, and its
    # result there is off the reference (unlimited: the bounded extension of the limiter keeps that
    # error inside the data's range, 2.3% here, where the unlimited run shows it whole, 4.5%)
    bm = ls.manifold
    untagged = BandedManifold(bm.band, bm.closest, bm.normals)
    leak = untagged.sample(regularize(untagged, vertex_to_band(ls, u0), Heat(), t, limiter=False).u, v)[:, 0]
    assert np.max(np.abs(leak[lower] - ref[lower])) > 0.03 * np.ptp(u0)


def test_smooth_field_matches_mesh_reference_on_a_folded_sphere():
    # a sulcus the grid resolves (gap 4 h): the band's heat flow is the surface's, and it
    # converges to it as the grid is refined (the lips and the fundus keep tags in the stencils)
    fs = folded_sphere(gap=0.2, depth=0.4, spacing=0.02)
    v, f = fs.vertices, fs.faces
    u0 = np.cos(2 * v[:, 0]) * np.sin(1.5 * v[:, 1] + 0.3) + 0.5 * np.cos(2.5 * v[:, 2])
    t = 0.01
    ref = mesh_heat_reference(v, f, u0, t)
    assert np.linalg.norm(ref - u0) > 0.02 * np.linalg.norm(u0)  # the flow changed something
    errors = []
    for h in (0.05, 0.035):
        out, info = smooth_vertex_values(v, f, u0, "heat", time=t, spacing=h, unit="m")
        errors.append(np.linalg.norm(out[0, :, 0] - ref) / np.linalg.norm(ref - u0))
    assert errors[0] <= 0.10
    assert np.log(errors[0] / errors[1]) / np.log(0.05 / 0.035) >= 2.0


# fsaverage5 (nilearn, offline): the real cortex at h = 0.5 mm; minutes, so marked slow.
# benchmarks/bench_accuracy.py runs the same comparisons on both surfaces and hemispheres and
# reports the numbers (docs/benchmarks-meshes.md).

@pytest.fixture(scope="module")
def fsaverage5_heat():
    from nilearn.datasets import load_fsaverage

    fs = load_fsaverage()
    mesh = fs["pial"].parts["left"]
    v, f = np.asarray(mesh.coordinates, float), np.asarray(mesh.faces, np.int64)
    sphere = np.asarray(fs["sphere"].parts["left"].coordinates, float)
    ls = mesh_level_set(v, f, spacing=0.5, name="fsaverage5 lh.pial")
    return v, f, sphere, ls


@pytest.mark.slow
def test_fsaverage5_no_leak_across_sulci(fsaverage5_heat):
    v, f, _, ls = fsaverage5_heat
    bumps, opposite, seeds = sulcal_probe(v, f, ls.folds.gap_outside)
    assert len(seeds) >= 10 and opposite.sum() > 0
    out = regularize_vertices(ls, bumps[None, :, None], Heat(), 4.0)[0][0, :, 0]
    ref = mesh_heat_reference(v, f, bumps, 4.0, refine=2)
    assert np.max(out[opposite] - ref[opposite]) <= 0.02 * np.ptp(bumps)


@pytest.mark.slow
def test_fsaverage5_heat_matches_mesh_reference(fsaverage5_heat):
    # a field smooth in the spherical registration's coordinates differs across the banks of a
    # sulcus; one smooth in space is nearly equal on both and hides the errors at the folds
    v, f, sphere, ls = fsaverage5_heat

    def cosines(x):
        c = x.mean(0)
        return (np.cos(2 * np.pi * (x[:, 0] - c[0]) / 50) * np.sin(2 * np.pi * (x[:, 1] - c[1]) / 60)
                + 0.5 * np.cos(2 * np.pi * (x[:, 2] - c[2]) / 45))

    u0 = np.column_stack([cosines(sphere), cosines(v)])
    out = regularize_vertices(ls, u0[None], Heat(), 4.0)[0][0]
    ref = mesh_heat_reference(v, f, u0, 4.0, refine=2)
    errors = np.linalg.norm(out - ref, axis=0) / np.linalg.norm(ref - u0, axis=0)
    # measured 7.3% and 5.4% here (refine 2; 7.2% and 5.1% against refine 3 in bench_accuracy), with the
    # axes at contacts of two banks dropped and, where every axis would go, the Laplacian in tangent-plane
    # form (flows.contacts.ContactClosure; 8.8% and 6.4% with the two axes closest to the normal kept there
    # instead); the bounds leave half a point for the reference and the platform. The goal at
    # 0.5 mm, 3%, is not reached
    assert errors[0] <= 0.078 and errors[1] <= 0.06, errors


@pytest.mark.parametrize("flow", [Heat(), pytest.param(Beltrami(1.0), marks=pytest.mark.slow),
                                  pytest.param(TotalVariation(1.0), marks=pytest.mark.slow)],
                         ids=["heat", "beltrami", "tv"])
@pytest.mark.parametrize("hemisphere", ["left", "right"])
def test_no_growing_mode_on_fsaverage5_pial_at_its_default_spacing(hemisphere, flow):
    """Noise decays under the heat flow on the whole band, for a long time: the closest-point operator of
    a folded cortex has no growing mode. With every axis dropped at the nodes between two banks the noise
    grew past ten times its size by t = 20 mm^2 here (the growth check stops the run), and recordings'
    heat runs of t = 100 mm^2 returned maps far beyond their data; with one axis kept at those nodes
    (the one closest to the normal) the largest value on the right hemisphere fell, then grew again
    from t = 37 mm^2. The face-flux flows drop the same axes (contact_links) and keep closed faces
    where heat takes its tangent-plane form: Beltrami on noise this small is their linear flow. TV's
    compact stencil takes the tangent-plane form there too (semi-implicit steps; epsilon 1: noise this
    small sees a uniform coefficient)."""
    meshes = {h: load_mesh(f"fsaverage5:pial_{h}") for h in ("left", "right")}
    # the whole cortex's default spacing (the finer of the hemispheres', 0.718 mm), on each hemisphere
    spacing = min(default_spacing(m.vertices, m.faces) for m in meshes.values())
    ls = mesh_level_set(meshes[hemisphere].vertices, meshes[hemisphere].faces, spacing=spacing, unit="mm")
    noise = 1e-6 * np.random.default_rng(0).standard_normal(len(ls.manifold))
    # the nodes the extension reads, whose values every result depends on (the compact stencil's rows
    # leave the band's outer nodes, which nothing reads, as they are)
    read = np.zeros(len(ls.manifold), dtype=bool)
    read[ls.manifold.plan.nodes()] = True
    largest = []
    regularize(ls.manifold, noise, flow, 60.0, limiter=False, record_energy=False,
               callback=lambda step, t, u: largest.append(np.abs(u[read]).max()))
    assert len(largest) >= 10 and largest[-1] < 0.2 * np.abs(noise[read]).max()
    assert np.all(np.diff(largest) <= 0), largest  # every step: no mode grows


def _turned_folded_sphere(h):
    """The folded sphere (banks 0.06 apart) turned so that no grid axis is along the banks' normal, at
    spacing h; returns the domain, a unit direction in the banks' plane and the mask of the nodes whose
    closest points lie on the flat part of the banks."""
    from scipy.spatial.transform import Rotation

    fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.02)
    turn = Rotation.from_euler("xy", [35, 20], degrees=True).as_matrix()
    # the turned polygon's banks touch at rounding level where the fundus meets them
    dom = mesh_level_set(fs.vertices @ turn.T, fs.faces, spacing=h, unit="m", allow_self_intersections=True).manifold
    flat = dom.closest @ turn
    radius = np.hypot(flat[:, 0], flat[:, 1])
    on_banks = (np.abs(np.abs(flat[:, 2]) - 0.03) < 1e-9) & (radius > 0.65) & (radius < 0.9)
    return dom, turn @ np.array([1.0, 0.0, 0.0]), on_banks


def test_the_laplacian_between_two_banks_converges_whatever_the_axes():
    """Nodes between the banks of a narrow fold meet the other bank along every axis; the two axes they
    kept have closed faces, an error of order |grad u| / h. Their tangent-plane forms
    (flows.contacts.ContactClosure) converge instead: the heat Laplacian's, and the compact TV stencil's
    (its face coefficients at the faces between c and c +- r t_k). Folded sphere turned so that no grid
    axis is along the banks' normal; u = s^2, s = e . x for a direction e in the banks' plane, is
    constant along the normal; on the flat banks its Laplace-Beltrami operator is 2, its TV velocity
    div(grad u / |grad u|_eps) is 2 eps^2 / (4 s^2 + eps^2)^(3/2) and its Beltrami velocity (beta 1)
    g^-1/2 div(grad u / g^1/2), g = 1 + |grad u|^2, is 2 / (1 + 4 s^2)^2."""
    from cortexflow.flows.contacts import ContactClosure, band_links, contact_closure, contact_links
    from cortexflow.flows.operator import ClosestPointOperator
    from cortexflow.kernels import fused, implicit

    eps = 1.0
    errors = {}
    for h in (0.02, 0.01):
        dom, along, on_banks = _turned_folded_sphere(h)
        s = dom.closest @ along
        u = (s ** 2)[:, None]
        w = dom.extend(u)
        inv_h2 = 1.0 / np.asarray(dom.spacing) ** 2
        kept = np.empty_like(u)
        fused.heat_velocity(u, w, dom.neighbors, contact_links(dom), inv_h2, 0.0, kept)
        closure = contact_closure(dom)
        tangent = closure.apply(u, w, 0.0, kept.copy())
        nodes = np.intersect1d(closure.nodes, np.flatnonzero(on_banks))
        assert len(nodes) > 1000
        errors[h] = [float(np.sqrt(np.mean((lap[nodes, 0] - 2.0) ** 2))) for lap in (kept, tangent)]
        tv = TotalVariation(eps).for_domain(dom)  # the compact stencil
        op = ClosestPointOperator(dom, tv, 1)
        tv_tangent = op(u, np.empty_like(u))
        tv_kept = np.empty_like(u)
        implicit.frozen_operator(w, u, dom.neighbors, contact_links(dom), inv_h2, tv.face_coefficients(dom, w, op.work),
                                 tv_kept)
        nodes = np.intersect1d(contact_closure(dom, diagonals=True).nodes, np.flatnonzero(on_banks))
        assert len(nodes) > 1000
        exact = 2 * eps ** 2 * (4 * s[nodes] ** 2 + eps ** 2) ** -1.5
        errors[h] += [float(np.sqrt(np.mean((v[nodes, 0] - exact) ** 2))) for v in (tv_kept, tv_tangent)]
        beltrami = Beltrami(1.0)
        op = ClosestPointOperator(dom, beltrami, 1)
        b_tangent = op(u, np.empty_like(u))
        b_kept = np.empty_like(u)
        spacing = np.asarray(dom.spacing)
        fused.velocity(u, w, dom.neighbors, band_links(dom), contact_links(dom), dom.normals, 1 / spacing,
                       0.5 / spacing, *beltrami._flux(1), op.penalty,
                       np.empty(fused.scratch_shape(len(dom), 1, 3, 3, 2)), b_kept)
        exact = 2.0 / (1.0 + 4.0 * s[nodes] ** 2) ** 2  # u_ss / g^2, g = 1 + beta^2 u_s^2
        errors[h] += [float(np.sqrt(np.mean((v[nodes, 0] - exact) ** 2))) for v in (b_kept, b_tangent)]
    ((kept_coarse, coarse, tv_kept_coarse, tv_coarse, b_kept_coarse, b_coarse),
     (kept_fine, fine, tv_kept_fine, tv_fine, b_kept_fine, b_fine)) = errors.values()
    assert fine < 0.01 and np.log2(coarse / fine) >= 1.8, errors  # second order (measured 2.97)
    assert kept_fine > 1.5 * kept_coarse > 20, errors  # the closed faces' error grows like 1 / h
    assert tv_fine < 0.01 and np.log2(tv_coarse / tv_fine) >= 1.8, errors  # measured 0.0194, 0.0026: 2.9
    assert tv_kept_fine > 1.5 * tv_kept_coarse > 10, errors  # 11.6, 23.2
    assert b_fine < 0.02 and np.log2(b_coarse / b_fine) >= 1.8, errors
    assert b_kept_fine > 1.5 * b_kept_coarse > 5, errors
    # no node to serve: the velocity stays as it was
    assert np.array_equal(ContactClosure(dom, np.zeros(0, dtype=np.int64)).apply(u, w, 0.0, kept.copy()), kept)


@pytest.mark.parametrize("flow", [Beltrami(1.0), TotalVariation(0.5), PHarmonic(1.5, 0.1, stencil="projected"),
                                  JointBeltrami(1.0)], ids=["beltrami", "tv-compact", "pharmonic-projected", "joint"])
def test_every_flow_drops_the_axes_at_contacts(flow):
    """At a node that meets the other bank along an axis, the face to the other bank is closed (no flux
    crosses); the node's divergence leaves out both faces of that axis (flows.contacts.contact_links), as
    the heat Laplacian does. A field linear along the flat banks then has zero velocity there, where
    the one-sided difference of the closed face errs by about |grad u| sin(angle) / h (the turned
    folded sphere of the test above, h = 0.02)."""
    from cortexflow.flows.contacts import band_links, contact_links
    from cortexflow.flows.operator import ClosestPointOperator
    from cortexflow.kernels import fused3, implicit, sheets

    dom, along, on_banks = _turned_folded_sphere(0.02)
    links = band_links(dom)
    labels = dom.labels if dom.labels is not None else np.zeros(0, dtype=np.int32)
    dropped, kept = np.empty_like(links), np.empty(len(links), dtype=bool)
    sheets.drop_contact_axes(links, dom.neighbors, labels, dom.normals, dropped, kept)
    assert np.array_equal(dropped, contact_links(dom))
    u = (dom.closest @ along)[:, None]  # |grad u| = 1, constant along the normals
    w = dom.extend(u)
    # where the velocity's stencil (two hops) holds only nodes whose extension reproduces u: elsewhere the
    # extension's stencils reach the curved fundus, where u is not linear in the grid's coordinates
    exact = np.abs(w - u)[:, 0] < 1e-12
    for _ in range(2):
        exact &= np.all(np.where(dom.neighbors >= 0, exact[np.maximum(dom.neighbors, 0)], True), axis=1)
    # the nodes that dropped an axis (those that kept two axes keep their closed faces)
    nodes = np.flatnonzero(on_banks & exact & (dropped != links) & ~kept)
    assert len(nodes) > 1000
    flow = flow.for_domain(dom)
    op = ClosestPointOperator(dom, flow, 1)
    velocity = op(u, np.empty_like(u))
    closed = np.empty_like(u)  # the same flow with the closed faces in the divergence
    h = np.asarray(dom.spacing, dtype=float)
    if getattr(flow, "stencil", None) == "compact":
        implicit.frozen_operator(w, u, dom.neighbors, links, 1.0 / h ** 2, flow.face_coefficients(dom, w, op.work),
                                 closed)
    else:
        kind, group, beta, p, eps = flow._flux(1)
        fused3.velocity(u, w, dom.neighbors, links, links, dom.normals, 1.0 / h, 0.5 / h, kind, group, beta, p, eps,
                        0.0, np.empty(fused3.scratch_shape(len(dom), 1, 3, 3, 2)), closed)
    assert np.max(np.abs(velocity[nodes])) < 1e-9, np.max(np.abs(velocity[nodes]))
    assert np.min(np.abs(closed[nodes])) > 5.0  # of the order of 1 / h = 50 (Beltrami: 8.55)


def test_frames_batched_between_two_banks_equal_frames_one_at_a_time():
    """The tangent-plane forms at contacts (numpy, per channel group) keep a batch of frames (Beltrami
    groups of one, TV channel by channel) bit for bit equal to each frame run alone."""
    from cortexflow.flows.contacts import contact_closure

    dom, along, _ = _turned_folded_sphere(0.02)
    closure = contact_closure(dom, diagonals=True)
    assert len(closure.nodes) > 1000
    s = dom.closest @ along
    rng = np.random.default_rng(1)
    u0 = dom.extend(np.stack([np.sin(3 * s), (s > 0.2).astype(float)], 1) + 0.05 * rng.standard_normal((len(dom), 2)))
    # the frozen rows sample c +- r t_k with a plan of their own (least-squares rows included): the bits of
    # the plan of all the points, which the explicit compact velocity samples
    w = dom.extend(u0)
    frozen = closure.frozen_rows(w, u0, closure.face_coefficients(w, 1.0, 0.1), np.zeros_like(u0))
    assert np.array_equal(frozen, closure.compact_velocity(w, u0, 1.0, 0.1, np.zeros_like(u0)))
    for batch, single in ((Beltrami(2.0, group=1), Beltrami(2.0)), (TotalVariation(0.1), TotalVariation(0.1))):
        together = regularize(dom, u0, batch, 0.002, record_energy=False)
        for j in range(2):
            alone = regularize(dom, u0[:, j], single, 0.002, record_energy=False)
            assert np.array_equal(alone.u[:, 0], together.u[:, j]), (batch, j)


def test_a_growing_mode_is_an_error_not_a_result():
    """Banks 0.4 spacings apart: the band cannot tell them apart and its operator has a growing mode;
    the run stops with the reason instead of returning values far outside the data's."""
    fs = folded_sphere(gap=0.02, depth=0.4, spacing=0.02)
    ls = mesh_level_set(fs.vertices, fs.faces, spacing=0.05, unit="m")
    noise = 1e-6 * np.random.default_rng(0).standard_normal(len(ls.manifold))
    with pytest.raises(FloatingPointError, match="grew to .* times the data's largest value .* use a finer spacing"):
        regularize(ls.manifold, noise, Heat(), 2.0, limiter=False, record_energy=False)
