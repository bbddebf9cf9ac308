"""Running a flow for a physical time: :func:`regularize`.

It validates the inputs, builds the flow's stabilised closest-point operator
(:mod:`.operator`), lets the integrator (:mod:`.integrators`) choose its steps
from the operator's stability limit, and runs the loop: a step, the value
constraint's Newton reprojection, the maximum-principle limiter's clip
(:mod:`.limiter`), a check for instability, the energy, the callback and the
stopping rules.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np

from ..core.domain import Domain
from ..utils import check_number, check_type, progress_bar
from .exponential import DEFAULT_TOLERANCE as CHEBYSHEV_TOLERANCE
from .integrators import EULER_SAFETY, INTEGRATORS, RKL2, Chebyshev, Integrator, Schedule, SemiImplicit
from .limiter import RangeLimiter, resolve_limiter
from .models import Flow
from .operator import ClosestPointOperator
from .semi_implicit import DEFAULT_MAX_ITERATIONS, DEFAULT_TOLERANCE

__all__ = ["regularize", "FlowResult"]


@dataclass
class FlowResult:
    """What :func:`regularize` returns.

    Attributes
    ----------
    u : (N, m) array
        Final band data, extended along the normals.
    times, energies : arrays
        Time and energy after every recorded step (first entry: initial data).
    dt : float
        Step length (RKL2: the super-step).
    stages : int
        Operator evaluations per step.
    steps : int
    stop_reason : str
        "time reached", "steady state" or "callback".
    seconds : float
        Wall time of the stepping (setup and JIT compilation excluded).
    residuals : array
        With a constraint: its largest residual after every step's Newton
        reprojection (first entry: after projecting the initial data); else empty.
    dt_euler : float
        The explicit Euler stability limit the step was chosen from.
    limited : bool
        Whether the maximum-principle limiter ran (:mod:`cortexflow.flows.limiter`);
        sample the result with ``bounded=limited`` to keep its range at the points.
    largest_clip : float
        The largest amount the limiter's clip removed from a value after a step.
    diagnostics : dict
        The integrator's (:meth:`~cortexflow.flows.integrators.Integrator.diagnostics`):
        semi-implicit: ``iterations`` (BiCGStab iterations of every solve) and
        ``euler_steps`` (the steps taken by implicit Euler); else empty.
    """

    u: np.ndarray
    times: np.ndarray
    energies: np.ndarray
    residuals: np.ndarray
    dt: float
    stages: int
    steps: int
    stop_reason: str
    seconds: float
    dt_euler: float
    scheme: str
    flow: str
    parameters: dict = field(default_factory=dict)
    limited: bool = False
    largest_clip: float = 0.0
    diagnostics: dict = field(default_factory=dict)


def _initial_state(domain, u0):
    u = np.array(u0, dtype=float)
    if u.ndim == 1:
        u = u[:, None]
    if u.ndim != 2 or u.shape[0] != len(domain):
        raise ValueError(f"regularize: u0 must have shape ({len(domain)},) or ({len(domain)}, m), "
                         f"got {np.shape(u0)}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"regularize: u0 contains {int(np.sum(~np.isfinite(u)))} NaN or infinite values")
    return u


def _integrator(scheme, flow, constraint, max_stages, solver_tol, max_iterations, chebyshev_tol) -> Integrator:
    if isinstance(scheme, Integrator):
        return scheme
    if scheme is None:  # a constraint projects explicit velocities: RKL2 under one
        scheme = flow.default_scheme if constraint is None else RKL2.name
    cls = INTEGRATORS.get(scheme, "regularize").target
    if cls is RKL2:
        return RKL2(max_stages)
    if cls is SemiImplicit:
        return SemiImplicit(solver_tol, max_iterations, max_stages)
    if cls is Chebyshev:
        return Chebyshev(chebyshev_tol)
    return cls()


def regularize(domain: Domain, u0, flow: Flow, time: float, *, scheme=None, dt: float | None = None,
               max_stages: int = 12, min_steps: int = 10, record_energy: bool = True,
               steady_tol: float | None = None, callback=None, progress: bool | None = None,
               constraint=None, limiter: bool | None = None, solver_tol: float = DEFAULT_TOLERANCE,
               max_iterations: int = DEFAULT_MAX_ITERATIONS,
               chebyshev_tol: float = CHEBYSHEV_TOLERANCE) -> FlowResult:
    """Run a flow on domain data for a physical time.

    Parameters
    ----------
    domain : Domain
        A :class:`~cortexflow.BandedManifold`, a :class:`~cortexflow.GraphDomain`, or any
        implementation of :class:`cortexflow.core.Domain`.
    u0 : (N,) or (N, m) array
        Initial data (e.g. ``domain.extend_function(f)`` or values from a mesh).
    flow : Flow
        :class:`Heat`, :class:`Beltrami`, :class:`PHarmonic`, ...
    time : float
        Diffusion time, in (length unit)^2: on the unit sphere the heat flow
        multiplies a degree-l spherical harmonic by exp(-l (l + 1) time).
    scheme : str or Integrator, optional
        A name of :data:`~cortexflow.flows.INTEGRATORS`: "rkl2" (super-time-stepping),
        "euler", "semi-implicit" (lagged-diffusivity implicit steps of the compact
        p-harmonic stencil) or "chebyshev" (exp(t A) of a linear flow, one step unless
        ``dt`` is given); see :mod:`cortexflow.flows.integrators`. Default: the flow's
        (semi-implicit for TV and p < 2 on the compact stencil, else RKL2); RKL2 under a
        constraint, whose tangent projection acts on explicit velocities.
    dt : float, optional
        Step length. Default: RKL2 steps of ``max_stages`` stages at the stable
        limit, shortened so that a whole number of steps reaches ``time``;
        Euler at 0.85 of its estimated stable limit; semi-implicit steps as long as
        the RKL2 steps of the linear flow of the same stencil (they do not shrink
        with epsilon); Chebyshev one step. A dt that is unstable raises.
    max_stages : int
        Stages per RKL2 step when dt is chosen automatically (and the semi-implicit step).
    min_steps : int
        Fewest steps when dt is chosen automatically. A super-step damps the
        stiffest (grid-scale) modes only by a factor of about 0.6, where the exact
        flow removes them, so short denoising runs need several steps.
    record_energy : bool
        Record the flow's energy after every step.
    steady_tol : float, optional
        Stop early once max|u_{n+1} - u_n| / dt falls below this.
    callback : callable, optional
        ``callback(step, t, u)``; returning True stops the run.
    progress : bool, optional
        Show a progress bar (default: when the package logger is at INFO, see
        :func:`cortexflow.set_log_level`).
    constraint : optional
        A value constraint (:mod:`cortexflow.flows.constraints`): every velocity
        is projected onto the constraint's tangent space and every step ends with
        a Newton reprojection onto the target; residuals are recorded.
    limiter : bool, optional
        Keep every channel inside the range of its input (:mod:`cortexflow.flows.limiter`:
        a bounded extension and a clip after every step). Default: on for scalar data and
        for the flows that act on each channel alone, off for coupled channels (Beltrami
        with m > 1) and under a constraint. It is nonlinear: a linear flow used as a
        linear operator needs ``limiter=False`` (``scheme="chebyshev"`` refuses it).
    solver_tol, max_iterations : float, int
        Semi-implicit scheme: relative residual of every step's linear solve, and the
        BiCGStab iterations allowed before :class:`~cortexflow.flows.semi_implicit.SolverError`.
    chebyshev_tol : float
        Chebyshev scheme: bound on the neglected coefficients (the error on the spectrum).

    Returns
    -------
    FlowResult
    """
    check_type("domain", domain, Domain, "a Domain (BandedManifold, GraphDomain, ...)", "regularize")
    check_type("flow", flow, Flow, "a Flow (Heat(), Beltrami(beta), ...)", "regularize")
    flow = flow.for_domain(domain)
    u = _initial_state(domain, u0)
    time = check_number("time", time, minimum=0.0, where="regularize")
    check_number("min_steps", min_steps, minimum=1, integer=True, where="regularize")
    if dt is not None:
        dt = check_number("dt", dt, minimum=0.0, exclusive_minimum=True, where="regularize")
    integrator = _integrator(scheme, flow, constraint, max_stages, solver_tol, max_iterations, chebyshev_tol)
    if limiter is None:
        limiter = integrator.default_limiter
    limited = resolve_limiter(limiter, flow, u.shape[1], constraint, domain)
    op = ClosestPointOperator(domain, flow, u.shape[1], constraint, RangeLimiter(u) if limited else None)
    integrator.bind(op)
    dt_euler = EULER_SAFETY * 2.0 / op.spectral_radius()
    plan = integrator.schedule(time, dt, dt_euler, min_steps)
    return _run(op, integrator, plan, u, time, dt_euler, record_energy, steady_tol, callback, progress)


def _run(op, integrator: Integrator, plan: Schedule, u, time, dt_euler, record_energy, steady_tol, callback,
         progress) -> FlowResult:
    domain, flow, constraint = op.domain, op.flow, op.constraint
    residuals = []
    if constraint is not None:
        constraint.reproject(domain, u, initial=True)  # warns about the input's own violation
    u = op.extend(u)
    if constraint is not None:
        residuals.append(constraint.reproject(domain, u))  # and removes the extension's interpolation error
    times = [0.0]
    energies = [op.energy(u)] if record_energy else []
    integrator.prepare(u)
    y_new = np.empty_like(u)
    bar = progress_bar(plan.steps, f"{flow.name} flow", "step", show=progress)
    stop_reason = "time reached"
    start = _time.perf_counter()
    t = 0.0
    try:
        for k in range(plan.steps):
            integrator.step(op, u, plan.dt, y_new)
            if constraint is not None:
                residuals.append(constraint.reproject(domain, y_new))
            if op.limiter is not None:
                op.limiter.clip(y_new)
            if not np.all(np.isfinite(y_new)):
                raise FloatingPointError(
                    f"regularize: the {flow.name} flow became unstable at t={t:.3g} (step {k + 1}, "
                    f"dt={plan.dt:.3g}); use a smaller dt")
            change = float(np.max(np.abs(y_new - u))) / plan.dt if steady_tol is not None else np.inf
            u, y_new = y_new, u
            t = (k + 1) * plan.dt
            times.append(t)
            if record_energy:
                energies.append(op.energy(u))
            bar.update(1)
            if callback is not None and callback(k + 1, t, u):
                stop_reason = "callback"
                break
            if steady_tol is not None and change < steady_tol:
                stop_reason = "steady state"
                break
    finally:
        bar.close()
    seconds = _time.perf_counter() - start
    final = u if constraint is not None else op.extend(u)
    return FlowResult(u=final, times=np.asarray(times), energies=np.asarray(energies),
                      residuals=np.asarray(residuals), dt=plan.dt, stages=plan.stages, steps=len(times) - 1,
                      stop_reason=stop_reason, seconds=seconds, dt_euler=dt_euler, scheme=integrator.name,
                      flow=flow.name, parameters=flow.parameters(), limited=op.limiter is not None,
                      largest_clip=0.0 if op.limiter is None else op.limiter.largest_clip,
                      diagnostics=integrator.diagnostics())
