"""Semi-implicit (lagged-diffusivity) steps for the stiff p-harmonic and TV flows.

The explicit stable step of the p-harmonic flows shrinks like ``epsilon^(2-p)`` (their
diffusion coefficient ``|Du|_eps^(p-2)`` reaches ``epsilon^(p-2)`` where the data are
flat). These steps freeze the compact stencil's face coefficients ``k`` at the current
(extrapolated) state (Vogel and Oman's lagged diffusivity) and integrate the frozen linear
closest-point operator ``A(k) u = K(k) E u - D(k) u`` (:mod:`cortexflow.kernels.implicit`; at the
contacts of two banks with the rows of :mod:`cortexflow.flows.contacts`, frozen the same way)
implicitly: a first implicit Euler step,

    (I - dt A(k(u^n))) u^{n+1} = u^n,

then BDF2 steps with the coefficients of the extrapolated state ``2 u^n - u^{n-1}``,

    (I - 2/3 dt A(k*)) u^{n+1} = (4 u^n - u^{n-1}) / 3,

solved matrix-free by a Krylov method (the operator is not symmetric: the extension E is not;
below), channel by channel, from the extrapolation ``2 u^n - u^{n-1}``, until the residual is ``tol``
times that of taking no step (``x = u^n``): the error bound is on the step's change, so it does
not depend on the data's offset (relative to ``|b|`` it did: data far from zero then stopped
at the extrapolation without one iteration). With ``Dt = I + tau D`` and ``M = I + tau (D - K)``
the system is exactly

    I - tau A = Dt (I - E) + M E,

so on data constant along the normals (``E x = x``) it is ``M``, the graph Laplacian of the face
coefficients on the band (a symmetric M-matrix whose contrast, ``epsilon^(p-2)`` on flat data
against O(1) at edges, a diagonal does not absorb), and on what E removes it is the diagonal ``Dt``.
The Krylov method iterates on the extended unknown ``y = E x``: the system is ``Dt x = b + tau K y``, so

    B y = y - E Dt^-1 tau K y = E Dt^-1 b,    x = Dt^-1 (b + tau K y),

exactly (each product with B costs one extension, as one with ``I - tau A`` does), and the
residual of x in the system above is ``tau K`` times B's, on which the tolerance is tested. On
data constant along the normals B is ``Dt^-1 M``; on what E removes it is the identity. One of
two preconditioners: ``preconditioner="jacobi"``, none beyond the ``Dt^-1`` that B holds (the
Jacobi-scaled system), or ``"multigrid"`` (the default), which treats each part with its own
inverse:

    P^-1 z = z + E_1 (V Dt z - z),

where E_1 is the band's multilinear extension (second order, an eighth of the cubic's reads; a
preconditioner need not be E itself: on fsaverage5 it takes E's iterations to within one, at
epsilon 1e-4 on a flat third of the unit sphere a sixth more; docs/benchmarks.md), V is one
V-cycle of aggregation multigrid on ``M`` (with every face of the band, also those of the axes
that the operator's rows drop at contacts): the aggregates are the band's 2^n blocks of nodes,
level by level (a geometric hierarchy, built once per band), the coarse matrices the
Galerkin products, one red-black Gauss-Seidel sweep forward before and one backward after, SuperLU on the
coarsest level. Multigrid of ``M`` alone (E replaced by the identity) gained little: the Krylov
vectors vary along the normals, where ``M`` is nearly the identity and the system is ``Dt``. The
same preconditioner on the system in x, ``P^-1 z = Dt^-1 z + E (V z - Dt^-1 z)``, took a fifth to
three quarters more iterations (docs/benchmarks.md, docs/math.md).
The Krylov method goes with the preconditioner. With multigrid a solve takes a few iterations, and
right-preconditioned GMRES (Saad and Schultz), restarted every :data:`RESTART` iterations, needs
about 0.75 times BiCGStab's operator products for them (one product and one preconditioner per
iteration, against two of each): its residual is the smallest over the Krylov space, and the
residual's direction, kept by one Givens rotation per iteration, gives the test on the system in x
without an extension (skipped while the estimate is :data:`FAR` tolerances away). With Jacobi a
solve takes hundreds of iterations, on which a short restarted basis stalls (tried on the flat
third of the unit sphere: more products than BiCGStab's), so Jacobi keeps BiCGStab's short
recurrence.
Both schemes are unconditionally stable. Implicit Euler decreases the energy when solved exactly for
p <= 2 (``(s + eps^2)^(p/2)`` is concave in ``s = |Du|^2``: the frozen quadratic energy
majorises the true one) and, with a bounded extension, keeps the range (its weights are a
convex combination). BDF2 is second order but has neither guarantee: its weights
``4/3, -1/3`` overshoot at a sharp edge. Under the limiter a channel whose BDF2 step leaves the
input's range by more than ``integrators.OVERSHOOT`` (after the step's system is solved again to
``integrators.REFINE`` times the tolerance: near a smooth field's extrema the residue a solve may
leave can exceed OVERSHOOT) therefore takes the implicit Euler step instead (an order switch
where the solution is not smooth in time, as in Hundsdorfer and
Verwer's positivity-preserving BDF variants; no linear multistep method of order above one is
unconditionally positive, Bolley and Crouzeix's bound), and then implicit Euler for 1, 2, 4, ...
steps, doubling at every overshoot in a row, before it tries BDF2 again: an edge that keeps
making BDF2 overshoot (TV keeps edges) wastes a solve at steps 2, 4, 7, 12, ... instead of
solving every step twice, and a transient overshoot (the first steps from a jump) costs
little of the second order. So the range is kept by the scheme, and the limiter's clip removes
solver residue and what the frozen bounded extension leaves (below). With the limiter the bounded
extension's clip at the lagged state is frozen into the right-hand side, so the solve stays
linear, and implicit Euler is positive only up to that frozen correction. A solve that does not
reach its tolerance raises :class:`SolverError` naming the flow, the step and the residual.
"""
from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solve_triangular

