"""Time integrators: how :func:`cortexflow.regularize` advances the state by one step.

An integrator chooses its step (:meth:`Integrator.schedule`) from the physical time,
an optional requested step and the explicit Euler stability limit of the operator,
then advances u by one step at a time (:meth:`Integrator.step`). The loop around it
(constraints, energies, stopping rules) is :func:`cortexflow.flows.stepping.regularize`'s.

- :class:`Euler`: explicit Euler, stable up to ``dt_euler``.
- :class:`RKL2`: the second-order Runge-Kutta-Legendre super-time-stepping scheme of
  Meyer, Balsara and Aslam (2014): s stages are stable up to ``dt_euler (s^2 + s - 2) / 4``,
  so a step of s evaluations goes about s / 4 times further than s Euler steps.
- :class:`SemiImplicit`: lagged-diffusivity implicit Euler, then BDF2, for the compact
  p-harmonic stencil (:mod:`.semi_implicit`); its step does not shrink with epsilon.
- :class:`Chebyshev`: exp(t A) of a linear flow by a Chebyshev polynomial
  (:mod:`.exponential`), one step for the whole time by default.
- :class:`StepControl`: steps chosen one by one by an error estimate for a requested
  tolerance (``regularize(tolerance=...)``) instead of a fixed stage count or step:
  :class:`StepDoubling` for RKL2, :class:`PredictorControl` (variable-step BDF2 against the
  extrapolation of its history) for the semi-implicit scheme.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ..kernels import stencils
from ..utils import Registry, check_number
from .exponential import DEFAULT_TOLERANCE as CHEBYSHEV_TOLERANCE
from .exponential import ChebyshevExponential
from .semi_implicit import DEFAULT_MAX_ITERATIONS, DEFAULT_PRECONDITIONER, DEFAULT_TOLERANCE, LaggedDiffusivity

__all__ = ["Integrator", "Euler", "RKL2", "SemiImplicit", "Chebyshev", "Schedule", "INTEGRATORS", "rkl2_stages",
           "EULER_SAFETY", "DEFAULT_MAX_STAGES", "StepControl", "StepDoubling", "PredictorControl",
           "StepRecord", "ToleranceError"]

#: Stages of a default RKL2 step (``regularize(max_stages=...)``, ``--max-stages``): the cap of
#: stability-bound runs, whose time error it keeps below the spatial error for the smoothest modes
DEFAULT_MAX_STAGES = 12

#: Fraction of the estimated Euler limit 2 / rho taken as stable (covers the power iteration's
#: approach from below and the usual margin).
EULER_SAFETY = 0.85


@dataclass(frozen=True)
class Schedule:
    """The steps of a run: ``steps`` steps of length ``dt``, ``stages`` operator evaluations each."""

    dt: float
    steps: int
    stages: int


class Integrator:
    """Base class: subclasses set ``name`` and implement :meth:`schedule` and :meth:`step`."""

    name = "integrator"
    #: the limiter when the caller leaves it to the flow (None: the flow's choice, ``regularize(limiter=None)``)
    default_limiter = None

    def bind(self, op) -> None:
        """Called once with the run's operator, before :meth:`schedule` (checks and setup)."""

    def schedule(self, time: float, dt: float | None, dt_euler: float, min_steps: int) -> Schedule:
        """The steps that reach ``time``; ``dt`` is the caller's request (None: choose)."""
        raise NotImplementedError

    def prepare(self, u: np.ndarray) -> None:
        """Allocate scratch arrays shaped like the state ``u``."""

    def step(self, op, u: np.ndarray, dt: float, out: np.ndarray) -> None:
        """Write the state one step of length ``dt`` after ``u`` into ``out``."""
        raise NotImplementedError

    def diagnostics(self) -> dict:
        """What the run's :class:`~cortexflow.flows.stepping.FlowResult` reports of the integrator."""
        return {}

    def evaluations(self, schedule: Schedule, steps: int) -> int:
        """Operator evaluations of ``steps`` steps of ``schedule`` (more where a step can be retaken)."""
        return steps * schedule.stages


