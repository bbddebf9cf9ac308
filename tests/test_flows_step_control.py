"""Step-size control of the semi-implicit scheme: variable-step BDF2 and the extrapolation's estimate."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.flows import ClosestPointOperator, PredictorControl, SemiImplicit
from cortexflow.flows.integrators import StepRecord
from data_synth.surfaces import sphere_points

SPHERE = cf.ImplicitManifold.sphere()
HEAT = cf.PHarmonic(2.0, stencil="compact")  # the heat flow on the compact stencil: a linear flow


@pytest.fixture(scope="module")
def sphere_band():
    return cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)


@pytest.fixture(scope="module")
def harmonic(sphere_band):
    """u0 = xy (degree 2) on the sphere band, 2,000 points and the semi-discrete solution at t = 0.2 there
    (exp(t A) u0 by the Chebyshev polynomial, to 1e-10)."""
    points = sphere_points(2000)
    u0 = sphere_band.extend_function(lambda x: x[:, 0] * x[:, 1])
    exact = cf.regularize(sphere_band, u0, HEAT, 0.2, scheme="chebyshev", chebyshev_tol=1e-10, record_energy=False)
    return u0, points, sphere_band.sample(exact.u, points)[:, 0]


class _Alternating(SemiImplicit):
    """Semi-implicit steps of 2/3 and 4/3 of the schedule's step in turn (pairs end where equal steps would)."""

    def step(self, op, u, dt, out):
        super().step(op, u, dt * (4.0 / 3.0 if self._count % 2 else 2.0 / 3.0), out)


def test_variable_step_bdf2_is_second_order(sphere_band, harmonic):
    """Steps alternating between 2/3 and 4/3 of dt (ratios 2 and 1/2): the variable-step BDF2 keeps its
    second order against the semi-discrete solution."""
    u0, points, exact = harmonic
    errors = []
    for steps in (8, 16, 32):
        res = cf.regularize(sphere_band, u0, HEAT, 0.2, scheme=_Alternating(tol=1e-10), dt=0.2 / steps,
                            limiter=False, record_energy=False)
        errors.append(np.max(np.abs(sphere_band.sample(res.u, points)[:, 0] - exact)) / np.max(np.abs(exact)))
    orders = np.log2(np.array(errors[:-1]) / errors[1:])
    assert np.all(orders > 1.8), (errors, orders)


def test_a_tolerance_chooses_the_semi_implicit_steps_and_bounds_their_error(sphere_band, harmonic):
    """Each accepted step's estimate is within the tolerance and every rejected one beyond it; the error
    at t against the semi-discrete solution (relative to max|u0|, as the estimates are relative to
    max|u|, which decays) is within the sum of the estimates and falls with the tolerance, by about
    tolerance^(2/3) (second order, per-step control)."""
    u0, points, exact = harmonic
    scale = np.max(np.abs(sphere_band.sample(u0, points)))
    errors = []
    for tolerance in (1e-3, 1e-4, 1e-5):
        res = cf.regularize(sphere_band, u0, HEAT, 0.2, scheme="semi-implicit", tolerance=tolerance, solver_tol=1e-8,
                            limiter=False, record_energy=False)
        assert res.times[-1] == 0.2 and res.tolerance == tolerance and res.steps == len(res.errors)
        assert np.all(res.errors <= tolerance) and np.all(res.rejected[:, 2] > tolerance)
        # the solves of every attempt: three for each of the first step's (one step and two half steps)
        first = np.sum(res.rejected[:, 0] == 0) + 1
        assert res.evaluations == len(res.diagnostics["iterations"]) == res.steps + len(res.rejected) + 2 * first
        errors.append(np.max(np.abs(sphere_band.sample(res.u, points)[:, 0] - exact)) / scale)
        assert errors[-1] <= np.sum(res.errors), (tolerance, errors[-1], np.sum(res.errors))
        # on smooth data the estimates predict the next step: it is seldom rejected once the run has started
        assert np.sum(res.rejected[:, 0] > 0) <= 2, res.rejected
        # a step grows by at most 2 over the last (the first accepted step was two half steps)
        steps = np.diff(res.times)
        assert steps[1] <= steps[0] * (1 + 1e-12) and np.all(steps[2:] <= 2 * steps[1:-1] * (1 + 1e-12))
    ratios = np.array(errors[:-1]) / errors[1:]
    assert np.all(ratios > 2.5), (errors, ratios)