from ..kernels import implicit, multigrid, vectors
from .contacts import contact_closure, contact_links

__all__ = ["LaggedDiffusivity", "SolverError", "DEFAULT_TOLERANCE", "DEFAULT_MAX_ITERATIONS", "DEFAULT_PRECONDITIONER",
           "PRECONDITIONERS", "Hierarchy", "VCycle"]

DEFAULT_TOLERANCE = 1e-2
DEFAULT_MAX_ITERATIONS = 300
DEFAULT_PRECONDITIONER = "multigrid"
#: GMRES's restart: the most Arnoldi vectors kept per channel (each a band vector: memory)
RESTART = 10
#: GMRES skips the test on the system in x while its estimate is this many tolerances away
FAR = 4.0
#: the solves' preconditioners (``regularize(preconditioner=...)``), each with its Krylov method
PRECONDITIONERS = ("jacobi", "multigrid")
#: the multigrid hierarchy stops coarsening at this many nodes (solved there by SuperLU)
COARSEST = 1000
_HIERARCHIES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


class SolverError(FloatingPointError):
    """A semi-implicit step whose linear solve did not converge."""


def _dots(a, b):
    """Per-channel inner products without BLAS (see ClosestPointOperator.spectral_radius), summed in
    a fixed order (:func:`.kernels.vectors.dots`): the same bits whatever the threads and whether a
    channel is solved alone or with others."""
    return vectors.dots(a, b, np.empty(a.shape[1]))