def _steps_to(time, step):
    # an absurd time (1e300) over a small step overflows to inf: count it as the largest float
    ratio = min(time / step, np.finfo(float).max) if time > 0 else 0.0
    return max(1, int(np.ceil(ratio - 1e-9))) if time > 0 else 0


class Euler(Integrator):
    """Explicit Euler at (by default) the estimated stability limit; a longer dt is refused."""

    name = "euler"

    def schedule(self, time, dt, dt_euler, min_steps):
        step = dt_euler if dt is None else float(dt)
        if step > dt_euler * (1 + 1e-9):
            raise ValueError(f"regularize: dt={step:.3g} exceeds the explicit Euler stability limit "
                             f"{dt_euler:.3g} for this band and flow; use a smaller dt or scheme='rkl2'")
        steps = _steps_to(time, step)
        return Schedule(time / steps if steps else step, steps, 1)

    def prepare(self, u):
        self._velocity = np.empty_like(u)

    def step(self, op, u, dt, out):
        op(u, self._velocity)
        stencils.axpby(1.0, u, dt, self._velocity, out)


def rkl2_stages(dt: float, dt_euler: float) -> int:
    """Fewest RKL2 stages s >= 2 that are stable for a step dt: (s^2 + s - 2)/4 >= dt/dt_euler."""
    ratio = dt / dt_euler
    s = int(np.ceil((-1.0 + np.sqrt(9.0 + 16.0 * ratio)) / 2.0))
    return max(2, s)


@lru_cache(maxsize=None)
def _rkl2_coefficients(s: int):
    b = np.empty(s + 1)
    b[:3] = 1.0 / 3.0
    j = np.arange(3, s + 1)
    b[3:] = (j * j + j - 2.0) / (2.0 * j * (j + 1.0))
    w1 = 4.0 / (s * s + s - 2.0)
    coeffs = []
    for j in range(2, s + 1):
        mu = (2.0 * j - 1.0) / j * b[j] / b[j - 1]
        nu = -(j - 1.0) / j * b[j] / b[j - 2]
        mu_t = mu * w1
        gamma_t = -(1.0 - b[j - 1]) * mu_t
        coeffs.append((mu, nu, mu_t, gamma_t))
    return w1 / 3.0, tuple(coeffs)


class RKL2(Integrator):
    """RKL2 super-time-stepping; by default steps of ``max_stages`` stages at their stability limit.

    Parameters
    ----------
    max_stages : int >= 2
        Stages per step when the step is chosen automatically.
    """

    name = "rkl2"

    def __init__(self, max_stages: int = DEFAULT_MAX_STAGES):
        if int(max_stages) < 2:
            raise ValueError(f"regularize: max_stages must be >= 2, got {max_stages}")
        self.max_stages = int(max_stages)

    def schedule(self, time, dt, dt_euler, min_steps):
        s = self.max_stages
        step = dt_euler * (s * s + s - 2) / 4.0 if dt is None else float(dt)
        steps = _steps_to(time, step)
        if dt is None and time > 0:
            steps = max(steps, int(min_steps))
        step = time / steps if steps else step
        stages = rkl2_stages(step, dt_euler)
        self.use_stages(stages)
        return Schedule(step, steps, stages)

    def use_stages(self, stages: int) -> None:
        """Make the following steps take ``stages`` stages."""
        self._mu1, self._coeffs = _rkl2_coefficients(int(stages))

    def prepare(self, u):
        self._ly0, self._ly1, self._y1, self._y2, self._y3 = (np.empty_like(u) for _ in range(5))

    def step(self, op, u, dt, out):
        ly0, ly1 = self._ly0, self._ly1
        y1, y2, y3 = self._y1, self._y2, self._y3
        op(u, ly0)
        stencils.axpby(1.0, u, self._mu1 * dt, ly0, y1)
        y2[...] = u
        for mu, nu, mu_t, gamma_t in self._coeffs:
            op(y1, ly1)
            stencils.rkl2_combine(mu, nu, mu_t, gamma_t, dt, y1, y2, u, ly1, ly0, y3)
            y2, y1, y3 = y1, y3, y2
        out[...] = y1