def test_tv_with_a_tolerance_keeps_its_range_and_energy_and_comes_closer_to_the_flow(sphere_band):
    """TV on a noisy cap: with a tolerance the output stays in the input's range and the energy falls at
    every step, and the result is closer to a fine explicit run of the same flow than the default
    fixed steps are."""
    rng = np.random.default_rng(0)
    cap = sphere_band.extend_function(lambda x: (x[:, 2] > 0.3).astype(float))
    u0 = sphere_band.extend(cap + 0.2 * rng.standard_normal(len(sphere_band)))
    points = sphere_points(2000)
    flow = cf.TotalVariation(1e-2)
    reference = sphere_band.sample(cf.regularize(sphere_band, u0, flow, 0.02, scheme="rkl2", max_stages=4,
                                                 record_energy=False).u, points, bounded=True)[:, 0]
    errors = {}
    for tolerance in (None, 1e-3):
        res = cf.regularize(sphere_band, u0, flow, 0.02, tolerance=tolerance)
        assert res.scheme == "semi-implicit" and res.limited
        got = sphere_band.sample(res.u, points, bounded=True)[:, 0]
        assert u0.min() <= got.min() and got.max() <= u0.max()
        assert np.all(np.diff(res.energies) <= 0), res.energies
        errors[tolerance] = np.max(np.abs(got - reference))
    assert errors[1e-3] < 0.5 * errors[None], errors


def test_an_unreachable_semi_implicit_tolerance_names_the_flow_and_the_step(sphere_band):
    u0 = sphere_band.extend(np.random.default_rng(0).standard_normal(len(sphere_band)))
    with pytest.raises(cf.flows.ToleranceError, match=r"tv flow cannot reach tolerance=1e-15: at step \d+ "
                                                      r"\(t=[0-9.e-]+ of 0.01\) the estimated error"):
        cf.regularize(sphere_band, u0, cf.TotalVariation(1e-2), 0.01, tolerance=1e-15, record_energy=False)


def test_the_estimates_are_the_steps_local_errors(sphere_band):
    """From states of the semi-discrete solution (exp(t A) u0), the estimate of one step is its true local
    error within 30%: BDF2 after unequal steps, a channel on implicit Euler, and the first step (two half
    steps of implicit Euler against one)."""
    flow = HEAT.for_domain(sphere_band)
    u0 = sphere_band.extend_function(lambda x: x[:, 0] * x[:, 1])

    def exact(t):
        return cf.regularize(sphere_band, u0, flow, t, scheme="chebyshev", chebyshev_tol=1e-12,
                             record_energy=False).u

    op = ClosestPointOperator(sphere_band, flow, 1)
    integrator = SemiImplicit(tol=1e-10)
    integrator.bind(op)
    control = PredictorControl(integrator, 1.0, 1.0, 1.0, 0.0)

    def local_error(x, after, dt, estimate):
        true = np.max(np.abs(sphere_band.extend(x - exact(after + dt)))) / np.max(np.abs(exact(after)))
        return estimate / true

    start, out, none, ones = 0.01, np.empty_like(u0[:, None]), np.zeros(1, int), np.ones(1, int)
    for h2, h1, dt, euler in ((0.01, 0.02, 0.01, False), (0.02, 0.01, 0.02, False), (0.005, 0.01, 0.02, False),
                              (0.01, 0.01, 0.01, True), (0.02, 0.01, 0.02, True)):
        older, previous, current = exact(start), exact(start + h2), exact(start + h2 + h1)
        control.prepare(current)
        integrator.accept(older, StepRecord(op.plain_extension(older), none.astype(bool), none, ones, h2))
        control._older = integrator.last_step
        # a wait of one implicit Euler step puts the channel on implicit Euler
        integrator.accept(previous, StepRecord(op.plain_extension(previous), none.astype(bool), ones if euler else none,
                                               ones, h1))
        estimate, order, _ = control._try(op, current, dt, out)
        assert order == (1 if euler else 2)
        assert 0.7 < local_error(out, start + h2 + h1, dt, estimate) < 1.3, (h2, h1, dt, euler)
    for dt in (0.02, 0.01):
        control.prepare(exact(start))
        estimate, order, _ = control._try(op, exact(start), dt, out)
        assert order == 1 and 0.7 < local_error(out, start, dt, estimate) < 1.3, dt


def test_solves_are_counted_when_channels_switch_to_implicit_euler(sphere_band):
    """A sharp cap (BDF2 overshoots it: the channel retakes its steps by implicit Euler) beside a smooth
    channel, with a tolerance: every solve is counted, the retakes' included, and both keep their range."""
    u0 = np.column_stack([sphere_band.extend_function(lambda x: (x[:, 2] > 0.3).astype(float)),
                          sphere_band.extend_function(lambda x: x[:, 0])])
    res = cf.regularize(sphere_band, u0, cf.TotalVariation(1e-2), 0.005, tolerance=1e-2)
    assert len(res.diagnostics["euler_steps"]) > 2  # beyond the first step's halves
    assert res.evaluations == len(res.diagnostics["iterations"]) > res.steps + 2 + len(res.rejected)
    assert np.all(res.u.min(axis=0) >= u0.min(axis=0) - 1e-12) and np.all(res.u.max(axis=0) <= u0.max(axis=0) + 1e-12)
