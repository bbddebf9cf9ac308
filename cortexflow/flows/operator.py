"""The stabilised closest-point operator of a flow on a domain, and its stable step.

The semi-discrete system is the embedded closest-point method of von Glehn,
Maerz and Macdonald (2014), written for any flow F:

    du/dt = F(E u) - c(x) (sum_d 2 / h_d^2) (u - E u),

where E is the domain's extension (cubic closest-point interpolation on a band,
the identity on a graph) and c(x) the flow's local diffusion coefficient (1 for
heat; it plays the role of the diagonal of the stabilised closest-point operator
of Macdonald and Ruuth). On M it is the flow itself; the penalty keeps off-manifold
values near their extension and makes the operator stable for large steps (the
plain F(E u) is not, see docs/math.md). Scaling it by the local coefficient matters
for edge-preserving flows: a uniform penalty at the stiffest coefficient would
smear edges through the repeated interpolation.
"""
from __future__ import annotations

import weakref

import numpy as np

from ..core.domain import Domain
from ..utils import check_type
from .models import Flow

__all__ = ["ClosestPointOperator", "Workspace", "POWER_ITERATIONS"]

# The power iteration approaches rho from below: after 20 iterations it is within a few percent
# of its converged value (tests/test_core_errors.py checks 8% on sphere and circle bands); the
# integrators' safety factor on the Euler limit covers that as well as the usual margin.
POWER_ITERATIONS = 20

# Spectral-radius estimates per domain (they depend on its geometry and the stencil alone).
_RADII: "weakref.WeakKeyDictionary[Domain, dict]" = weakref.WeakKeyDictionary()


class Workspace:
    """Scratch arrays for one (domain, flow, channel count): allocated once per run.

    The fused kernels keep their gradients and fluxes in per-block buffers: nothing of
    size (N, n, m).
    """

    def __init__(self, domain: Domain, m: int):
        N = len(domain)
        self.density = np.zeros(N)
        self.extended = np.zeros((N, m))
        self.scratch = None  # the fused kernels' per-thread blocks, sized by the flow
        self.faces = None  # the compact stencil's face coefficients (N, n, m), when a flow uses it
        self.gradients = None  # and the nodes' central gradients they are made of (N, n, m)


class ClosestPointOperator:
    """u -> F(E u) - penalty c(x) (u - E u) for one flow on one domain, m channels.

    With a value constraint, the velocity is projected onto the tangent space
    of the target manifold at u (gradient projection, paper eqs. 18, 20). With a
    ``limiter`` (the maximum-principle limiter, :class:`.limiter.RangeLimiter`) E is the
    bounded extension: every value inside the range of the nodes it is interpolated from.
    """

    def __init__(self, domain: Domain, flow: Flow, m: int, constraint=None, limiter=None):
        check_type("domain", domain, Domain, "a Domain (BandedManifold, GraphDomain, ...)", "regularize")
        check_type("flow", flow, Flow, "a Flow (Heat(), Beltrami(beta), ...)", "regularize")
        flow = flow.for_domain(domain)
        if flow.hops == 1 and not domain.closest_point_laplacian:
            raise ValueError(f"{flow!r} is the closest-point Laplacian of implicit domains; on {domain.name} "
                             "use Isotropic() (or PHarmonic(2)) for isotropic diffusion")
        if getattr(flow, "stencil", None) == "compact" and not domain.closest_point_laplacian:
            raise ValueError(f"{flow!r}: the compact stencil needs the closest-point extension of implicit domains; "
                             f"on {domain.name} use stencil='projected'")
        domain.active(flow.hops)  # stencil closure check, with a clear error
        flow.check_channels(m)
        if flow.joint and constraint is not None:
            raise ValueError(f"{flow!r} is a joint flow (equivariant under mixing of its channels); a value "
                             "constraint breaks that equivariance: run the channels frame by frame to constrain them")
        self.domain, self.flow, self.constraint, self.limiter = domain, flow, constraint, limiter
        self.bounded = limiter is not None
        #: keep the plain extension of the last energy's data for :meth:`plain_extension` (an integrator that
        #: extends the data each step sets it: the run takes the energy of a step's result just before)
        self.remember_extensions = False
        self._remembered = None  # (u, E u) of the last energy, when remembered
        self.work = Workspace(domain, m)
        self.penalty = float(np.sum(2.0 / np.asarray(domain.spacing, dtype=float) ** 2))

    def extend(self, u, out=None):
        """E u, bounded if the operator is (the limiter's extension)."""
        if self.bounded:
            return self.domain.extend(u, out, bounded=True)
        return self.domain.extend(u, out)

    def __call__(self, u, out):
        w = self.extend(u, self.work.extended)
        self.flow.penalized_velocity(self.domain, u, w, self.work, self.penalty, out)
        if self.constraint is not None:
            self.constraint.project_velocity(self.domain, u, out)
        return out

    def plain_extension(self, u):
        """E u, not bounded: the last energy's if it was of the same data (:attr:`remember_extensions`;
        then read-only)."""
        remembered = self._remembered
        if remembered is not None and np.array_equal(remembered[0], u):
            return remembered[1]
        return self.domain.extend(u)

    def energy(self, u) -> float:
        w = self.work.extended
        if self.remember_extensions:
            plain = self.domain.extend(u)  # a fresh array: the integrator may still hold the last one
            plain.setflags(write=False)
            remembered = self._remembered
            data = remembered[0] if remembered is not None and remembered[0].shape == u.shape else np.empty_like(u)
            np.copyto(data, u)
            self._remembered = (data, plain)
            w[...] = plain
            if self.bounded:
                self.domain.bound(u, w)
        else:
            self.extend(u, w)
        return self.domain.integrate(self.flow.energy_density(self.domain, w, self.work))

    def spectral_radius(self, iterations: int = POWER_ITERATIONS, seed: int = 0) -> float:
        """Estimate of the largest |eigenvalue| of the linear(ised) operator, by power iteration.

        For nonlinear flows the iteration runs on the linear flow of the same stencil
        (:meth:`Flow.linearised`: isotropic diffusion for the face fluxes, heat for the
        compact stencil) and the flow's stiffness bound scales the result. The estimate is
        remembered per domain and stencil (it depends on the geometry alone).
        """
        domain = self.domain
        linear_flow = self.flow.linearised()
        key = (repr(linear_flow), float(domain.tag_min_dot), int(iterations), int(seed))
        memo = _RADII.setdefault(domain, {})
        if key not in memo:
            # One channel, no value constraint, unbounded extension: the linear flow of the same stencil.
            linear = ClosestPointOperator(domain, linear_flow, 1)
            rng = np.random.default_rng(seed)
            x = rng.standard_normal((len(domain), 1))
            y = np.empty_like(x)
            estimate = 0.0
            for _ in range(iterations):
                # Norms without BLAS: BLAS threads spinning next to the kernels' OpenMP threads
                # slow both down by an order of magnitude on a small machine.
                x /= np.sqrt(np.sum(x * x))
                linear(x, y)
                estimate = float(np.sqrt(np.sum(y * y)))
                x, y = y, x
            memo[key] = estimate
        return memo[key] * self.flow.stiffness()