#: Step-size control: safety factor, largest shrink and growth of the step from one attempt to
#: the next, and the smallest step (a fraction of the Euler limit of the flow's linear stencil)
#: before a tolerance counts as unreachable (far below any step the stability of an explicit
#: scheme asks for).
SAFETY, SHRINK, GROWTH, STEP_FLOOR = 0.9, 0.2, 2.0, 1e-3


class ToleranceError(RuntimeError):
    """A tolerance that the step-size control cannot reach."""


class StepControl:
    """Steps chosen one by one for a tolerance on the time-integration error at ``time``.

    A subclass estimates the error of an attempted step (:meth:`_try`), relative to max|u| and
    measured on the manifold. With :attr:`per_unit_time` (RKL2's) a step is accepted when that
    estimate is at most ``tolerance * dt / time``, so that the errors of the accepted steps add up to
    at most ``tolerance``; without it (the semi-implicit scheme's) when it is at most ``tolerance``.
    With ``ratio`` the estimate over what is allowed and ``order`` the attempt's order (2: a local
    error of dt^3), the next step is ``dt * clip(SAFETY * ratio^(-1/exponent), SHRINK, GROWTH)``,
    ``exponent = order`` per unit time and ``order + 1`` per step, at most :meth:`_longest`; the last
    step ends on ``time`` exactly. Every choice depends on the computed values alone, so the steps
    are reproducible. ``dt_floor``: a step shorter than this raises :class:`ToleranceError`.
    """

    per_unit_time = True
    #: what ``dt_floor`` is a fraction of, in the error of an unreachable tolerance
    floor_name = "the stable Euler step"

    def __init__(self, tolerance: float, time: float, dt: float, dt_floor: float, dt_max: float = np.inf):
        self.tolerance, self.time, self.dt_floor, self.dt_max = tolerance, time, dt_floor, dt_max
        self.dt = min(dt, dt_max)  # the next attempt
        self.errors, self.rejected = [], []

    def prepare(self, u):
        raise NotImplementedError

    def _try(self, op, u, dt, out):
        """Attempt a step of ``dt`` after ``u`` into ``out``: returns its estimated error, its order and a
        callable that takes the step (called once it is accepted)."""
        raise NotImplementedError

    def _longest(self):
        """The longest next step after the one just accepted."""
        return self.dt_max

    def advance(self, op, u, t: float, out) -> float:
        """Write the accepted state one step after ``u`` (at ``t``) into ``out``; returns its time."""
        remaining = self.time - t
        dt = self.dt
        while True:
            last = dt >= remaining * (1 - 1e-12)
            # Land on time exactly; split what remains in two rather than leave a sliver.
            dt = remaining if last else min(dt, 0.5 * remaining)
            error, order, take = self._try(op, u, dt, out)
            if self.per_unit_time:
                ratio, exponent = error * self.time / (self.tolerance * dt), order
            else:
                ratio, exponent = error / self.tolerance, order + 1
            root = np.sqrt(ratio) if exponent == 2 else ratio ** (1.0 / exponent)
            factor = GROWTH if ratio == 0 else min(GROWTH, max(SHRINK, SAFETY / root))
            if ratio <= 1.0:
                self.errors.append(error)
                take()
                self.dt = min(dt * factor, self._longest())
                return self.time if last else t + dt
            self.rejected.append((t, dt, error))
            dt *= factor
            if dt < self.dt_floor:
                raise ToleranceError(
                    f"regularize: the {op.flow.name} flow cannot reach tolerance={self.tolerance:.3g}: at step "
                    f"{len(self.errors) + 1} (t={t:.6g} of {self.time:.6g}) the estimated error {error:.3g} of a "
                    f"step of {dt / factor:.3g} asks for a step below {STEP_FLOOR:g} of {self.floor_name} "
                    f"{self.dt_floor / STEP_FLOOR:.3g}; use a larger tolerance (or none: fixed steps)")


