"""Running a flow for a physical time: :func:`regularize`.

It validates the inputs, builds the flow's stabilised closest-point operator
(:mod:`.operator`), lets the integrator (:mod:`.integrators`) choose its steps
from the operator's stability limit, and runs the loop: a step, the value
constraint's Newton reprojection, the maximum-principle limiter's clip
(:mod:`.limiter`), a check for instability, the energy, the callback and the
stopping rules. With a tolerance, the steps are chosen one by one (RKL2's by step
doubling, :class:`~.integrators.StepDoubling`; the semi-implicit ones by their distance from
the extrapolation, :class:`~.integrators.PredictorControl`).
"""
from __future__ import annotations

import itertools
import time as _time
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.domain import Domain
from ..utils import check_number, check_type, progress_bar
from .exponential import DEFAULT_TOLERANCE as CHEBYSHEV_TOLERANCE
from .integrators import (DEFAULT_MAX_STAGES, EULER_SAFETY, INTEGRATORS, RKL2, STEP_FLOOR, Chebyshev, Integrator,
                          PredictorControl, Schedule, SemiImplicit, StepControl, StepDoubling)
from .limiter import RangeLimiter, resolve_limiter
from .models import Flow
from .operator import ClosestPointOperator
from .semi_implicit import DEFAULT_MAX_ITERATIONS, DEFAULT_PRECONDITIONER, DEFAULT_TOLERANCE

__all__ = ["regularize", "FlowResult", "MAX_STEPS"]