class LaggedDiffusivity:
    """Implicit Euler and BDF2 steps of a compact-stencil p-harmonic flow with lagged coefficients.

    Parameters
    ----------
    op : ClosestPointOperator
        The flow's operator (its workspace and, with a limiter, its bounded extension are used).
    tol : float
        Residual per channel that ends a solve, relative to the residual of taking no step.
    max_iterations : int
        Krylov iterations before :class:`SolverError`: GMRES's (one operator product each) with
        multigrid, BiCGStab's (two each) with Jacobi (:attr:`products_per_iteration`).
    preconditioner : {"jacobi", "multigrid"}
        The preconditioner (above), and with it the Krylov method.
    """

    def __init__(self, op, tol: float = DEFAULT_TOLERANCE, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                 preconditioner: str = DEFAULT_PRECONDITIONER):
        if getattr(op.flow, "stencil", None) != "compact":
            raise ValueError(f"regularize: scheme='semi-implicit' needs a flow on the compact stencil "
                             f"(PHarmonic(p, epsilon, stencil='compact'), TotalVariation()), got {op.flow!r}")
        if preconditioner not in PRECONDITIONERS:
            raise ValueError(f"regularize: preconditioner must be one of {', '.join(PRECONDITIONERS)}; "
                             f"got {preconditioner!r}")
        self.op, self.tol, self.max_iterations = op, float(tol), int(max_iterations)
        self.preconditioner = preconditioner
        # multigrid's few iterations fit a short GMRES basis, where it needs fewer products than
        # BiCGStab; Jacobi's hundreds need BiCGStab's short recurrence (restarted GMRES stagnates)
        multigrid_solve = preconditioner == "multigrid"
        self._krylov = self._gmres if multigrid_solve else self._bicgstab
        self.krylov, self.products_per_iteration = ("GMRES", 1) if multigrid_solve else ("BiCGStab", 2)
        domain = op.domain
        self.nbr = domain.neighbors
        self.links = contact_links(domain)
        self.closure = contact_closure(domain, diagonals=True)  # the tangent-plane rows between two banks
        self.k_closure = None
        self.inv_h2 = 1.0 / np.asarray(domain.spacing, dtype=float) ** 2
        shape = op.work.extended.shape
        self.k = np.zeros((len(domain), len(domain.spacing), shape[1]))  # a coefficient per face and channel
        self.diag = np.empty(shape)
        self.ext = np.empty(shape)
        self._cycles = [None] * shape[1]  # a multigrid V-cycle per channel
        # the preconditioner's cycled columns and one channel's right-hand side and cycle, reused: fresh
        # arrays of this size cost their page faults at every application
        self._cycled = (np.empty(shape), np.empty(shape[0]), np.empty(shape[0])) if multigrid_solve else None

    def _apply(self, x, extended, tau, out):
        """out = (I - tau A(k)) x from ``extended = E x``, the plain extension (the bounded one's clip is
        frozen in b); A(k) is the frozen operator, with its tangent-plane rows between two banks."""
        implicit.frozen_operator(extended, x, self.nbr, self.links, self.inv_h2, self.k, out)
        if self.closure is not None:
            self.closure.frozen_rows(extended, x, self.k_closure, out)
        np.subtract(x, tau * out, out=out)
        return out

    def _symmetric_part(self, tau, j):
        """``I + tau (D - K)`` of channel j in CSR: the system with the extension replaced by the identity."""
        n, dim = len(self.nbr), len(self.inv_h2)
        # fresh arrays, which the V-cycle keeps (views, no copies: a band-wide matrix per channel is enough)
        width = n * (2 * dim + 1)
        indptr, indices, data = np.empty(n + 1, np.int32), np.empty(width, np.int32), np.empty(width)
        nnz = implicit.frozen_matrix(self.nbr, self.inv_h2, self.k, j, tau, indptr, indices, data)
        return sp.csr_matrix((data[:nnz], indices[:nnz], indptr), shape=(n, n))

    def _setup(self, tau, channels, step):
        """The preconditioner of the frozen system: Jacobi's diagonal, or a hierarchy per channel solved."""
        implicit.frozen_diagonal(self.nbr, self.links, self.inv_h2, self.k, self.diag)
        if self.closure is not None:
            self.diag[self.closure.nodes] = self.closure.diagonal(self.k_closure)
        self.diag *= tau
        self.diag += 1.0
        if self.preconditioner == "multigrid":
            hierarchy = _hierarchy(self.op.domain)
            for j in np.flatnonzero(channels):
                try:
                    self._cycles[j] = VCycle(self._symmetric_part(tau[j], j), hierarchy)
                except RuntimeError as error:  # SuperLU: a coarsest matrix singular in floating point
                    raise SolverError(
                        f"regularize: the semi-implicit step {step} of the {self.op.flow.name} flow: the multigrid "
                        f"hierarchy of channel {j} cannot be factored ({error}); face coefficients up to "
                        f"{np.max(self.k[..., j]):.3g}: use a larger epsilon or preconditioner='jacobi'") from error

    def solve(self, lagged, b, tau, guess, current, extended, step: int, channels=None):
        """x with ``(I - tau A(k(lagged))) x = b`` (b is modified), from ``guess``; returns (x, iterations).

        The residual is measured relative to that of ``current`` (u^n, no step): the tolerance bounds
        the error of the step's change, whatever the data's offset.

        ``tau`` is a number or one per channel (channels of one solve may take different orders);
        ``channels`` (a mask) limits the solve to those channels, the others keep ``guess``;
        ``extended``: the plain extensions (E lagged, E guess, E current), not modified."""
        op = self.op
        domain = op.domain
        tau = np.ascontiguousarray(np.broadcast_to(np.asarray(tau, dtype=float), (b.shape[1],)))
        plain, guess_extended, current_extended = extended
        w = op.work.extended
        w[...] = plain
        if op.bounded:
            domain.bound(lagged, w)
        self.k[...] = op.flow.face_coefficients(domain, w, op.work)
        if self.closure is not None:
            self.k_closure = self.closure.face_coefficients(w, float(op.flow.p), float(op.flow.epsilon))
        if op.bounded:
            # the clip of the bounded extension at the lagged state, frozen for the step: E_b(u*) - E(u*)
            clip = w - plain
            b += self._coupling(clip, tau, np.empty_like(clip))
        y = guess_extended.copy()  # the first extended unknown
        active = np.ones(b.shape[1], bool) if channels is None else np.asarray(channels, bool)
        self._setup(tau, active, step)
        self._system = (b, tau, current_extended)
        x = guess.copy()
        iterations, residual = self._krylov(b, x, y, current, current_extended, tau, active, self.tol)
        if np.any(residual > self.tol) or not np.all(np.isfinite(residual)):
            worst = int(np.nanargmax(np.where(np.isfinite(residual), residual, np.inf)))
            raise SolverError(
                f"regularize: the semi-implicit step {step} of the {self.op.flow.name} flow did not converge: "
                f"relative residual {residual[worst]:.3g} (to that of no step; channel {worst}) after {iterations} "
                f"{self.krylov} iterations, tolerance {self.tol:.3g}; use a "
                f"smaller dt, a larger tolerance or more iterations")
        return x, iterations

    def refine(self, x, current, channels, factor: float):
        """Solve the last solve's system again for ``channels``, from ``x`` (modified), to ``factor`` times
        the tolerance; a channel that does not get there keeps its ``x``. Returns the iterations."""
        b, tau, current_extended = self._system
        start = x.copy()
        y = self.op.domain.extend(x)
        iterations, residual = self._krylov(b, x, y, current, current_extended, tau, np.asarray(channels, bool),
                                            self.tol * factor)
        missed = ~(residual <= self.tol * factor)
        x[:, missed] = start[:, missed]
        return iterations

    def step(self, u, previous, dt: float, euler, step: int, channels=None, extended=None, ratio: float = 1.0):
        """One step of ``dt`` from ``u = u^n``: implicit Euler for the channels in the mask ``euler``, BDF2
        with ``previous = u^{n-1}`` for the others (``previous=None``: implicit Euler throughout), ``ratio``
        = dt over the previous step (variable-step BDF2, below). The solve starts from the extrapolation
        ``u^n + ratio (u^n - u^{n-1})`` (from u on a first step); returns (x, iterations).

        With ``w = ratio`` the BDF2 step is ``x - tau A(k*) x = ((1 + w)^2 u^n - w^2 u^{n-1}) / (1 + 2 w)``,
        ``tau = dt (1 + w) / (1 + 2 w)`` (``(4 u^n - u^{n-1}) / 3`` and ``2 dt / 3`` at w = 1, to the bit).

        ``extended``: the plain extensions (E u^n, E u^{n-1} or None), if the caller keeps them from step
        to step (not modified): E is linear, so the extrapolation's and the lagged state's extensions are
        their combinations, and the step takes no extension of its own besides its solve's."""
        Eu, Eprevious = (self.op.domain.extend(u), None if previous is None else self.op.domain.extend(previous)) \
            if extended is None else extended
        if previous is None:
            return self.solve(u, u.copy(), dt, u, u, (Eu, Eu, Eu), step, channels)
        w = float(ratio)
        extrapolated = (1.0 + w) * u - w * previous
        Eextrapolated = (1.0 + w) * Eu - w * Eprevious
        euler = np.asarray(euler, bool)
        # Euler's coefficients at u^n: its energy bound needs them there
        lagged, Elagged = (np.where(euler, u, extrapolated), np.where(euler, Eu, Eextrapolated)) if np.any(euler) \
            else (extrapolated, Eextrapolated)
        b = np.where(euler, u, ((1.0 + w) ** 2 * u - w * w * previous) / (1.0 + 2.0 * w))
        return self.solve(lagged, b, np.where(euler, dt, dt * (1.0 + w) / (1.0 + 2.0 * w)), extrapolated, u,
                          (Elagged, Eextrapolated, Eu), step, channels)

    def _coupling(self, y, tau, out):
        """out = tau K y: the frozen operator's neighbour part (out must not be y)."""
        implicit.frozen_coupling(y, self.nbr, self.links, self.inv_h2, self.k, tau, out)
        if self.closure is not None:
            self.closure.coupling(y, self.k_closure, tau, out)
        return out

    def _matvec(self, y, tau, out):
        """out = B y = y - E Dt^-1 tau K y, the system on the extended unknown y = E x."""
        np.divide(self._coupling(y, tau, out), self.diag, out=out)
        self.op.domain.extend(out, self.ext)
        np.subtract(y, self.ext, out=out)
        return out

    def _precondition(self, z, active, out):
        """out = the preconditioner applied to z: z itself (Jacobi: B already holds Dt^-1), or
        ``z + E_1 (V Dt z - z)`` (E_1 the domain's multilinear extension); only the active channels'
        columns (0 elsewhere: their updates are off)."""
        if self.preconditioner == "jacobi":
            out[...] = z
        else:
            cycled, rhs, result = self._cycled
            cycled[:, ~active] = 0.0
            for j in np.flatnonzero(active):
                np.multiply(self.diag[:, j], z[:, j], out=rhs)
                np.subtract(self._cycles[j](rhs, result), z[:, j], out=cycled[:, j])
            np.add(z, self.op.domain.extend_multilinear(cycled, self.ext), out=out)
        out[:, ~active] = 0.0
        return out

    def _residual(self, r, tau, channels, scale, work):
        """Each channel's residual of the system in x, ``tau K r`` for the residual r of B (below),
        relative to ``scale`` (0 for the channels not solved)."""
        self._coupling(r, tau, work)
        return np.where(channels, np.sqrt(_dots(work, work)) / scale, 0.0)

    def _bicgstab(self, b, x, y, current, current_extended, tau, channels, tol):
        """Right-preconditioned BiCGStab, every channel its own scalars; x holds the guess and the result
        (of the ``channels`` solved; the others are left), y the guess's extension (modified), until the
        relative residual is ``tol`` or the iterations run out. Returns the iterations and each channel's
        relative residual (0 if not solved).

        It solves for y = E x: with ``Dt x = b + tau K E x``, ``B y = y - E Dt^-1 tau K y = E Dt^-1 b``
        (one extension per product, as ``I - tau A``), then ``x = Dt^-1 (b + tau K y)``. The residual of
        x in ``(I - tau A) x = b`` is then ``tau K`` times B's residual, so the stopping test is on the
        system in x, as if it were solved directly."""
        m = b.shape[1]
        t = np.empty_like(b)  # a work vector
        scale = self._no_step_scale(b, current, current_extended, tau, t)
        r = self._extended_residual(b, y, tau, t)
        r_hat = r.copy()
        rho, alpha, omega = np.ones(m), np.ones(m), np.ones(m)
        v = np.zeros_like(b)
        p = np.zeros_like(b)
        p_hat, s_hat = np.empty_like(b), np.empty_like(b)
        residual = self._residual(r, tau, channels, scale, t)
        iterations = 0
        while np.any(residual > tol) and iterations < self.max_iterations:
            iterations += 1
            active = residual > tol  # converged channels keep their x
            rho_new = _dots(r_hat, r)
            if np.any(active & ((rho_new == 0) | (omega == 0))):
                break  # breakdown: reported below with the residual reached
            beta = np.where(active, rho_new * alpha / np.where(active, rho * omega, 1.0), 0.0)
            p = r + beta * (p - omega * v)
            self._precondition(p, active, p_hat)
            self._matvec(p_hat, tau, v)
            rv = _dots(r_hat, v)
            alpha = np.where(active & (rv != 0), rho_new / np.where(rv != 0, rv, 1.0), 0.0)
            s = r - alpha * v
            self._precondition(s, active, s_hat)
            self._matvec(s_hat, tau, t)
            tt = _dots(t, t)
            omega = np.where(active & (tt > 0), _dots(t, s) / np.where(tt > 0, tt, 1.0), 0.0)
            y += alpha * p_hat + omega * s_hat
            r = s - omega * t
            rho = np.where(active, rho_new, rho)
            residual = self._residual(r, tau, channels, scale, t)
        solved = self._solution(b, y, tau, t)
        x[:, channels] = solved[:, channels]
        return iterations, residual

    def _gmres(self, b, x, y, current, current_extended, tau, channels, tol):
        """Right-preconditioned GMRES restarted every :data:`RESTART` iterations, every channel its own
        Arnoldi basis; x holds the guess and the result (of the ``channels`` solved; the others are left),
        y the guess's extension (modified), until the relative residual is ``tol`` or the iterations run
        out. Returns the iterations and each channel's relative residual (0 if not solved).

        It solves for y = E x: with ``Dt x = b + tau K E x``, ``B y = y - E Dt^-1 tau K y = E Dt^-1 b``
        (one extension per product, as ``I - tau A``), then ``x = Dt^-1 (b + tau K y)``. The residual of
        x in ``(I - tau A) x = b`` is then ``tau K`` times B's residual, so the stopping test is on the
        system in x, as if it were solved directly. An iteration is one product and one preconditioner
        application (BiCGStab's take two of each, and about 1.3 times GMRES's products in all)."""
        t = np.empty_like(b)  # a work vector
        scale = self._no_step_scale(b, current, current_extended, tau, t)
        iterations = 0
        while True:  # a (re)start from B's residual at y
            r = self._extended_residual(b, y, tau, t)
            residual = self._residual(r, tau, channels, scale, t)
            active = residual > tol  # converged channels keep their x
            if not np.any(active) or iterations >= self.max_iterations:
                break
            cycle, reached, correction = self._arnoldi(r, residual, tau, channels, active, scale, tol, t,
                                                       min(RESTART, self.max_iterations - iterations))
            iterations += cycle
            residual = np.where(active, reached, residual)
            y += self._precondition(correction, active, correction)
            if np.all(residual <= tol):
                break
        solved = self._solution(b, y, tau, t)
        x[:, channels] = solved[:, channels]
        return iterations, residual

    def _arnoldi(self, r, start, tau, channels, active, scale, tol, work, size):
        """One GMRES cycle of at most ``size`` iterations from B's residual r (overwritten: the first basis
        vector), whose relative residual in x is ``start``, for the ``active`` channels. Returns the
        iterations, each channel's relative residual and the combination of the basis vectors whose
        preconditioned image is y's correction.

        The Hessenberg columns are turned triangular by Givens rotations as they come (Saad and Schultz),
        so ``|g[j+1]|`` is B's residual norm after j + 1 iterations, and B's residual is ``g[j+1]`` times
        the unit vector ``direction`` (``V Q^T e_{j+1}``, updated by one rotation per iteration): the test
        on the system in x, ``tau K`` of it, costs one coupling per iteration and no extension."""
        m = r.shape[1]
        beta = np.sqrt(_dots(r, r))
        r /= np.where(beta > 0, beta, 1.0)
        basis = [r]
        triangular = np.zeros((size + 1, size, m))  # the Hessenberg matrix, rotated column by column
        cosines, sines = np.ones((size, m)), np.zeros((size, m))
        g = np.zeros((size + 1, m))
        g[0] = beta
        direction = r.copy()
        z = np.empty_like(r)
        live = active.copy()
        used = np.zeros(m, int)  # the basis vectors of each channel's solution
        # ||tau K direction|| / scale at the last test; the direction starts as r / beta, tested at the restart
        factor = start / np.where(beta > 0, beta, 1.0)
        residual = np.zeros(m)
        for j in range(size):
            w = self._matvec(self._precondition(basis[j], live, z), tau, np.empty_like(r))
            h = triangular[:, j]
            for i in range(j + 1):  # modified Gram-Schmidt
                vectors.dots(w, basis[i], h[i])
                vectors.subtract_scaled(w, h[i], basis[i])
            h[j + 1] = np.sqrt(_dots(w, w))
            w /= np.where(h[j + 1] > 0, h[j + 1], 1.0)  # 0 where a channel is done (its z is 0)
            basis.append(w)
            for i in range(j):
                h[i], h[i + 1] = cosines[i] * h[i] + sines[i] * h[i + 1], cosines[i] * h[i + 1] - sines[i] * h[i]
            norm = np.hypot(h[j], h[j + 1])
            safe = np.where(norm > 0, norm, 1.0)
            cosines[j], sines[j] = np.where(norm > 0, h[j] / safe, 1.0), h[j + 1] / safe
            h[j], h[j + 1] = norm, 0.0
            g[j + 1], g[j] = -sines[j] * g[j], cosines[j] * g[j]
            direction *= -sines[j]
            vectors.subtract_scaled(direction, -cosines[j], w)
            # the test costs a coupling: skipped while the last tested ratio ||tau K direction|| / |direction|
            # predicts a residual of several tolerances (never at the cycle's last iteration)
            iterated = live.copy()
            reached = factor * np.abs(g[j + 1])
            if j == size - 1 or np.any(live & ~(reached > FAR * tol)):
                factor = np.where(live, self._residual(direction, tau, channels, scale, work), factor)
                reached = factor * np.abs(g[j + 1])
                live &= reached > tol
            used[iterated] = j + 1
            residual[iterated] = reached[iterated]
            if not np.any(live):
                break
        coefficients = np.zeros((int(used.max()), m))
        for channel in np.flatnonzero(used):
            n = used[channel]
            coefficients[:n, channel] = solve_triangular(triangular[:n, :n, channel], g[:n, channel])
        correction = coefficients[0] * basis[0]
        for i in range(1, len(coefficients)):
            vectors.subtract_scaled(correction, -coefficients[i], basis[i])
        return j + 1, residual, correction

    def _no_step_scale(self, b, current, current_extended, tau, work):
        """Each channel's residual of taking no step (x = ``current``, its extension given), the solves'
        scale (work is written)."""
        np.subtract(b, self._apply(current, current_extended, tau, work), out=work)
        # floored at rounding of b: on a constant channel (E reproduces constants to rounding) it is
        # rounding itself, and a tolerance relative to it could not be met
        scale = np.maximum(np.sqrt(_dots(work, work)), 1e-12 * np.sqrt(_dots(b, b)))
        scale[scale == 0] = 1.0
        return scale

    def _extended_residual(self, b, y, tau, work):
        """B's residual at y, ``E Dt^-1 b - B y = E x(y) - y``: one extension (work is written)."""
        r = self.op.domain.extend(self._solution(b, y, tau, work), np.empty_like(b))
        r -= y
        return r

    def _solution(self, b, y, tau, out):
        """out = x(y) = Dt^-1 (b + tau K y): the unknown x of an extended unknown y."""
        self._coupling(y, tau, out)
        out += b
        out /= self.diag
        return out


