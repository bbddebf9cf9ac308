"""Accuracy against exact solutions, with observed convergence orders over two resolutions or more."""
import numpy as np

import cortexflow as cf
from data_synth.surfaces import sphere_points


def _relative_error(manifold, h, box, initial, exact, t, points, flow=None, hops=1, **options):
    bm = cf.BandedManifold.from_implicit(manifold, h, box[0], box[1], hops=hops)
    result = cf.regularize(bm, bm.extend_function(initial), flow or cf.Heat(), t, record_energy=False, **options)
    got = bm.sample(result.u, points)[:, 0]
    want = exact(points)
    return np.max(np.abs(got - want)) / np.max(np.abs(want))


def _order(errors, spacings):
    return np.log(errors[0] / errors[-1]) / np.log(spacings[0] / spacings[-1])


SPHERE = cf.ImplicitManifold.sphere()
SPHERE_POINTS = sphere_points(3000)
BOX3 = ([-1] * 3, [1] * 3)


def test_sphere_heat_degree_one_harmonic():
    """u0 = z on the unit sphere, t = 0.5: exact exp(-2t) z. <= 8e-4 at h = 0.05, order >= 1.8."""
    hs = [0.1, 0.05]
    errors = [_relative_error(SPHERE, h, BOX3, lambda x: x[:, 2], lambda p: np.exp(-1.0) * p[:, 2], 0.5,
                              SPHERE_POINTS) for h in hs]
    assert errors[-1] <= 8e-4, errors
    assert _order(errors, hs) >= 1.8, errors


def test_sphere_projected_isotropic_flow_converges():
    """The paper's projected form (eq. 12/14 with p = 2) converges at second order too."""
    hs = [0.2, 0.1]
    errors = [_relative_error(SPHERE, h, BOX3, lambda x: x[:, 2], lambda p: np.exp(-1.0) * p[:, 2], 0.5,
                              SPHERE_POINTS, flow=cf.Isotropic(), hops=2) for h in hs]
    assert errors[-1] < 1e-2
    assert _order(errors, hs) >= 1.8, errors


def test_sphere_degree_two_harmonic_decays_as_exp_minus_6t():
    """Faster-decaying content needs shorter steps than the default for its time error (about
    0.075 lambda^3 dt^2 t, docs/math.md) to stay below the spatial error: 40 steps here."""
    f = lambda x: x[:, 0] * x[:, 1]
    hs = [0.1, 0.05]
    errors = [_relative_error(SPHERE, h, BOX3, f, lambda p: np.exp(-6 * 0.2) * f(p), 0.2, SPHERE_POINTS,
                              min_steps=40) for h in hs]
    assert errors[-1] < 1e-3, errors
    assert _order(errors, hs) >= 1.8, errors


def test_tolerance_bounds_the_time_error_and_scales_with_it():
    """Degree-2 harmonic (exp(-6t)), t = 0.2, h = 0.1: with a tolerance the error against a
    fine-step run on the same band (the time error alone) is within a factor 2 (and 1/4) of the tolerance
    and falls with it; the estimates of the accepted steps add up to at most the tolerance, and
    the last step ends on t exactly."""
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, *BOX3, hops=1)
    u0 = bm.extend_function(lambda x: x[:, 0] * x[:, 1])

    def run(**kw):
        return cf.regularize(bm, u0, cf.Heat(), 0.2, record_energy=False, **kw)

    reference = bm.sample(run(dt=0.2 / 400).u, SPHERE_POINTS)[:, 0]
    errors = []
    for tolerance in (1e-3, 1e-4):
        res = run(tolerance=tolerance)
        errors.append(np.max(np.abs(bm.sample(res.u, SPHERE_POINTS)[:, 0] - reference)) / np.max(np.abs(reference)))
        assert tolerance / 4 < errors[-1] < 2 * tolerance, (tolerance, errors)
        assert res.times[-1] == 0.2 and np.all(np.diff(res.times) > 0)
        assert res.errors.sum() <= tolerance and res.tolerance == tolerance
        assert res.evaluations >= 3 * res.steps * 2  # a step and two half steps of >= 2 stages each
    assert 3 < errors[0] / errors[1] < 30, errors


