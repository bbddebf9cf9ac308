"""exp(t A) for the linear flows by a Chebyshev polynomial: exact solutions, RKL2 agreement, linearity, errors."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.flows.exponential import ChebyshevExponential, chebyshev_coefficients
from cortexflow.flows import ClosestPointOperator
from data_synth.surfaces import sphere_points

SPHERE = cf.ImplicitManifold.sphere()
POINTS = sphere_points(3000)


def _band(h):
    return cf.BandedManifold.from_implicit(SPHERE, h, [-1] * 3, [1] * 3, hops=1)


@pytest.mark.parametrize("l, f, t", [(1, lambda x: x[:, 2], 0.5), (2, lambda x: x[:, 0] * x[:, 1], 0.2)],
                         ids=["degree 1", "degree 2"])
def test_spherical_harmonics_decay_exactly_at_second_order_in_space(l, f, t):
    errors = []
    for h in (0.1, 0.05):
        bm = _band(h)
        res = cf.regularize(bm, bm.extend_function(f), cf.Heat(), t, scheme="chebyshev", record_energy=False)
        assert res.steps == 1 and not res.limited
        exact = np.exp(-l * (l + 1) * t) * f(POINTS)
        errors.append(np.max(np.abs(bm.sample(res.u, POINTS)[:, 0] - exact)) / np.max(np.abs(exact)))
    assert np.log(errors[0] / errors[1]) / np.log(2) >= 1.8, errors
    assert errors[1] <= 8e-4, errors


def test_equals_rkl2_to_the_rkl2_time_error():
    """RKL2 with more and more steps converges (second order in time) to the Chebyshev result."""
    bm = _band(0.1)
    rng = np.random.default_rng(0)
    u0 = bm.extend(bm.extend_function(lambda x: x[:, 2] + x[:, 0] * x[:, 1]) + 0.1 * rng.standard_normal(len(bm)))
    t = 0.3
    cheb = cf.regularize(bm, u0, cf.Heat(), t, scheme="chebyshev", record_energy=False).u
    gaps = []
    for steps in (10, 20, 40):
        rkl2 = cf.regularize(bm, u0, cf.Heat(), t, min_steps=steps, limiter=False, record_energy=False).u
        gaps.append(np.max(np.abs(rkl2 - cheb)) / np.max(np.abs(cheb)))
    orders = np.log(np.array(gaps[:-1]) / gaps[1:]) / np.log(2)
    assert np.all(orders > 1.7), gaps
    assert gaps[-1] < 1e-4, gaps


def test_it_is_linear_and_channel_by_channel():
    bm = _band(0.1)
    rng = np.random.default_rng(1)
    u, v = bm.extend(rng.standard_normal((len(bm), 2))).T

    def run(x):
        return cf.regularize(bm, x, cf.Heat(), 0.05, scheme="chebyshev", record_energy=False).u

    both = run(np.stack([u, v], axis=1))
    combined = run(2.0 * u - 3.0 * v)[:, 0]
    scale = np.max(np.abs(both))
    assert np.max(np.abs(combined - (2.0 * both[:, 0] - 3.0 * both[:, 1]))) <= 1e-12 * scale
    assert np.max(np.abs(run(u)[:, 0] - both[:, 0])) <= 1e-13 * scale


def test_few_evaluations_for_long_times():
    """The degree grows like sqrt(t rho); RKL2's evaluations like t rho."""
    bm = _band(0.1)
    u0 = bm.extend_function(lambda x: x[:, 2])
    cheb = [cf.regularize(bm, u0, cf.Heat(), t, scheme="chebyshev", record_energy=False).stages for t in (0.5, 8.0)]
    rkl2 = cf.regularize(bm, u0, cf.Heat(), 8.0, record_energy=False)
    assert cheb[1] < 4.4 * cheb[0]  # 16 times the time, about 4 times the degree
    assert cheb[1] < 0.5 * rkl2.steps * rkl2.stages, (cheb, rkl2.steps, rkl2.stages)


