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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels import stencils
from ..utils import Registry, check_number
from .exponential import DEFAULT_TOLERANCE as CHEBYSHEV_TOLERANCE
from .exponential import ChebyshevExponential
from .semi_implicit import DEFAULT_MAX_ITERATIONS, DEFAULT_TOLERANCE, LaggedDiffusivity

__all__ = ["Integrator", "Euler", "RKL2", "SemiImplicit", "Chebyshev", "Schedule", "INTEGRATORS", "rkl2_stages",
           "EULER_SAFETY"]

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


def _steps_to(time, step):
    return max(1, int(np.ceil(time / step - 1e-9))) if time > 0 else 0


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
    return w1 / 3.0, coeffs


class RKL2(Integrator):
    """RKL2 super-time-stepping; by default steps of ``max_stages`` stages at their stability limit.

    Parameters
    ----------
    max_stages : int >= 2
        Stages per step when the step is chosen automatically.
    """

    name = "rkl2"

    def __init__(self, max_stages: int = 12):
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
        self._mu1, self._coeffs = _rkl2_coefficients(stages)
        return Schedule(step, steps, stages)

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


class SemiImplicit(Integrator):
    """Lagged-diffusivity implicit steps of a compact-stencil p-harmonic flow (:mod:`.semi_implicit`).

    The first step is implicit Euler, the next ones BDF2; under the limiter a channel whose BDF2
    step leaves the input's range by more than ``tol`` (relative) takes the implicit Euler step.
    The default step is the RKL2 step of ``max_stages`` stages of the linear flow of the same
    stencil (the heat flow's): it does not depend on epsilon.

    Parameters
    ----------
    tol : float in (0, 1)
        Relative residual of every step's linear solve.
    max_iterations : int >= 1
        BiCGStab iterations allowed per solve before :class:`~.semi_implicit.SolverError`.
    max_stages : int >= 2
        Sets the default step (above).
    """

    name = "semi-implicit"

    def __init__(self, tol: float = DEFAULT_TOLERANCE, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                 max_stages: int = 12):
        self.tol = check_number("solver_tol", tol, minimum=0.0, maximum=1.0, exclusive_minimum=True,
                                where="regularize")
        self.max_iterations = check_number("max_iterations", max_iterations, minimum=1, integer=True,
                                           where="regularize")
        self.max_stages = check_number("max_stages", max_stages, minimum=2, integer=True, where="regularize")

    def bind(self, op):
        if op.constraint is not None:
            raise ValueError("regularize: scheme='semi-implicit' cannot project its implicit steps onto a value "
                             "constraint's tangent space; use scheme='rkl2' (the default under a constraint)")
        self._solver = LaggedDiffusivity(op, self.tol, self.max_iterations)
        self._stiffness = op.flow.stiffness()

    def schedule(self, time, dt, dt_euler, min_steps):
        if dt is None:  # the RKL2 steps of the linear stencil, whose Euler limit is stiffness times this flow's
            plan = RKL2(self.max_stages).schedule(time, None, self._stiffness * dt_euler, min_steps)
            return Schedule(plan.dt, plan.steps, 1)
        steps = _steps_to(time, dt)
        return Schedule(time / steps if steps else dt, steps, 1)

    def prepare(self, u):
        self._previous, self._count = None, 0
        self.iterations, self.euler_steps = [], []

    def step(self, op, u, dt, out):
        self._count += 1
        number = self._count
        if self._previous is None:
            x, its = self._solver.euler(u, dt, number)
            self.euler_steps.append(number)
        else:
            x, its = self._solver.bdf2(u, self._previous, dt, number)
            # channels whose BDF2 step overshot the range take the implicit Euler step, which keeps it
            # (channel by channel: the solver's channels are independent, and so stay the results)
            over = op.limiter.excess(x) > self.tol if op.limiter is not None else np.zeros(x.shape[1], bool)
            if np.any(over):
                self.iterations.append(its)
                euler, its = self._solver.euler(u, dt, number)
                x[:, over] = euler[:, over]
                self.euler_steps.append(number)
        self.iterations.append(its)
        self._previous = u.copy()
        out[...] = x

    def diagnostics(self):
        return {"iterations": np.asarray(self.iterations, dtype=int),
                "euler_steps": np.asarray(self.euler_steps, dtype=int)}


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


#: the time integrators by name (``regularize(scheme=...)``)
INTEGRATORS = Registry("scheme", [
    ("rkl2", RKL2, "second-order Runge-Kutta-Legendre super-time-stepping (default except for TV and p < 2)"),
    ("euler", Euler, "explicit Euler at the stability limit"),
    ("semi-implicit", SemiImplicit, "lagged-diffusivity implicit Euler then BDF2 steps of the compact stencil "
                                    "(default for TV and p < 2; any epsilon, same steps)"),
    ("chebyshev", Chebyshev, "exp(t A) of a linear flow (heat, isotropic) by a Chebyshev polynomial: one step, "
                             "degree ~ sqrt(t rho)"),
])
