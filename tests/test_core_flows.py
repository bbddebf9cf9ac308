"""Properties of the flows: limits, the Gram-Schmidt path, energy decrease, edge preservation, channel coupling."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.flows import ClosestPointOperator
from data_synth.surfaces import sphere_points

SPHERE = cf.ImplicitManifold.sphere()


@pytest.fixture(scope="module")
def sphere_band():
    return cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)


def _velocity(bm, flow, u):
    op = ClosestPointOperator(bm, flow, u.shape[1])
    return op(u, np.empty_like(u))


@pytest.mark.parametrize("m", [1, 3])
def test_gram_schmidt_velocity_equals_closed_form_on_the_band(sphere_band, m):
    rng = np.random.default_rng(m)
    u = sphere_band.extend(rng.standard_normal((len(sphere_band), m)))
    closed = _velocity(sphere_band, cf.Beltrami(3.0, form="closed"), u)
    gs = _velocity(sphere_band, cf.Beltrami(3.0, form="gram-schmidt"), u)
    assert np.max(np.abs(gs - closed)) <= 1e-10 * np.max(np.abs(closed))


@pytest.mark.parametrize("m", [1, 3])
def test_beltrami_with_tiny_beta_is_the_heat_flow(sphere_band, m):
    """beta -> 0: the velocity tends to the (projected) Laplace-Beltrami velocity, channel by channel."""
    rng = np.random.default_rng(10 + m)
    x = sphere_band.closest
    u = np.stack([x[:, 2], x[:, 0] * x[:, 1], x[:, 0] ** 2 - x[:, 1]], axis=1)[:, :m]
    u = sphere_band.extend(u + 0.01 * rng.standard_normal(u.shape))
    iso = _velocity(sphere_band, cf.Isotropic(), u)
    for beta, tol in ((1e-2, 2e-3), (1e-4, 2e-7)):
        bel = _velocity(sphere_band, cf.Beltrami(beta), u)
        assert np.max(np.abs(bel - iso)) <= tol * np.max(np.abs(iso))
    # And the time evolution: Beltrami(1e-4) and heat agree to discretization error at t = 0.5.
    res_b = cf.regularize(sphere_band, u[:, :1], cf.Beltrami(1e-4), 0.5, record_energy=False)
    res_h = cf.regularize(sphere_band, u[:, :1], cf.Heat(), 0.5, record_energy=False)
    points = sphere_points(500)
    diff = sphere_band.sample(res_b.u, points) - sphere_band.sample(res_h.u, points)
    assert np.max(np.abs(diff)) < 1e-2 * np.max(np.abs(sphere_band.sample(res_h.u, points)))


@pytest.mark.parametrize("flow", [cf.Beltrami(2.0), cf.TotalVariation(0.05), cf.PHarmonic(1.5, 0.05), cf.Heat()],
                         ids=["beltrami", "tv", "p=1.5", "heat"])
def test_energies_decrease_monotonically(sphere_band, flow):
    rng = np.random.default_rng(5)
    u0 = sphere_band.extend((sphere_band.closest[:, 2] > 0.2) + 0.2 * rng.standard_normal(len(sphere_band)))
    res = cf.regularize(sphere_band, u0, flow, 0.01, dt=0.01 / 12)
    assert res.steps == 12
    assert np.all(np.diff(res.energies) < 0), res.energies
    assert res.energies[-1] < 0.9 * res.energies[0]


def test_tolerance_steps_decrease_the_beltrami_energy(sphere_band):
    rng = np.random.default_rng(5)
    u0 = sphere_band.extend((sphere_band.closest[:, 2] > 0.2) + 0.2 * rng.standard_normal(len(sphere_band)))
    res = cf.regularize(sphere_band, u0, cf.Beltrami(2.0), 0.01, tolerance=1e-3)
    assert res.times[-1] == 0.01 and res.steps == len(res.errors) >= 2
    assert np.all(np.diff(res.energies) < 0), res.energies
    assert res.energies[-1] < 0.9 * res.energies[0]


def test_an_unreachable_tolerance_names_the_flow_step_time_and_estimate(sphere_band):
    u0 = sphere_band.extend(np.random.default_rng(0).standard_normal(len(sphere_band)))
    with pytest.raises(cf.flows.ToleranceError, match=r"heat flow cannot reach tolerance=1e-15: at step 1 "
                                                      r"\(t=0 of 0.01\) the estimated error [0-9.e-]+ of a step"):
        cf.regularize(sphere_band, u0, cf.Heat(), 0.01, tolerance=1e-15, record_energy=False)
    for bad in (dict(scheme="euler"), dict(dt=1e-3)):
        with pytest.raises(ValueError, match="tolerance chooses the steps of scheme='rkl2'"):
            cf.regularize(sphere_band, u0, cf.Heat(), 0.01, tolerance=1e-3, **bad)


CAP_LEVEL = 0.3


def _cap_experiment(bm, flow, u0, clean_points, points, target_noise, t_max):
    """Run until the noise in flat regions falls to ``target_noise``; return the edge contrast then.

    Noise: RMS of u - clean over surface points farther than 0.25 (in z) from the edge.
    Edge contrast: mean of u just above the edge (z - 0.3 in [0.05, 0.15]) minus just below.
    """
    flat = np.abs(points[:, 2] - CAP_LEVEL) > 0.25
    above = (points[:, 2] > CAP_LEVEL + 0.05) & (points[:, 2] < CAP_LEVEL + 0.15)
    below = (points[:, 2] < CAP_LEVEL - 0.05) & (points[:, 2] > CAP_LEVEL - 0.15)
    state = {}

    def measure(step, t, u):
        v = bm.sample(u, points)[:, 0]
        state["noise"] = np.sqrt(np.mean((v - clean_points)[flat] ** 2))
        state["contrast"] = v[above].mean() - v[below].mean()
        return state["noise"] <= target_noise

    res = cf.regularize(bm, u0, flow, t_max, dt=t_max / 100, callback=measure, record_energy=False)
    assert res.stop_reason == "callback", f"{flow} did not reach the noise target by t={t_max}"
    return state["contrast"]


def test_tv_and_large_beta_beltrami_keep_a_noisy_cap_sharper_than_heat(sphere_band):
    bm = sphere_band
    points = sphere_points(4000)
    cap = lambda x: (x[:, 2] > CAP_LEVEL).astype(float)
    rng = np.random.default_rng(0)
    u0 = bm.extend(bm.extend_function(cap) + 0.3 * rng.standard_normal(len(bm)))
    clean = cap(points)
    noise0 = np.sqrt(np.mean((bm.sample(u0, points) - clean)[np.abs(points[:, 2] - CAP_LEVEL) > 0.25] ** 2))
    target = 0.45 * noise0
    heat = _cap_experiment(bm, cf.Heat(), u0, clean, points, target, 0.05)
    tv = _cap_experiment(bm, cf.TotalVariation(0.02), u0, clean, points, target, 0.1)
    beltrami = _cap_experiment(bm, cf.Beltrami(6.0), u0, clean, points, target, 1.0)
    assert tv > heat + 0.05, (heat, tv)
    assert beltrami > heat + 0.05, (heat, beltrami)


def test_three_channel_beltrami_keeps_common_edges_aligned(sphere_band):
    """Three channels share one edge with very different jumps (1, 0.25, -0.5) and equal noise.

    Measure: edge contrast of each channel (mean just above the edge minus just
    below, over its clean jump). Coupled Beltrami (beta = 2, so beta |grad u| >> 1 at
    the edge) keeps the weak channel's edge where the strong one is; the same flow
    run channel by channel lets the weak edge wash out, at no better noise level.
    """
    bm = sphere_band
    points = sphere_points(4000)
    rng = np.random.default_rng(2)
    jumps = np.array([1.0, 0.25, -0.5])
    edge = lambda x: (x[:, 2] > CAP_LEVEL).astype(float)[:, None] * jumps
    u0 = bm.extend(edge(bm.closest) + 0.15 * rng.standard_normal((len(bm), 3)))
    above = (points[:, 2] > CAP_LEVEL + 0.05) & (points[:, 2] < CAP_LEVEL + 0.15)
    below = (points[:, 2] < CAP_LEVEL - 0.05) & (points[:, 2] > CAP_LEVEL - 0.15)
    flat = np.abs(points[:, 2] - CAP_LEVEL) > 0.25

    def contrast_and_noise(u):
        v = bm.sample(u, points)
        noise = np.sqrt(np.mean((v - edge(points))[flat] ** 2, axis=0))
        return (v[above].mean(0) - v[below].mean(0)) / jumps, noise

    t = 0.1
    coupled = cf.regularize(bm, u0, cf.Beltrami(2.0), t, dt=t / 30, record_energy=False).u
    separate = np.concatenate([cf.regularize(bm, u0[:, j], cf.Beltrami(2.0), t, dt=t / 30,
                                             record_energy=False).u for j in range(3)], axis=1)
    c_coupled, n_coupled = contrast_and_noise(coupled)
    c_separate, n_separate = contrast_and_noise(separate)
    _, n_initial = contrast_and_noise(u0)
    assert np.all(n_coupled < 0.3 * n_initial)  # both really denoise
    assert n_coupled[1] <= 1.2 * n_separate[1]
    assert c_coupled[1] > 0.75, c_coupled  # the weak edge survives, aligned with the strong one
    assert c_coupled[1] > c_separate[1] + 0.3, (c_coupled, c_separate)
    assert np.ptp(c_coupled) < 0.2, c_coupled  # all channels keep a similar share of their jump


def _cut_sphere_band():
    """The sphere band with two sheets (tags flip across the plane x = 0.3) and two regions (labels
    split at z = -0.2): faces are cut along both, gradients go one-sided, the extension takes
    least-squares rows there."""
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)
    x = bm.band.points
    tags = np.where(x[:, :1] > 0.3, -1.0, 1.0) * bm.normals[:, :, 0]
    labels = (x[:, 2] > -0.2).astype(np.int32)
    return cf.BandedManifold(bm.band, bm.closest, bm.normals, tags=tags, labels=labels, name="cut sphere")


DOMAINS = {
    "sphere": lambda: cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3),
    "cut sphere": _cut_sphere_band,
    "circle (codim 2)": lambda: cf.BandedManifold.from_implicit(cf.ImplicitManifold.circle(), 0.1, [-1] * 3,
                                                                [1] * 3),
    "circle in the plane": lambda: cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(ndim=2), 0.05,
                                                                   [-1] * 2, [1] * 2),
}
FLOWS = [  # (flow, channels, reference kind, group)
    (cf.Beltrami(2.0), 1, "beltrami", 1), (cf.Beltrami(2.0), 3, "beltrami", 3),
    (cf.Beltrami(2.0, form="gram-schmidt"), 3, "beltrami", 3), (cf.Beltrami(3.0, group=1), 4, "beltrami", 1),
    (cf.Beltrami(1.5, group=2), 4, "beltrami", 2), (cf.JointBeltrami(2.0), 5, "joint", 5),
    (cf.PHarmonic(1.3, 0.05, stencil="projected"), 2, "pharmonic", 1), (cf.JointPHarmonic(1.3, 0.05), 3, "pharmonic", 3),
    (cf.Isotropic(), 2, "pharmonic", 1),
]


@pytest.fixture(scope="module")
def domains():
    return {name: make() for name, make in DOMAINS.items()}


@pytest.mark.parametrize("domain", list(DOMAINS))
@pytest.mark.parametrize("flow,m,kind,group", FLOWS, ids=[f"{f}-m{m}" for f, m, _, _ in FLOWS])
def test_fused_velocity_equals_the_numpy_statement_of_the_scheme(domains, domain, flow, m, kind, group):
    """The fused kernels (the three-axis fast path on the spheres, the general one on the circles
    and for the Gram-Schmidt form) against tests/flow_reference.py, to rounding."""
    from flow_reference import velocity

    bm = domains[domain]
    u = np.random.default_rng(m).standard_normal((len(bm), m)) * np.array([1.0, 0.3, 2.0, 0.7, 1.1])[:m]
    got = _velocity(bm, flow, u)
    expected = velocity(bm, u, kind, group, getattr(flow, "beta", 0.0), getattr(flow, "p", 2.0),
                        0.0 if getattr(flow, "p", 2.0) == 2.0 else getattr(flow, "epsilon", 0.0))
    assert np.max(np.abs(got - expected)) <= 1e-11 * np.max(np.abs(expected))


def test_three_axis_fast_path_equals_the_general_kernel_and_ignores_the_block_size(domains):
    from cortexflow.flows.contacts import band_links, contact_links
    from cortexflow.kernels import fused, fused3

    bm = domains["cut sphere"]
    h = bm.band.grid.spacing
    rng = np.random.default_rng(4)
    for kind, group, m, p in ((fused.BELTRAMI, 1, 3, 2.0), (fused.BELTRAMI, 3, 3, 2.0), (fused.BELTRAMI, 2, 4, 2.0),
                              (fused.BELTRAMI_JOINT, 20, 20, 2.0), (fused.PHARMONIC, 1, 2, 1.5),
                              (fused.PHARMONIC, 20, 20, 1.0)):
        u = rng.standard_normal((len(bm), m))
        w = bm.extend(u)
        results = []
        shape = fused.scratch_shape(len(bm), m, 3, 3, 2)
        # the default blocks, and blocks of a few dozen nodes: (nearly) every face between two blocks
        for kernels, floats in ((fused, shape[1]), (fused3, shape[1]), (fused3, 60 * 9 * m + 8 * max(m, 16))):
            out = np.empty_like(u)
            kernels.velocity(u, w, bm.band.neighbors, band_links(bm), contact_links(bm), bm.normals, 1 / h, 0.5 / h,
                             kind, group, 2.0, p, 0.05, 600.0, np.empty((2, floats)), out)
            density = np.empty(len(bm))
            kernels.energy_density(w, bm.band.neighbors, band_links(bm), bm.normals, 0.5 / h, kind, group, 2.0, p,
                                   0.05, density)
            results.append((out, density))
        (v_general, e_general), (v_fast, e_fast), (v_small, _) = results
        assert np.max(np.abs(v_fast - v_general)) <= 1e-12 * np.max(np.abs(v_general)), (kind, group)
        assert np.max(np.abs(e_fast - e_general)) <= 1e-12 * np.max(np.abs(e_general)), (kind, group)
        assert np.array_equal(v_small, v_fast), (kind, group)


def test_one_channel_passes_equal_that_channel_among_frames_in_the_block_pass(domains):
    """fused3 runs one channel in three band-wide passes and frames (groups of one) in blocks: a channel's
    Beltrami velocity is the same to the bit either way (a frame's result does not depend on its batch),
    at cut faces (tags, labels) and on a graph domain (two stencil axes, periodic); the p-harmonic one to
    rounding (its frames' powers are vectorised over the batch)."""
    import numba

    from cortexflow.flows.contacts import band_links, contact_links
    from cortexflow.kernels import fused, fused3

    graph = cf.GraphDomain(cf.Grid([0, 0], 1.0 / 24, [24, 24]),
                           lambda x: 0.1 * np.sin(2 * np.pi * x[:, 0]) * np.cos(2 * np.pi * x[:, 1]))
    rng = np.random.default_rng(11)
    for dom in (domains["cut sphere"], graph):
        spacing = np.asarray(dom.spacing, dtype=float)
        u = rng.standard_normal((len(dom), 3)) * np.array([1.0, 0.3, 5.0])
        w = dom.extend(u)
        for kind, beta, p in ((fused.BELTRAMI, 2.0, 2.0), (fused.BELTRAMI_JOINT, 0.5, 2.0), (fused.PHARMONIC, 0.0, 1.5),
                              (fused.PHARMONIC, 0.0, 2.0)):
            args = (dom.neighbors, band_links(dom), contact_links(dom), dom.normals, 1.0 / spacing, 0.5 / spacing,
                    kind, 1, beta, p, 0.05, 60.0)
            frames = np.empty_like(u)
            shape = fused3.scratch_shape(len(dom), 3, 3, len(spacing), numba.get_num_threads())
            fused3.velocity(u, w, *args, np.empty(shape), frames)
            for j in range(3):
                alone = np.empty((len(dom), 1))
                fused3.velocity(u[:, j:j + 1].copy(), w[:, j:j + 1].copy(), *args,
                                np.empty(fused3.scratch_shape(len(dom), 1, 3, len(spacing), 1)), alone)
                if kind == fused.PHARMONIC:
                    assert np.max(np.abs(alone[:, 0] - frames[:, j])) <= 1e-13 * np.max(np.abs(frames[:, j]))
                else:
                    assert np.array_equal(alone[:, 0], frames[:, j]), (dom.name, kind, p, j)
    with pytest.raises(ValueError, match="scratch of shape"):
        fused3.velocity(u[:, :1].copy(), w[:, :1].copy(), *args, np.empty(fused.scratch_shape(len(dom), 1, 3, 2, 2)),
                        np.empty((len(dom), 1)))


@pytest.mark.parametrize("beta", [1e-2, 1.0, 1e2, 1e6])
def test_three_axis_channel_groups_equal_the_general_tangent_space_kernel_for_any_beta(domains, beta):
    """fused3's Beltrami fluxes of channel groups, vectorised over chunks of faces (groups of a few
    channels) or over the channels (groups of one, of LANES and more), against the general kernel's
    Householder tangent-space form, to rounding, from near-heat to near-TV beta."""
    from cortexflow.flows.contacts import band_links, contact_links
    from cortexflow.kernels import fused, fused3

    bm = domains["cut sphere"]
    h = bm.band.grid.spacing
    rng = np.random.default_rng(5)
    for kind, group, m in ((fused.BELTRAMI, 2, 2), (fused.BELTRAMI, 3, 3), (fused.BELTRAMI_JOINT, 3, 3),
                           (fused.BELTRAMI, 3, 6), (fused.BELTRAMI, 1, 3), (fused.BELTRAMI_JOINT, fused.LANES,
                                                                           fused.LANES)):
        u = rng.standard_normal((len(bm), m)) * rng.uniform(0.1, 10.0, m)
        w = bm.extend(u)
        shape = fused.scratch_shape(len(bm), m, 3, 3, 2)
        results = []
        for kernels in (fused, fused3):
            out = np.empty_like(u)
            kernels.velocity(u, w, bm.band.neighbors, band_links(bm), contact_links(bm), bm.normals, 1 / h, 0.5 / h,
                             kind, group, beta, 2.0, 0.0, 600.0, np.empty(shape), out)
            results.append(out)
        general, fast = results
        assert np.max(np.abs(fast - general)) <= 1e-12 * np.max(np.abs(general)), (kind, group, m)


def test_frames_batched_equal_frames_one_at_a_time(domains):
    """Beltrami(beta, group=1) on B channels: every frame its own metric, as if run alone."""
    bm = domains["cut sphere"]
    rng = np.random.default_rng(8)
    u0 = bm.extend((bm.closest[:, 2:3] > 0.1) + 0.2 * rng.standard_normal((len(bm), 6)))
    batched = cf.regularize(bm, u0, cf.Beltrami(4.0, group=1), 0.01, record_energy=True)
    for j in range(6):
        single = cf.regularize(bm, u0[:, j], cf.Beltrami(4.0), 0.01, record_energy=True)
        assert np.array_equal(single.u[:, 0], batched.u[:, j])
    with pytest.raises(ValueError, match="groups of 4"):
        cf.regularize(bm, u0, cf.Beltrami(4.0, group=4), 0.01)


def test_default_steps_damp_grid_scale_noise_like_the_exact_flow(sphere_band):
    """Heat for a short time on white noise. A reference run with 100 steps damps the stiff
    (grid-scale) modes as the exact flow does; one RKL2 super-step damps them only by ~0.6,
    the default (at least 10 steps) is close to the reference."""
    bm = sphere_band
    rng = np.random.default_rng(3)
    noise = bm.extend(rng.standard_normal(len(bm)))
    points = sphere_points(2000)
    at = lambda r: bm.sample(r.u, points)
    kw = dict(record_energy=False)
    reference = at(cf.regularize(bm, noise, cf.Heat(), 0.01, min_steps=100, **kw))
    default = cf.regularize(bm, noise, cf.Heat(), 0.01, **kw)
    single = at(cf.regularize(bm, noise, cf.Heat(), 0.01, min_steps=1, **kw))
    assert default.steps >= 10
    size = np.sqrt(np.mean(reference ** 2))
    err_default = np.sqrt(np.mean((at(default) - reference) ** 2)) / size
    err_single = np.sqrt(np.mean((single - reference) ** 2)) / size
    assert err_default < 0.05, err_default
    assert err_single > 4 * err_default, (err_single, err_default)


def test_labels_never_mix_regions_and_cut_like_tags():
    """A region label on the sphere (z > 0.2): data constant on each region stay constant under heat and
    Beltrami (no value crosses), and the same cut made by tags gives the same bits, except at the cut: a
    label is a region's border (closed face, Neumann), differing tags a contact of two sheets (the axis
    drops out of the divergence, kernels.sheets.drop_contact_axes)."""
    from cortexflow.flows.contacts import band_links, contact_links

    base = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)
    region = base.closest[:, 2] > 0.2
    by_labels = cf.BandedManifold(base.band, base.closest, base.normals, labels=region.astype(np.int32))
    by_tags = cf.BandedManifold(base.band, base.closest, base.normals,
                                tags=np.where(region, 1.0, -1.0)[:, None], tag_min_dot=0.0)
    u0 = np.stack([np.where(region, 1.0, 0.0), np.where(region, -2.0, 5.0)], axis=1)
    for flow in (cf.Heat(), cf.Beltrami(2.0), cf.JointBeltrami(2.0)):
        res = cf.regularize(by_labels, u0, flow, 0.05, record_energy=False)
        assert np.max(np.abs(res.u - u0)) < 1e-10, flow
        v_labels = _velocity(by_labels, flow, u0 + 0.1 * base.closest[:, :2])
        v_tags = _velocity(by_tags, flow, u0 + 0.1 * base.closest[:, :2])
        same = contact_links(by_tags) == band_links(by_tags)
        assert np.array_equal(contact_links(by_labels), band_links(by_labels)) and not same.all()
        assert np.array_equal(v_labels[same], v_tags[same]) and not np.allclose(v_labels, v_tags), flow
    # without the label the regions mix
    assert np.max(np.abs(cf.regularize(base, u0, cf.Heat(), 0.05, record_energy=False).u - u0)) > 0.1


def test_tangent_plane_forms_at_contacts_agree_with_the_grid_forms_on_a_sphere():
    """flows.contacts.ContactClosure replaces, between two banks of a fold, the grid's divergence by
    its tangent-plane form (heat, the compact stencil's rows, every face-flux kind with its node
    metric). Where both apply (nodes near a plain sphere) they agree, and closer as h halves: the
    fluxes' and metrics' formulas are the kernels'. The penalty coefficients are compared through
    a perturbation of u at fixed w (the term penalty coef (u - w))."""
    from cortexflow.flows.contacts import ContactClosure, contact_links
    from cortexflow.kernels import fused

    rng = np.random.default_rng(12)
    flows = [(cf.Beltrami(2.0), 1), (cf.Beltrami(2.0), 3), (cf.Beltrami(1.0, group=1), 4),
             (cf.JointBeltrami(1.5), 3), (cf.PHarmonic(1.5, 0.3, stencil="projected"), 2),
             (cf.JointPHarmonic(1.3, 0.3), 3)]
    gaps = {}
    for h in (0.1, 0.05):
        bm = cf.BandedManifold.from_implicit(SPHERE, h, [-1] * 3, [1] * 3)
        x = bm.closest
        closure = ContactClosure(bm, np.flatnonzero(np.linalg.norm(bm.points - x, axis=1) < 0.1 * h), diagonals=True)
        nodes = closure.nodes
        data = np.stack([x[:, 0] * x[:, 1] + x[:, 2], np.sin(2 * x[:, 0]), x[:, 2] ** 2 - x[:, 1], np.cos(x[:, 1])], 1)
        for flow, m in flows:
            u = bm.extend(data[:, :m])
            w = bm.extend(u)
            du = 1e-3 * rng.standard_normal(u.shape)
            op = ClosestPointOperator(bm, flow, m)
            kind, group, beta, p, eps = flow._flux(m)
            grid, grid_du = (flow.penalized_velocity(bm, v, w, op.work, op.penalty, np.empty_like(u)) for v in (u, u + du))
            tangent, tangent_du = (closure.flux_velocity(v, w, kind, group, beta, p, eps, op.penalty, g.copy())
                                   for v, g in ((u, grid), (u + du, grid_du)))
            scale = np.abs(grid[nodes]).max()
            coef_grid, coef_tangent = ((a - b)[nodes] / (-op.penalty * du[nodes]) for a, b in
                                       ((grid_du, grid), (tangent_du, tangent)))
            gaps.setdefault(repr(flow) + f" m={m}", []).append(
                (np.abs(tangent - grid)[nodes].max() / scale, np.abs(coef_tangent - coef_grid).max()))
        tv = cf.TotalVariation(0.3).for_domain(bm)
        u = bm.extend(data[:, :2])
        w = bm.extend(u)
        grid = tv.penalized_velocity(bm, u, w, ClosestPointOperator(bm, tv, 2).work, 0.0, np.empty_like(u))
        tangent = closure.frozen_rows(w, u, closure.face_coefficients(w, 1.0, 0.3), grid.copy())
        # the rows sample c +- r t_k with a plan of their own: the bits of all the points' plan
        assert np.array_equal(tangent, closure.compact_velocity(w, u, 1.0, 0.3, grid.copy()))
        gaps.setdefault("tv compact", []).append((np.abs(tangent - grid)[nodes].max() / np.abs(grid[nodes]).max(), 0.0))
        heat = np.empty_like(u)
        fused.heat_velocity(u, w, bm.neighbors, contact_links(bm), 1.0 / np.asarray(bm.spacing) ** 2, 0.0, heat)
        tangent = ContactClosure(bm, nodes).apply(u, w, 0.0, heat.copy())
        gaps.setdefault("heat", []).append((np.abs(tangent - heat)[nodes].max() / np.abs(heat[nodes]).max(), 0.0))
    for name, ((coarse, coef_coarse), (fine, coef_fine)) in gaps.items():
        # measured: 1.5-3.1% at h = 0.1, 0.55-0.93% at 0.05 (first order where nodes lie off the surface)
        assert fine < 0.012 and coarse > 1.5 * fine, (name, gaps[name])
        assert coef_fine < 0.01, (name, gaps[name])  # the penalty's coefficients, of order 1