def test_coefficients_sum_to_one_within_the_tolerance():
    for a in (0.5, 30.0, 2000.0):
        c = chebyshev_coefficients(a, 1e-10)
        assert abs(c.sum() - 1.0) < 1e-10  # exp(0) at x = 1, where every T_k is 1
        assert len(c) < 3 * np.sqrt(2 * a * np.log(1e10)) + 10


def test_refusals_and_an_interval_that_misses_the_spectrum():
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)  # wide enough for every flow
    u0 = bm.extend_function(lambda x: x[:, 2])
    for kwargs, flow in (({}, cf.Beltrami(1.0)), ({}, cf.TotalVariation()), ({"limiter": True}, cf.Heat())):
        with pytest.raises(ValueError, match="scheme='chebyshev' is exp\\(t A\\) for a linear flow"):
            cf.regularize(bm, u0, flow, 0.1, scheme="chebyshev", **kwargs)
    op = ClosestPointOperator(bm, cf.Heat(), 1)
    noise = bm.extend(np.random.default_rng(2).standard_normal((len(bm), 1)))
    exact = ChebyshevExponential(op, op.spectral_radius())
    expected = np.empty_like(noise)
    exact(noise, 1.0, expected, 1)
    assert exact.widenings == 0
    # half the spectral radius: the step measures the eigenvalues beyond it, widens and is taken again
    too_small = ChebyshevExponential(op, 0.5 * op.spectral_radius())
    out = np.empty_like(noise)
    spent = too_small(noise, 1.0, out, 1)
    assert too_small.widenings >= 1 and too_small.rho >= exact.rho / 1.1
    assert spent == too_small.evaluations > too_small.degree(1.0)
    assert np.max(np.abs(out - expected)) < 1e-8 * np.max(np.abs(noise))
    no_retry = ChebyshevExponential(op, 0.5 * op.spectral_radius(), max_widenings=0)
    with pytest.raises(FloatingPointError, match="eigenvalues outside .* after 0 widenings"):
        no_retry(noise, 1.0, np.empty_like(noise), 1)


class _DiagonalOperator:
    """A known spectrum: out = diag(eigenvalues) u (what ChebyshevExponential asks of an operator)."""

    def __init__(self, eigenvalues):
        self.eigenvalues = np.asarray(eigenvalues, dtype=float)[:, None]
        self.flow = cf.Heat()
        self.work = type("Work", (), {"extended": np.empty((len(self.eigenvalues), 1))})()

    def __call__(self, u, out):
        np.multiply(self.eigenvalues, u, out=out)
        return out


def test_an_eigenvalue_beyond_the_estimate_is_found_and_a_growing_mode_is_refused():
    """exp(t A) of a diagonal A against its closed form: an eigenvalue at twice the estimate (as a short
    power iteration can leave) widens the interval to it; a positive one (a growing mode) raises."""
    spectrum = np.concatenate([-np.linspace(0.0, 10.0, 200), [-20.0]])
    u = np.random.default_rng(0).standard_normal((len(spectrum), 1))
    t = 20.0
    op = _DiagonalOperator(spectrum)
    cheb = ChebyshevExponential(op, 10.0)
    out = np.empty_like(u)
    cheb(u, t, out, 1)
    assert cheb.widenings >= 1 and 20.0 <= cheb.rho <= 1.1 * 1.25 * 20.0
    np.testing.assert_allclose(out, np.exp(t * spectrum)[:, None] * u, rtol=0, atol=1e-9 * np.abs(u).max())
    growing = ChebyshevExponential(_DiagonalOperator(np.append(spectrum[:-1], 0.5)), 10.0)
    with pytest.raises(FloatingPointError, match="positive real part \\(about 0.5\\).*finer spacing"):
        growing(u, t, np.empty_like(u), 1)