class StepDoubling(StepControl):
    """RKL2 steps chosen by step doubling (:class:`StepControl`).

    Every attempt takes one step of dt and two of dt / 2 (stages re-chosen for each length from
    the stability limit); the two half steps are kept, and their error is estimated as a third of
    the difference (second order), measured on the manifold (the extension of the difference)
    relative to max|u|. The step is capped so that the kept half steps take at most
    ``max_stages`` stages.
    """

    def __init__(self, integrator: RKL2, tolerance: float, time: float, dt_euler: float, dt: float):
        s = integrator.max_stages
        super().__init__(tolerance, time, dt, STEP_FLOOR * dt_euler,
                         2.0 * dt_euler * (s * s + s - 2) / 4.0)  # half steps at the limit of s stages
        self.integrator, self.dt_euler, self.evaluations, self.stages = integrator, dt_euler, 0, []

    def prepare(self, u):
        self.integrator.prepare(u)
        self._full, self._mid, self._diff = (np.empty_like(u) for _ in range(3))

    def _step(self, op, u, dt, out):
        stages = rkl2_stages(dt, self.dt_euler)
        self.integrator.use_stages(stages)
        self.integrator.step(op, u, dt, out)
        self.evaluations += stages
        return stages

    def _try(self, op, u, dt, out):
        """Two half steps into ``out``; their estimated error relative to max|u| (order 2)."""
        self._step(op, u, dt, self._full)
        stages = self._step(op, u, 0.5 * dt, self._mid)
        self._step(op, self._mid, 0.5 * dt, out)
        np.subtract(out, self._full, out=self._diff)
        on_manifold = op.domain.extend(self._diff, self._full)
        scale = float(np.max(np.abs(u)))
        error = float(np.max(np.abs(on_manifold))) / (3.0 * scale) if scale > 0 else 0.0
        return error, 2, lambda: self.stages.append(stages)


#: Overshoot of the input's range (relative to it) past which a semi-implicit channel leaves BDF2
#: for implicit Euler: more than the limiter's clip should remove
OVERSHOOT = 1e-4
#: an overshooting BDF2 step is first solved again to this fraction of the solver's tolerance
REFINE = 1e-2


class StepRecord(NamedTuple):
    """What taking an attempted semi-implicit step commits (:meth:`SemiImplicit.accept`)."""

    extended: np.ndarray  # E u^n, the plain extension of the state the step left
    euler: np.ndarray  # the channels that took implicit Euler
    wait: np.ndarray  # the implicit Euler steps each channel takes next before trying BDF2 again
    backoff: np.ndarray  # the wait after each channel's next overshoot
    dt: float  # the step's length