#: default bound on the time steps of one run (``regularize(max_steps=...)``, ``--max-steps``): a run
#: beyond it is refused before it starts, not left running until killed
MAX_STEPS = 100_000
# Every flow here keeps its data within its range (heat, Beltrami, TV, p-harmonic) or near it
# (coupled channels, constraints): a state ten times larger than the data is a growing mode of the
# discrete operator (between the banks of folds the grid does not resolve), never a result.
GROWTH_LIMIT = 10.0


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
        Step length (RKL2: the super-step; with a tolerance: the longest accepted step).
    stages : int
        Operator evaluations per step (with a tolerance: RKL2's most of a half step; semi-implicit 1).
    steps : int
        With a tolerance: accepted steps (RKL2's each kept as two half steps; the semi-implicit
        scheme's first step only).
    stop_reason : str
        "time reached", "steady state" or "callback".
    seconds : float
        Wall time of the stepping (setup and JIT compilation excluded).
    residuals : array
        With a constraint: its largest residual after every step's Newton
        reprojection (first entry: after projecting the initial data); else empty.
    dt_euler : float
        The explicit Euler stability limit the step was chosen from.
    tolerance : float or None
        The requested tolerance (None: fixed steps).
    errors : array
        With a tolerance: the estimated error of every accepted step, relative to max|u|
        (RKL2: they add up to at most ``tolerance``; semi-implicit: each is at most it); else empty.
    rejected : (R, 3) array
        With a tolerance: ``t``, ``dt`` and the estimated error of every rejected attempt.
    evaluations : int
        Operator evaluations of the stepping (with a tolerance: of every attempt and estimate;
        semi-implicit: the linear solves of every attempt, the retaken channels' included).
    limited : bool
        Whether the maximum-principle limiter ran (:mod:`cortexflow.flows.limiter`);
        sample the result with ``bounded=limited`` to keep its range at the points.
    largest_clip : float
        The largest amount the limiter's clip removed from a value after a step.
    diagnostics : dict
        The integrator's (:meth:`~cortexflow.flows.integrators.Integrator.diagnostics`):
        semi-implicit: ``iterations`` (the Krylov iterations of every solve: GMRES's with
        multigrid, BiCGStab's with Jacobi), ``products`` (their operator products) and
        ``euler_steps`` (the steps taken by implicit Euler, numbered from 1; with a tolerance the
        first step's two halves are steps 1 and 2); else empty.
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
    tolerance: float | None = None
    errors: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rejected: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    evaluations: int = 0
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


def _parameters(flow):
    return ", ".join(f"{k} = {v:g}" for k, v in flow.parameters().items() if isinstance(v, float))


def _integrator(scheme, flow, constraint, max_stages, solver_tol, max_iterations, preconditioner,
                chebyshev_tol) -> Integrator:
    if isinstance(scheme, Integrator):
        return scheme
    if scheme is None:  # a constraint projects explicit velocities: RKL2 under one
        scheme = flow.default_scheme if constraint is None else RKL2.name
    cls = INTEGRATORS.get(scheme, "regularize").target
    if cls is RKL2:
        return RKL2(max_stages)
    if cls is SemiImplicit:
        return SemiImplicit(solver_tol, max_iterations, max_stages, preconditioner)
    if cls is Chebyshev:
        return Chebyshev(chebyshev_tol)
    return cls()


def regularize(domain: Domain, u0, flow: Flow, time: float, *, scheme=None, dt: float | None = None,
               max_stages: int = DEFAULT_MAX_STAGES, min_steps: int = 10, record_energy: bool = True,
               steady_tol: float | None = None, callback=None, progress: bool | None = None,
               constraint=None, max_steps: int = MAX_STEPS, tolerance: float | None = None,
               limiter: bool | None = None, solver_tol: float = DEFAULT_TOLERANCE,
               max_iterations: int = DEFAULT_MAX_ITERATIONS, preconditioner: str = DEFAULT_PRECONDITIONER,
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
    max_steps : int
        Refuse (ValueError, before any work) a run that needs more steps than this.
    tolerance : float, optional
        Choose the steps for this time-integration error, relative to max|u|, instead of
        ``max_stages`` and ``min_steps`` (which set only the first attempt). RKL2: by step
        doubling, so that the error at ``time`` stays about within it (the stages of a step
        follow from its length, at most ``max_stages`` for the kept half steps). Semi-implicit:
        by each step's distance from the extrapolation of the last three states (variable-step
        BDF2), so that every step's local error is within it (a per-step bound: docs/math.md).
        Other schemes refuse it. Excludes ``dt``. A tolerance the steps cannot reach raises
        :class:`~cortexflow.flows.ToleranceError`.
    limiter : bool, optional
        Keep every channel inside the range of its input (:mod:`cortexflow.flows.limiter`:
        a bounded extension and a clip after every step). Default: on for scalar data and
        for the flows that act on each channel alone, off for coupled channels (Beltrami
        with m > 1) and under a constraint. It is nonlinear: a linear flow used as a
        linear operator needs ``limiter=False`` (``scheme="chebyshev"`` refuses it).
    solver_tol, max_iterations : float, int
        Semi-implicit scheme: residual of every step's linear solve relative to that of
        taking no step (a bound on the error of the step's change), and the
        Krylov iterations allowed before :class:`~cortexflow.flows.semi_implicit.SolverError`.
    preconditioner : {"jacobi", "multigrid"}
        Semi-implicit scheme: the solves' preconditioner, and with it their Krylov method.
        "multigrid" (the default: a V-cycle of aggregation multigrid on the data constant along the
        normals, the diagonal on the rest, under restarted GMRES) keeps the iterations from growing
        with 1/epsilon where flat data meet edges and as the grid is refined (on a cortex at 0.75 mm,
        TV in 0.55-0.7 times Jacobi's seconds with BiCGStab for both); "jacobi" (under BiCGStab) costs
        less per iteration and memory where its iterations stay few (coarse grids, p near 2).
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
    max_steps = check_number("max_steps", max_steps, minimum=1, integer=True, where="regularize")
    integrator = _integrator(scheme, flow, constraint, max_stages, solver_tol, max_iterations, preconditioner,
                             chebyshev_tol)
    if tolerance is not None:
        tolerance = check_number("tolerance", tolerance, minimum=0.0, exclusive_minimum=True, where="regularize")
        if not isinstance(integrator, (RKL2, SemiImplicit)) or dt is not None:
            raise ValueError(f"regularize: tolerance chooses the steps of scheme='rkl2' or 'semi-implicit'; got scheme="
                             f"{integrator.name!r}{' and a dt' if dt is not None else ''}")
    if limiter is None:
        limiter = integrator.default_limiter
    limited = resolve_limiter(limiter, flow, u.shape[1], constraint, domain)
    op = ClosestPointOperator(domain, flow, u.shape[1], constraint, RangeLimiter(u) if limited else None)
    integrator.bind(op)
    dt_euler = EULER_SAFETY * 2.0 / op.spectral_radius()
    if not (np.isfinite(dt_euler) and dt_euler > 0):
        raise ValueError(f"regularize: the {flow.name} flow with {_parameters(flow)} has no finite stable time step "
                         f"(stability limit {dt_euler:.3g}): the parameters are out of floating-point range")
    plan = integrator.schedule(time, dt, dt_euler, min_steps)
    if plan.steps > max_steps:
        with_parameters = f" with {_parameters(flow)}" if _parameters(flow) else ""
        raise ValueError(f"regularize: time {time:.6g} needs {plan.steps:.3g} steps of {plan.dt:.3g} (the {flow.name} "
                         f"flow's stable step on this domain{with_parameters}), more than max_steps = {max_steps}; "
                         f"shorten the time, coarsen the grid or raise max_steps (--max-steps)")
    control = None if tolerance is None else _control(integrator, tolerance, time, dt_euler, plan.dt)
    return _run(op, integrator, plan, u, time, dt_euler, record_energy, steady_tol, callback, progress, control)


def _control(integrator, tolerance, time, dt_euler, dt) -> StepControl:
    """The step-size control of an integrator for a tolerance, starting from the fixed schedule's step."""
    if isinstance(integrator, SemiImplicit):
        # the floor of the linear stencil's Euler step: the stiff flow's own shrinks with epsilon
        return PredictorControl(integrator, tolerance, time, dt, STEP_FLOOR * integrator.stiffness * dt_euler)
    return StepDoubling(integrator, tolerance, time, dt_euler, dt)


def _run(op, integrator: Integrator, plan: Schedule, u, time, dt_euler, record_energy, steady_tol, callback,
         progress, control: StepControl | None = None) -> FlowResult:
    domain, flow, constraint = op.domain, op.flow, op.constraint
    residuals = []
    if constraint is not None:
        constraint.reproject(domain, u, initial=True)  # warns about the input's own violation
    u = op.extend(u)
    if constraint is not None:
        residuals.append(constraint.reproject(domain, u))  # and removes the extension's interpolation error
    velocity = np.empty_like(u)
    with np.errstate(over="ignore", invalid="ignore"):
        op(u, velocity)
    if not np.all(np.isfinite(velocity)):  # before any step: the parameters overflow, no dt would help
        raise ValueError(f"regularize: the {flow.name} flow's velocity of the initial data is not finite with "
                         f"{_parameters(flow) or 'its parameters'}: they are out of floating-point range for these "
                         f"data (e.g. beta^2 |grad u|^2 overflows); choose parameters of the data's scale")
    del velocity
    times = [0.0]
    energies = [op.energy(u)] if record_energy else []
    (control or integrator).prepare(u)
    y_new = np.empty_like(u)
    scale = max(float(np.max(np.abs(u), initial=0.0)), np.finfo(float).tiny)
    bound = GROWTH_LIMIT * scale
    bar = progress_bar(plan.steps if control is None else None, f"{flow.name} flow", "step", show=progress)
    stop_reason = "time reached"
    start = _time.perf_counter()
    t = 0.0
    try:
        # with a tolerance the steps are chosen one by one until time is reached
        for k in itertools.count() if control is not None and plan.steps else range(plan.steps):
            if control is None:
                integrator.step(op, u, plan.dt, y_new)
                t_new = (k + 1) * plan.dt
            else:
                t_new = control.advance(op, u, t, y_new)
            if constraint is not None:
                residuals.append(constraint.reproject(domain, y_new))
            if op.limiter is not None:
                op.limiter.clip(y_new)
            largest = float(np.max(np.abs(y_new)))
            if not np.isfinite(largest):
                raise FloatingPointError(
                    f"regularize: the {flow.name} flow became unstable at t={t:.3g} (step {k + 1}, "
                    f"dt={t_new - t:.3g}); use a smaller dt")
            if largest > bound:
                raise FloatingPointError(
                    f"regularize: the {flow.name} flow grew to {largest / scale:.3g} times the data's largest value "
                    f"by t={t_new:.3g} (step {k + 1}): the closest-point operator has a growing mode on this band, "
                    f"which a shorter step does not remove; it comes from folds whose banks are closer than the "
                    f"grid resolves (see the level set's fold report): use a finer spacing")
            change = float(np.max(np.abs(y_new - u))) / (t_new - t) if steady_tol is not None else np.inf
            u, y_new = y_new, u
            t = t_new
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
            if control is not None and t >= time:
                break
    finally:
        bar.close()
    seconds = _time.perf_counter() - start
    final = u if constraint is not None else op.extend(u)
    times = np.asarray(times)
    result = FlowResult(u=final, times=times, energies=np.asarray(energies), residuals=np.asarray(residuals),
                        dt=plan.dt, stages=plan.stages, steps=len(times) - 1, stop_reason=stop_reason,
                        seconds=seconds, dt_euler=dt_euler, scheme=integrator.name, flow=flow.name,
                        parameters=flow.parameters(), evaluations=integrator.evaluations(plan, len(times) - 1),
                        limited=op.limiter is not None,
                        largest_clip=0.0 if op.limiter is None else op.limiter.largest_clip,
                        diagnostics=integrator.diagnostics())
    if control is None:
        return result
    return replace(result, dt=float(np.max(np.diff(times), initial=0.0)), stages=max(control.stages, default=0),
                   tolerance=control.tolerance, errors=np.asarray(control.errors),
                   rejected=np.asarray(control.rejected).reshape(-1, 3), evaluations=control.evaluations)