def _hierarchy(domain):
    """The band's multigrid :class:`Hierarchy` (cached per domain: it depends on the band alone)."""
    if domain not in _HIERARCHIES:
        _HIERARCHIES[domain] = Hierarchy(np.asarray(domain.band.index))
    return _HIERARCHIES[domain]


class Hierarchy:
    """The band's geometric aggregates, level by level, and the sparsity of their Galerkin products.

    ``blocks``: per level, each node's 2^n block on the level below and the blocks' count, until at
    most :data:`COARSEST` nodes. The coarse matrices ``P^T A P`` of the piecewise-constant
    prolongations P add every entry of A to its blocks' entry; which entry that is depends on A's
    sparsity alone, which is the band's faces at every step, so it is found once (the first A, or
    again for an A of another sparsity) and each product is then one ordered sum per level.
    ``members``: per level, each block's nodes in increasing order and where each block's start (the
    sums over a block, in row order, run block by block in parallel). ``colours``: per level, the
    nodes of even and then of odd index parity and the count of the even ones (the red-black sweeps;
    the band's 7-point stencils, and their Galerkin products, couple the two parities only).
    """

    def __init__(self, index):
        self.blocks = []
        self.members = []  # per level, each block's nodes in order (the order of the sums over a block)
        self.colours = []  # per level, the nodes of even then of odd index parity, and the count of the first
        while len(index) > COARSEST:
            odd = np.sum(index, axis=1) % 2 == 1
            self.colours.append((np.concatenate([np.flatnonzero(~odd), np.flatnonzero(odd)]).astype(np.int32),
                                 int(np.sum(~odd))))
            index, block = np.unique(index // 2, axis=0, return_inverse=True)
            block = block.reshape(-1).astype(np.int32)
            self.blocks.append((block, len(index)))
            starts = np.concatenate([[0], np.cumsum(np.bincount(block, minlength=len(index)))])
            self.members.append((np.argsort(block, kind="stable").astype(np.int32), starts))
        self._patterns = None  # (indptr, indices) of an A and, per level, each of its entries' coarse entry,
        # the coarse indptr and indices: one tuple, replaced whole (frames may run in threads)

    def _find_patterns(self, A):
        levels = []
        indptr, indices = A.indptr, A.indices
        for (block, count), (order, evens) in zip(self.blocks, self.colours):
            rows = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
            odd = np.zeros(len(indptr) - 1, bool)
            odd[order[evens:]] = True
            off = indices != rows
            if np.any(odd[rows[off]] == odd[indices[off]]):  # the sweeps' colours would race
                raise ValueError("multigrid: the matrix couples two nodes of the same index parity; the red-black "
                                 "Gauss-Seidel sweeps need the band's 7-point stencils")
            key = block[rows].astype(np.int64) * count + block[indices]
            keys, entry = np.unique(key, return_inverse=True)
            indptr = np.concatenate([[0], np.cumsum(np.bincount(keys // count, minlength=count))]).astype(np.int32)
            indices = (keys % count).astype(np.int32)
            levels.append((entry.reshape(-1).astype(np.int32), indptr, indices))
        return A.indptr.copy(), A.indices.copy(), levels

    def coarse_matrices(self, A):
        """[A, P1^T A P1, ...]: the Galerkin products level by level (each entry's sum in A's order)."""
        patterns = self._patterns
        if patterns is None or not (np.array_equal(A.indptr, patterns[0]) and np.array_equal(A.indices, patterns[1])):
            patterns = self._patterns = self._find_patterns(A)
        matrices = [A]
        for (_, count), (members, starts), (entry, indptr, indices) in zip(self.blocks, self.members, patterns[2]):
            data = np.empty(len(indices))
            multigrid.galerkin_sum(matrices[-1].indptr, matrices[-1].data, entry, members, starts, data)
            matrices.append(sp.csr_matrix((data, indices, indptr), shape=(count, count)))
        return matrices


class VCycle:
    """One V-cycle of aggregation multigrid for a symmetric M-matrix ``A`` (CSR), from zero.

    ``hierarchy``: the band's aggregates and Galerkin patterns (:class:`Hierarchy`). One
    red-black Gauss-Seidel sweep forward (the even nodes, then the odd) before and one backward after
    the coarse correction (the cycle is a symmetric operator); SuperLU on the coarsest level. The
    residual restricted after the forward sweep is the even rows' (the odd ones were just solved). The
    sweeps, restrictions and prolongations are parallel with bits that do not depend on the threads
    (:mod:`cortexflow.kernels.multigrid`).
    """

    def __init__(self, A, hierarchy):
        from scipy.sparse.linalg import splu

        self.hierarchy = hierarchy
        self.matrices = hierarchy.coarse_matrices(A)
        self.coarsest = splu(self.matrices[-1].tocsc())
        # the coarse levels' iterates and right-hand sides, reused: fresh ones cost their page faults
        self._coarse = [(np.empty(count), np.empty(count)) for _, count in hierarchy.blocks]
        # each level's residual after the forward sweep: zero on the colour swept last (its rows were
        # just solved, to rounding), so only the first colour's rows are computed and the rest stay zero
        self._residuals = [np.zeros(len(rows)) for rows, _ in hierarchy.colours]

    def __call__(self, b, out=None):
        """The cycle applied to b (N,), into ``out`` if given (contiguous, overwritten)."""
        x = np.empty(len(b)) if out is None else out
        return self._cycle(0, np.ascontiguousarray(b, dtype=float), x)

    def _cycle(self, level, b, x):
        hierarchy = self.hierarchy
        if level == len(hierarchy.blocks):
            x[:] = self.coarsest.solve(b)
            return x
        A = self.matrices[level]
        rows, split = hierarchy.colours[level]
        x[:] = 0.0
        multigrid.gauss_seidel(A.indptr, A.indices, A.data, x, b, rows, split, True, True)
        coarse_x, coarse = self._coarse[level]
        residual = self._residuals[level]
        multigrid.residual(A.indptr, A.indices, A.data, x, b, rows[:split], residual)  # the even rows, in order
        multigrid.block_sums(residual, *hierarchy.members[level], coarse)
        multigrid.prolong_add(x, self._cycle(level + 1, coarse, coarse_x), hierarchy.blocks[level][0])
        multigrid.gauss_seidel(A.indptr, A.indices, A.data, x, b, rows, split, False)
        return x