class SemiImplicit(Integrator):
    """Lagged-diffusivity implicit steps of a compact-stencil p-harmonic flow (:mod:`.semi_implicit`).

    The first step is implicit Euler, the next ones BDF2; under the limiter a channel whose BDF2
    step leaves the input's range by more than ``OVERSHOOT`` (relative), also once solved again
    to ``REFINE`` times the tolerance, takes the implicit Euler step instead, and then implicit
    Euler for 1, 2, 4, ... steps (doubling at every overshoot in a
    row) before it tries BDF2 again.
    The default step is the RKL2 step of ``max_stages`` stages of the linear flow of the same
    stencil (the heat flow's): it does not depend on epsilon.

    Parameters
    ----------
    tol : float in (0, 1)
        Relative residual of every step's linear solve.
    max_iterations : int >= 1
        Krylov iterations allowed per solve before :class:`~.semi_implicit.SolverError` (GMRES's, one
        operator product each, with multigrid; BiCGStab's, two each, with Jacobi).
    max_stages : int >= 2
        Sets the default step (above).
    preconditioner : {"jacobi", "multigrid"}
        The solves' preconditioner, and with it their Krylov method (:mod:`.semi_implicit`).
    """

    name = "semi-implicit"

    def __init__(self, tol: float = DEFAULT_TOLERANCE, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                 max_stages: int = DEFAULT_MAX_STAGES, preconditioner: str = DEFAULT_PRECONDITIONER):
        self.tol = check_number("solver_tol", tol, minimum=0.0, maximum=1.0, exclusive_minimum=True,
                                where="regularize")
        self.max_iterations = check_number("max_iterations", max_iterations, minimum=1, integer=True,
                                           where="regularize")
        self.max_stages = check_number("max_stages", max_stages, minimum=2, integer=True, where="regularize")
        self.preconditioner = preconditioner

    def bind(self, op):
        if op.constraint is not None:
            raise ValueError("regularize: scheme='semi-implicit' cannot project its implicit steps onto a value "
                             "constraint's tangent space; use scheme='rkl2' (the default under a constraint)")
        self._solver = LaggedDiffusivity(op, self.tol, self.max_iterations, self.preconditioner)
        op.remember_extensions = True  # each step extends u^n, whose energy the run has just taken
        self.stiffness = op.flow.stiffness()  # the linear stencil's Euler limit over this flow's

    def schedule(self, time, dt, dt_euler, min_steps):
        if dt is None:  # the RKL2 steps of the linear stencil, whose Euler limit is stiffness times this flow's
            plan = RKL2(self.max_stages).schedule(time, None, self.stiffness * dt_euler, min_steps)
            return Schedule(plan.dt, plan.steps, 1)
        steps = _steps_to(time, dt)
        return Schedule(time / steps if steps else dt, steps, 1)

    def prepare(self, u):
        self._previous, self._previous_extended, self._previous_dt, self._count = None, None, None, 0
        self._wait = np.zeros(u.shape[1], int)  # implicit Euler steps a channel takes before trying BDF2 again
        self._backoff = np.ones(u.shape[1], int)  # the wait after its next overshoot
        self.iterations, self.euler_steps = [], []

    def step(self, op, u, dt, out):
        x, record = self.attempt(op, u, dt)
        self.accept(u, record)
        out[...] = x

    def attempt(self, op, u, dt):
        """The step of ``dt`` after ``u``, not yet taken: (x, what :meth:`accept` records). Its solves
        count in :attr:`iterations` whether or not it is accepted; a step after an accepted one of
        another length is the variable-step BDF2 of their ratio."""
        number = self._count + 1
        euler = np.ones(u.shape[1], bool) if self._previous is None else self._wait > 0
        wait, backoff = np.maximum(self._wait - 1, 0), self._backoff.copy()
        ratio = 1.0 if self._previous_dt is None else dt / self._previous_dt
        # E u^n, once: this step's solves and the next step's extrapolation combine it (E is linear)
        extended = (op.plain_extension(u), self._previous_extended)
        x, its = self._solver.step(u, self._previous, dt, euler, number, extended=extended, ratio=ratio)
        # a channel whose BDF2 step overshot the range takes the implicit Euler step, which keeps it,
        # and waits 1, 2, 4, ... steps on implicit Euler before trying BDF2 again: an edge that keeps
        # making BDF2 overshoot (TV keeps its edges) then costs a few retaken steps, not every step
        # twice, and a transient one (the first steps from a jump) little accuracy (channel by
        # channel: channels stay independent)
        tried = ~euler
        over = tried & (op.limiter.excess(x) > OVERSHOOT) if op.limiter is not None else np.zeros_like(euler)
        if np.any(over):
            # first what the solve left: near a smooth channel's extremum its residue, within the
            # tolerance, can exceed OVERSHOOT; solved further, only BDF2's own overshoot stays
            its += self._solver.refine(x, u, over, REFINE)
            over &= op.limiter.excess(x) > OVERSHOOT
        backoff[tried & ~over] = 1
        if np.any(over):
            self.iterations.append(its)
            retake, its = self._solver.step(u, self._previous, dt, over, number, channels=over, extended=extended,
                                            ratio=ratio)
            x[:, over] = retake[:, over]
            wait[over] = backoff[over]
            backoff[over] *= 2
        self.iterations.append(its)
        return x, StepRecord(extended[0], euler | over, wait, backoff, dt)

    @property
    def last_step(self):
        """(u^{n-1}, the step that left it) of the last accepted step, or None before the first."""
        return None if self._previous is None else (self._previous, self._previous_dt)

    def accept(self, u, record: "StepRecord"):
        """Take the attempted step from ``u`` whose record :meth:`attempt` returned."""
        self._wait, self._backoff, self._previous_dt = record.wait, record.backoff, record.dt
        self._count += 1
        if np.any(record.euler):
            self.euler_steps.append(self._count)
        self._previous, self._previous_extended = u.copy(), record.extended

    def diagnostics(self):
        iterations = np.asarray(self.iterations, dtype=int)
        return {"iterations": iterations, "products": iterations * self._solver.products_per_iteration,
                "euler_steps": np.asarray(self.euler_steps, dtype=int)}


