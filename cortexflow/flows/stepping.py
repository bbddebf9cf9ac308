"""Time stepping: the stabilised closest-point operator, stable steps, RKL2 super-time-stepping.

The semi-discrete system is the embedded closest-point method of von Glehn,
Maerz and Macdonald (2014), written for any flow F:

    du/dt = F(E u) - c(x) (sum_d 2 / h_d^2) (u - E u),

where E is the cubic closest-point extension and c(x) the flow's local diffusion
coefficient (1 for heat; it plays the role of the diagonal of the stabilised
closest-point operator of Macdonald and Ruuth). On M it is the flow itself; the
penalty keeps off-manifold values near their extension and makes the operator
stable for large steps (the plain F(E u) is not, see docs/math.md). Scaling it by
the local coefficient matters for edge-preserving flows: a uniform penalty at the
stiffest coefficient would smear edges through the repeated interpolation.

Explicit Euler needs dt <= 2 / rho (rho: spectral radius, estimated by power
iteration). The second-order Runge-Kutta-Legendre scheme RKL2 (Meyer, Balsara
and Aslam 2014) with s stages is stable up to dt_euler (s^2 + s - 2) / 4, so a
super-step of s stages goes about s / 4 times further than s Euler steps.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np

from ..kernels import stencils
from ..graph import GraphDomain
from ..manifold import TAG_MIN_DOT, BandedManifold
from .models import Flow

__all__ = ["regularize", "FlowResult", "spectral_radius", "rkl2_stages"]

SCHEMES = ("rkl2", "euler")


class Workspace:
    """Scratch arrays for one (manifold, flow, channel count): allocated once per run."""

    def __init__(self, bm: BandedManifold, m: int):
        N, n = len(bm), bm.ndim
        self.grad = np.zeros((N, n, m))
        self.flux = np.zeros((N, n, m))
        self.sqrt_g = np.ones(N)
        self.density = np.zeros(N)
        self.extended = np.zeros((N, m))
        self.fw = np.zeros((N, m))
        self.coef = np.ones((N, m))
        self.tags = bm.tags if bm.tags is not None else np.zeros((N, 0))
        self.min_dot = getattr(bm, "tag_min_dot", TAG_MIN_DOT)


class ClosestPointOperator:
    """u -> F(E u) - penalty (u - E u) for one flow on one banded manifold.

    With a value constraint, the velocity is projected onto the tangent space
    of the target manifold at u (gradient projection, paper eqs. 18, 20).
    """

    def __init__(self, bm: BandedManifold, flow: Flow, m: int, constraint=None):
        if flow.hops == 1 and getattr(bm, "parametric", False):
            raise ValueError(f"{flow!r} is the closest-point Laplacian of implicit domains; on a graph domain "
                             "use Isotropic() (or PHarmonic(2)) for isotropic diffusion")
        bm.active(flow.hops)  # stencil closure check, with a clear error
        self.bm, self.flow, self.constraint = bm, flow, constraint
        self.work = Workspace(bm, m)
        spacing = bm.band.grid.spacing
        self.penalty = float(np.sum(2.0 / spacing ** 2))

    def __call__(self, u, out):
        w = self.bm.extend(u, self.work.extended)
        self.flow.penalized_velocity(self.bm, u, w, self.work, self.penalty, out)
        if self.constraint is not None:
            self.constraint.project_velocity(self.bm, u, out)
        return out

    def energy(self, u) -> float:
        w = self.bm.extend(u, self.work.extended)
        return self.bm.integrate(self.flow.energy_density(self.bm, w, self.work))


# The power iteration approaches rho from below: after 20 iterations it is within a few percent
# of its converged value (tests/test_core_errors.py checks 8% on sphere and circle bands), and
# the safety factor on the Euler limit covers that as well as the usual margin.
POWER_ITERATIONS = 20
EULER_SAFETY = 0.85


def spectral_radius(op: ClosestPointOperator, iterations: int = POWER_ITERATIONS, seed: int = 0) -> float:
    """Estimate of the largest |eigenvalue| of the linear(ised) operator, by power iteration.

    For nonlinear flows the iteration runs on the linear flow of the same
    stencil (isotropic diffusion) and the flow's stiffness bound scales the
    result. The estimate is cached on the banded manifold per stencil.
    """
    from .models import PHarmonic

    key = ("spectral radius", op.flow.hops, getattr(op.bm, "tag_min_dot", None), iterations, seed)
    cache = op.bm._cache
    if key not in cache:
        # One channel, no value constraint: the linear flow of the same stencil.
        linear = ClosestPointOperator(op.bm, op.flow if op.flow.hops == 1 else PHarmonic(2.0), 1)
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((len(op.bm), 1))
        y = np.empty_like(x)
        estimate = 0.0
        for _ in range(iterations):
            # Norms without BLAS: BLAS threads spinning next to the kernels' OpenMP threads
            # slow both down by an order of magnitude on a small machine.
            x /= np.sqrt(np.sum(x * x))
            linear(x, y)
            estimate = float(np.sqrt(np.sum(y * y)))
            x, y = y, x
        cache[key] = estimate
    return cache[key] * op.flow.stiffness()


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


def regularize(bm: BandedManifold, u0, flow: Flow, time: float, *, scheme: str = "rkl2", dt: float | None = None,
               max_stages: int = 12, min_steps: int = 10, record_energy: bool = True,
               steady_tol: float | None = None,
               callback=None, progress: bool = False, constraint=None) -> FlowResult:
    """Run a flow on band data for a physical time.

    Parameters
    ----------
    bm : BandedManifold or GraphDomain
    u0 : (N,) or (N, m) array
        Initial band data (e.g. ``bm.extend_function(f)`` or values from a mesh).
    flow : Flow
        :class:`Heat`, :class:`Beltrami`, :class:`PHarmonic`, ...
    time : float
        Diffusion time, in (length unit)^2: on the unit sphere the heat flow
        multiplies a degree-l spherical harmonic by exp(-l (l + 1) time).
    scheme : {"rkl2", "euler"}
        RKL2 super-time-stepping (default) or explicit Euler.
    dt : float, optional
        Step length. Default: RKL2 steps of ``max_stages`` stages at the stable
        limit, shortened so that a whole number of steps reaches ``time``;
        Euler at 0.85 of its estimated stable limit. A dt that is unstable raises.
    max_stages : int
        Stages per RKL2 step when dt is chosen automatically.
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
    progress : bool
        Show a progress bar (tqdm).
    constraint : optional
        A value constraint (:mod:`cortexflow.flows.constraints`): every velocity
        is projected onto the constraint's tangent space and every step ends with
        a Newton reprojection onto the target; residuals are recorded.

    Returns
    -------
    FlowResult
    """
    if not isinstance(bm, (BandedManifold, GraphDomain)):
        raise TypeError(f"regularize: bm must be a BandedManifold or GraphDomain, got {type(bm).__name__}")
    if not isinstance(flow, Flow):
        raise TypeError(f"regularize: flow must be a Flow (Heat(), Beltrami(beta), ...), got {type(flow).__name__}")
    u = np.array(u0, dtype=float)
    if u.ndim == 1:
        u = u[:, None]
    if u.ndim != 2 or u.shape[0] != len(bm):
        raise ValueError(f"regularize: u0 must have shape ({len(bm)},) or ({len(bm)}, m), got {np.shape(u0)}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"regularize: u0 contains {int(np.sum(~np.isfinite(u)))} NaN or infinite values")
    if not np.isfinite(time) or time < 0:
        raise ValueError(f"regularize: time must be a finite number >= 0, got {time}")
    if scheme not in SCHEMES:
        raise ValueError(f"regularize: scheme must be one of {SCHEMES}, got {scheme!r}")
    if int(max_stages) < 2:
        raise ValueError(f"regularize: max_stages must be >= 2, got {max_stages}")
    if int(min_steps) < 1:
        raise ValueError(f"regularize: min_steps must be >= 1, got {min_steps}")
    m = u.shape[1]
    op = ClosestPointOperator(bm, flow, m, constraint)
    dt_euler = EULER_SAFETY * 2.0 / spectral_radius(op)
    if scheme == "euler":
        step = dt_euler if dt is None else float(dt)
        if step > dt_euler * (1 + 1e-9):
            raise ValueError(f"regularize: dt={step:.3g} exceeds the explicit Euler stability limit "
                             f"{dt_euler:.3g} for this band and flow; use a smaller dt or scheme='rkl2'")
    else:
        if dt is None:
            step = dt_euler * (max_stages ** 2 + max_stages - 2) / 4.0
        else:
            step = float(dt)
    if not np.isfinite(step) or step <= 0:
        raise ValueError(f"regularize: dt must be a finite number > 0, got {dt}")
    n_steps = max(1, int(np.ceil(time / step - 1e-9))) if time > 0 else 0
    if dt is None and time > 0:
        n_steps = max(n_steps, int(min_steps))
    step = time / n_steps if n_steps else step
    stages = 1 if scheme == "euler" else rkl2_stages(step, dt_euler)

    residuals = []
    if constraint is not None:
        constraint.reproject(bm, u, initial=True)  # warns about the input's own violation
    u = bm.extend(u)
    if constraint is not None:
        residuals.append(constraint.reproject(bm, u))  # and removes the extension's interpolation error
    times = [0.0]
    energies = [op.energy(u)] if record_energy else []
    ly0 = np.empty_like(u)
    ly1 = np.empty_like(u)
    y1 = np.empty_like(u)
    y2 = np.empty_like(u)
    y_new = np.empty_like(u)
    if scheme == "rkl2":
        mu1, coeffs = _rkl2_coefficients(stages)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, desc=f"{flow.name} flow", unit="step")
    stop_reason = "time reached"
    start = _time.perf_counter()
    t = 0.0
    for k in range(n_steps):
        if scheme == "euler":
            op(u, ly0)
            stencils.axpby(1.0, u, step, ly0, y_new)
        else:
            op(u, ly0)
            stencils.axpby(1.0, u, mu1 * step, ly0, y1)
            y2[...] = u
            for mu, nu, mu_t, gamma_t in coeffs:
                op(y1, ly1)
                stencils.rkl2_combine(mu, nu, mu_t, gamma_t, step, y1, y2, u, ly1, ly0, y_new)
                y2, y1, y_new = y1, y_new, y2
            y_new, y1 = y1, y_new
        if constraint is not None:
            residuals.append(constraint.reproject(bm, y_new))
        if not np.all(np.isfinite(y_new)):
            raise FloatingPointError(
                f"regularize: the {flow.name} flow became unstable at t={t:.3g} (step {k + 1}, dt={step:.3g}); "
                "use a smaller dt")
        change = float(np.max(np.abs(y_new - u))) / step if steady_tol is not None else np.inf
        u, y_new = y_new, u
        t = (k + 1) * step
        times.append(t)
        if record_energy:
            energies.append(op.energy(u))
        if bar is not None:
            bar.update(1)
        if callback is not None and callback(k + 1, t, u):
            stop_reason = "callback"
            break
        if steady_tol is not None and change < steady_tol:
            stop_reason = "steady state"
            break
    seconds = _time.perf_counter() - start
    if bar is not None:
        bar.close()
    final = u if constraint is not None else bm.extend(u)
    return FlowResult(u=final, times=np.asarray(times), energies=np.asarray(energies),
                      residuals=np.asarray(residuals), dt=step,
                      stages=stages, steps=len(times) - 1, stop_reason=stop_reason, seconds=seconds,
                      dt_euler=dt_euler, scheme=scheme, flow=flow.name, parameters=flow.parameters())
