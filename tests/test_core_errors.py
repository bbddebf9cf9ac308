"""Bad parameters and inputs to the core get clear errors."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.core import StencilError


@pytest.fixture(scope="module")
def bm():
    return cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.2, [-1] * 3, [1] * 3)


@pytest.mark.parametrize("make, message", [
    (lambda: cf.Beltrami(0.0), "beta must be"),
    (lambda: cf.Beltrami(-1.0), "beta must be"),
    (lambda: cf.Beltrami(np.nan), "beta must be"),
    (lambda: cf.Beltrami(1.0, form="fast"), "form must be"),
    (lambda: cf.PHarmonic(0.5), r"p must be in \[1, 2\]"),
    (lambda: cf.PHarmonic(2.5), r"p must be in \[1, 2\]"),
    (lambda: cf.PHarmonic(1.5, epsilon=0.0), "epsilon must be > 0"),
    (lambda: cf.flow_from_name("perona-malik"), "unknown flow"),
    (lambda: cf.ImplicitManifold.sphere(radius=0), "radius must be > 0"),
    (lambda: cf.ImplicitManifold(lambda x: x, ndim=3, codim=3), "codim < ndim"),
])
def test_bad_parameters(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_wrong_data_shape(bm):
    with pytest.raises(ValueError, match=r"u0 must have shape"):
        cf.regularize(bm, np.zeros(len(bm) + 1), cf.Heat(), 0.1)


def test_nan_data(bm):
    u = np.zeros(len(bm))
    u[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        cf.regularize(bm, u, cf.Heat(), 0.1)


@pytest.mark.parametrize("time", [-1.0, np.inf])
def test_bad_time(bm, time):
    with pytest.raises(ValueError, match="time must be"):
        cf.regularize(bm, np.zeros(len(bm)), cf.Heat(), time)


def test_unstable_euler_step_is_refused(bm):
    with pytest.raises(ValueError, match="stability limit"):
        cf.regularize(bm, np.zeros(len(bm)), cf.Heat(), 0.1, scheme="euler", dt=0.05)


def test_unknown_scheme(bm):
    with pytest.raises(ValueError, match="scheme must be"):
        cf.regularize(bm, np.zeros(len(bm)), cf.Heat(), 0.1, scheme="implicit")


def test_band_too_thin_for_the_stencil():
    with pytest.raises(StencilError, match="half_width"):
        cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.2, [-1] * 3, [1] * 3, half_width=2.0)
    thin = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.2, [-1] * 3, [1] * 3, hops=1)
    with pytest.raises(StencilError, match="too thin"):
        cf.regularize(thin, np.zeros(len(thin)), cf.Beltrami(1.0), 0.1)


def test_flow_must_be_a_flow(bm):
    with pytest.raises(TypeError, match="flow must be a Flow"):
        cf.regularize(bm, np.zeros(len(bm)), "heat", 0.1)


def test_banded_manifold_validates_arrays(bm):
    with pytest.raises(ValueError, match="closest must be"):
        cf.BandedManifold(bm.band, bm.closest[:-1], bm.normals)
    bad = bm.normals.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="normals contains NaN"):
        cf.BandedManifold(bm.band, bm.closest, bad)


@pytest.mark.parametrize("manifold, hops", [(cf.ImplicitManifold.sphere(), 1), (cf.ImplicitManifold.sphere(), 2),
                                            (cf.ImplicitManifold.circle(), 1)], ids=["sphere", "sphere-2hop", "circle"])
def test_default_power_iteration_is_close_to_the_converged_spectral_radius(manifold, hops):
    """The stable step rests on 20 power iterations and a 0.85 safety factor: the estimate must
    be within 8% of the converged one (it approaches it from below)."""
    from cortexflow.flows.operator import POWER_ITERATIONS, ClosestPointOperator

    bm = cf.BandedManifold.from_implicit(manifold, 0.1, [-1] * 3, [1] * 3, hops=hops)
    flow = cf.Heat() if hops == 1 else cf.Isotropic()
    quick = ClosestPointOperator(bm, flow, 1).spectral_radius(iterations=POWER_ITERATIONS)
    converged = ClosestPointOperator(bm, flow, 1).spectral_radius(iterations=300)
    assert 0.92 * converged <= quick <= converged * (1 + 1e-9)


def test_points_with_no_node_of_their_own_sheet_are_refused(bm):
    """A stencil whose every node carries another sheet's tag has nothing to interpolate: a clear
    error (it used to be NaN, which surfaced later as an 'unstable' flow)."""
    normals = bm.normals[:, :, 0] / np.linalg.norm(bm.normals[:, :, 0], axis=1, keepdims=True)
    tagged = cf.BandedManifold(bm.band, bm.closest, bm.normals, tags=normals, name="tagged sphere")
    points = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    u = np.ones(len(tagged))
    np.testing.assert_allclose(tagged.sample(u, points, point_tags=points), 1.0)
    with pytest.raises(StencilError, match="tagged sphere: 2 sample points have no node of their own sheet"):
        tagged.sample(u, points, point_tags=-points)


def test_too_many_steps_are_refused_before_any_work(bm):
    """A time far beyond the step bound fails at once, counting the steps; the bound is a parameter."""
    import time

    u = bm.extend_function(lambda x: x[:, 2])
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"needs .* steps .* more than max_steps = 100000"):
        cf.regularize(bm, u, cf.Heat(), 1e300)
    assert time.perf_counter() - start < 5
    few = cf.regularize(bm, u, cf.Heat(), 0.05)
    with pytest.raises(ValueError, match=f"more than max_steps = {few.steps - 1}"):
        cf.regularize(bm, u, cf.Heat(), 0.05, max_steps=few.steps - 1)
    assert cf.regularize(bm, u, cf.Heat(), 0.05, max_steps=few.steps).steps == few.steps


@pytest.mark.parametrize("make", [lambda: cf.Beltrami(1e300), lambda: cf.Beltrami(1e160),
                                  lambda: cf.JointBeltrami(1e200)])
def test_parameters_out_of_floating_point_range_are_bad_input(make):
    with pytest.raises(ValueError, match="out of floating-point range"):
        make()