class PredictorControl(StepControl):
    """Semi-implicit steps chosen by each step's distance from its extrapolation (Milne's device;
    :class:`StepControl`).

    A BDF2 step of ``dt`` after steps ``h1`` (the last) and ``h2`` is compared with the quadratic
    extrapolation p of u^{n-2}, u^{n-1} and u^n to the step's end. Both are second order, with
    local errors (exact minus computed) ``c_b u'''`` and ``c_p u'''``,

        c_b = -dt^2 (dt + h1)^2 / (6 (2 dt + h1)),    c_p = dt (dt + h1) (dt + h1 + h2) / 6,

    so BDF2's error is ``|c_b| / (c_p + |c_b|) |x - p|`` (``2/11 |x - p|`` for equal steps). A channel
    that took implicit Euler (an overshoot's switch) is compared with the linear extrapolation
    ``u^n + (dt / h1) (u^n - u^{n-1})`` (errors ``-dt^2/2 u''`` and ``dt (dt + h1)/2 u''``): its error is
    ``dt / (2 dt + h1) |x - p|``. The first step, with no history, is step doubling of implicit Euler:
    one step of dt and two of dt / 2, whose error is about their difference; the half steps are kept
    (the first clipped by the limiter, as every kept state is) and are the history of the second.
    The difference is measured on the manifold (the band's multilinear extension of it: an estimate
    needs no more), per channel, relative to max|u|; the order of the channel with the largest
    estimate (1 on implicit Euler) sets the controller's exponent. The predictor is the history
    alone: an estimate costs no solve (but the first step's two), where step doubling would cost two
    more per step. A step grows to at most ``GROWTH`` times the last one (variable-step BDF2 is
    zero-stable for ratios below 1 + sqrt 2; after the first step, the half step).

    The test is per step: a step is accepted when its estimate is at most ``tolerance``, as in stiff
    ODE codes. The error per unit time that :class:`StepDoubling` bounds cannot be reached by the
    stiff flows on noisy data: where a near-TV flow merges two levels, u' changes within a time of
    order epsilon, a step across it errs in proportion to its length, and no step above the floor
    meets a per-unit-time bound (docs/math.md).
    """

    per_unit_time = False
    floor_name = "the stable Euler step of the flow's linear stencil"

    def __init__(self, integrator: SemiImplicit, tolerance: float, time: float, dt: float, dt_floor: float):
        super().__init__(tolerance, time, dt, dt_floor)
        self.integrator = integrator

    @property
    def evaluations(self):
        """The linear solves of every attempt (retaken channels' included)."""
        return len(self.integrator.iterations)

    @property
    def stages(self):
        """Each accepted step's operator evaluations: one solve."""
        return [1] * len(self.errors)

    def prepare(self, u):
        self.integrator.prepare(u)
        self._older = None  # (u^{n-2}, the step that left it)
        self._difference, self._on_manifold = np.empty_like(u), np.empty_like(u)

    def _longest(self):
        return GROWTH * self.integrator.last_step[1]

    def _try(self, op, u, dt, out):
        """The step into ``out`` (two half steps on the first); its estimated error relative to max|u|."""
        integrator, difference = self.integrator, self._difference
        history = integrator.last_step
        if history is None:
            full, _ = integrator.attempt(op, u, dt)
            mid, first = integrator.attempt(op, u, 0.5 * dt)
            if op.limiter is not None:
                op.limiter.clip(mid)
            x, second = integrator.attempt(op, mid, 0.5 * dt)
            np.subtract(x, full, out=difference)
            factors, orders = np.ones(u.shape[1]), np.ones(u.shape[1], int)

            def take():
                integrator.accept(u, first)
                self._older = integrator.last_step  # accept keeps copies: these arrays are not written again
                integrator.accept(mid, second)
        else:
            x, record = integrator.attempt(op, u, dt)
            (previous, h1), (older, h2) = history, self._older
            w = dt / h1
            # the quadratic extrapolation's Lagrange weights of u^n, u^{n-1}, u^{n-2} at t + dt, or the linear
            # one's of u^n, u^{n-1} where a channel took implicit Euler
            quadratic = ((dt + h1 + h2) * (dt + h1) / ((h1 + h2) * h1), -dt * (dt + h1 + h2) / (h1 * h2),
                         dt * (dt + h1) / (h2 * (h1 + h2)))
            for j in range(u.shape[1]):
                a, b, c = (1.0 + w, -w, 0.0) if record.euler[j] else quadratic
                difference[:, j] = x[:, j] - a * u[:, j] - b * previous[:, j] - c * older[:, j]
            c_b = dt * dt * (dt + h1) ** 2 / (6.0 * (2.0 * dt + h1))
            c_p = dt * (dt + h1) * (dt + h1 + h2) / 6.0
            factors = np.where(record.euler, dt / (2.0 * dt + h1), c_b / (c_p + c_b))
            orders = np.where(record.euler, 1, 2)

            def take():
                self._older = history
                integrator.accept(u, record)
        on_manifold = op.domain.extend_multilinear(difference, self._on_manifold)
        scale = float(np.max(np.abs(u)))
        estimates = factors * np.max(np.abs(on_manifold), axis=0) / (scale if scale > 0 else 1.0)
        worst = int(np.argmax(estimates))
        out[...] = x
        return float(estimates[worst]), int(orders[worst]), take