def test_circle_in_r3_codimension_two():
    """{|x| = 1} ∩ {z = 0}, u0 = cos(theta), t = 0.5: exact exp(-t). <= 6e-4 at h = 0.05, order >= 1.8."""
    theta = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    points = np.c_[np.cos(theta), np.sin(theta), 0 * theta]
    hs = [0.1, 0.05]
    errors = [_relative_error(cf.ImplicitManifold.circle(), h, ([-1, -1, 0], [1, 1, 0]), lambda x: x[:, 0],
                              lambda p: np.exp(-0.5) * p[:, 0], 0.5, points) for h in hs]
    assert errors[-1] <= 6e-4, errors
    assert _order(errors, hs) >= 1.8, errors


def test_circle_in_the_plane():
    theta = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    points = np.c_[np.cos(theta), np.sin(theta)]
    circle = cf.ImplicitManifold.sphere(ndim=2)
    hs = [0.1, 0.05, 0.025]
    f = lambda x: np.cos(2 * np.arctan2(x[:, 1], x[:, 0]))
    errors = [_relative_error(circle, h, ([-1, -1], [1, 1]), f, lambda p: np.exp(-4 * 0.2) * f(p), 0.2, points)
              for h in hs]
    assert errors[-1] < 5e-4, errors
    assert _order(errors, hs) >= 1.8, errors


def test_clifford_torus_in_r4():
    """{x^2+y^2 = 1/2} ∩ {z^2+w^2 = 1/2}, u0 = cos(t1) cos(t2): exact exp(-4t); order >= 1.8."""
    rng = np.random.default_rng(1)
    angles = rng.uniform(0, 2 * np.pi, (1500, 2))
    r = np.sqrt(0.5)
    points = np.c_[r * np.cos(angles[:, 0]), r * np.sin(angles[:, 0]), r * np.cos(angles[:, 1]),
                   r * np.sin(angles[:, 1])]
    f = lambda x: np.cos(np.arctan2(x[:, 1], x[:, 0])) * np.cos(np.arctan2(x[:, 3], x[:, 2]))
    hs = [0.2, 0.1]
    errors = [_relative_error(cf.ImplicitManifold.clifford_torus(), h, ([-1] * 4, [1] * 4), f,
                              lambda p: np.exp(-4 * 0.1) * f(p), 0.1, points) for h in hs]
    assert errors[-1] < 1e-2, errors
    assert _order(errors, hs) >= 1.8, errors


def test_generic_newton_closest_points_match_the_exact_map():
    """An ellipsoid-free check of the Newton / Gauss-Newton projection: the circle given only by callables."""
    circle = cf.ImplicitManifold.from_functions(
        [lambda x: np.linalg.norm(x, axis=1) - 1.0, lambda x: x[:, 2]], ndim=3)
    rng = np.random.default_rng(4)
    theta = rng.uniform(0, 2 * np.pi, 500)
    radial, height = rng.uniform(-0.5, 0.5, (2, 500))  # within a band-like tube of the circle
    x = np.c_[(1 + radial) * np.cos(theta), (1 + radial) * np.sin(theta), height]
    exact = np.c_[np.cos(theta), np.sin(theta), np.zeros(500)]
    assert np.max(np.abs(circle.closest_point(x) - exact)) < 1e-8


def test_sampled_level_set_gives_the_same_flow():
    """A signed distance sampled on a grid (cubic spline interpolation) behaves like the analytic sphere."""
    h = 0.2
    grid = cf.Grid.covering([-2.0] * 3, [2.0] * 3, h)
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    samples = (np.linalg.norm(grid.coordinates(idx), axis=1) - 1.0).reshape(tuple(grid.shape))
    sampled = cf.ImplicitManifold.from_samples(grid, samples)
    args = (h, BOX3, lambda x: x[:, 2], lambda p: np.exp(-1.0) * p[:, 2], 0.5, SPHERE_POINTS)
    err_sampled = _relative_error(sampled, *args)
    err_exact = _relative_error(SPHERE, *args)
    assert err_sampled < 1.25 * err_exact, (err_sampled, err_exact)