class Chebyshev(Integrator):
    """exp(t A) of a linear flow by a Chebyshev polynomial (:mod:`.exponential`).

    One step for the whole time unless a step is asked for; the schedule's ``stages`` is
    the polynomial's degree (operator evaluations per step). Refuses nonlinear flows, a
    value constraint and the limiter (all make the flow nonlinear).

    Parameters
    ----------
    tol : float in (0, 1)
        Bound on the neglected coefficients: the error on the operator's spectrum.
    """

    name = "chebyshev"
    default_limiter = False  # the polynomial of a linear operator; the limiter is nonlinear

    def __init__(self, tol: float = CHEBYSHEV_TOLERANCE):
        self.tol = check_number("chebyshev_tol", tol, minimum=0.0, maximum=1.0, exclusive_minimum=True,
                                where="regularize")

    def bind(self, op):
        if not op.flow.is_linear or op.constraint is not None or op.limiter is not None:
            raise ValueError(f"regularize: scheme='chebyshev' is exp(t A) for a linear flow (heat, isotropic) without "
                             f"constraint or limiter; got {op.flow!r}" + (", a constraint" if op.constraint else "")
                             + (", the limiter" if op.limiter is not None else ""))
        self._exponential = ChebyshevExponential(op, op.spectral_radius(), self.tol)

    def schedule(self, time, dt, dt_euler, min_steps):
        step = time if dt is None else float(dt)
        steps = _steps_to(time, step) if step > 0 else 0
        step = time / steps if steps else step
        return Schedule(step, steps, self._exponential.degree(step) if steps else 0)

    def prepare(self, u):
        self._steps = 0

    def step(self, op, u, dt, out):
        self._steps += 1
        self._exponential(u, dt, out, self._steps)

    def diagnostics(self):
        """The interval's end at the run's end and how often a step widened it."""
        return {"spectral_interval": float(self._exponential.rho), "widenings": int(self._exponential.widenings)}

    def evaluations(self, schedule, steps):
        return self._exponential.evaluations


#: the time integrators by name (``regularize(scheme=...)``)
INTEGRATORS = Registry("scheme", [
    ("rkl2", RKL2, "second-order Runge-Kutta-Legendre super-time-stepping (default except for TV and p < 2)"),
    ("euler", Euler, "explicit Euler at the stability limit"),
    ("semi-implicit", SemiImplicit, "lagged-diffusivity implicit Euler then BDF2 steps of the compact stencil "
                                    "(default for TV and p < 2; any epsilon, same steps)"),
    ("chebyshev", Chebyshev, "exp(t A) of a linear flow (heat, isotropic) by a Chebyshev polynomial: one step, "
                             "degree ~ sqrt(t rho)"),
])
