"""Semi-implicit (lagged-diffusivity) steps for the stiff p-harmonic and TV flows.

The explicit stable step of the p-harmonic flows shrinks like ``epsilon^(2-p)`` (their
diffusion coefficient ``|Du|_eps^(p-2)`` reaches ``epsilon^(p-2)`` where the data are
flat). These steps freeze the compact stencil's face coefficients ``k`` at the current
(extrapolated) state (Vogel and Oman's lagged diffusivity) and integrate the frozen linear
closest-point operator ``A(k) u = K(k) E u - D(k) u`` (:mod:`cortexflow.kernels.implicit`)
implicitly: a first implicit Euler step,

    (I - dt A(k(u^n))) u^{n+1} = u^n,

then BDF2 steps with the coefficients of the extrapolated state ``2 u^n - u^{n-1}``,

    (I - 2/3 dt A(k*)) u^{n+1} = (4 u^n - u^{n-1}) / 3,

solved matrix-free by BiCGStab (the operator is not symmetric: the extension E is not)
with the Jacobi preconditioner ``(I + tau D)^-1``, channel by channel. Both are
unconditionally stable. Implicit Euler decreases the energy when solved exactly for
p <= 2 (``(s + eps^2)^(p/2)`` is concave in ``s = |Du|^2``: the frozen quadratic energy
majorises the true one) and, with a bounded extension, keeps the range (its weights are a
convex combination). BDF2 is second order but has neither guarantee: its weights
``4/3, -1/3`` overshoot at a sharp edge. Under the limiter a channel whose BDF2 step leaves the
input's range by more than the solver tolerance therefore takes the implicit Euler step
instead (an order switch where the solution is not smooth in time, as in
Hundsdorfer and Verwer's positivity-preserving BDF variants), so the range is kept by the
scheme and the limiter's clip removes solver residue only. With the limiter the bounded
extension's clip at the lagged state is frozen into the right-hand side, so the solve
stays linear. A solve that does not reach its tolerance raises :class:`SolverError`
naming the flow, the step and the residual.
"""
from __future__ import annotations

import numpy as np

from ..kernels import implicit

__all__ = ["LaggedDiffusivity", "SolverError", "DEFAULT_TOLERANCE", "DEFAULT_MAX_ITERATIONS"]

DEFAULT_TOLERANCE = 1e-4
DEFAULT_MAX_ITERATIONS = 300


class SolverError(FloatingPointError):
    """A semi-implicit step whose linear solve did not converge."""


def _dots(a, b):
    # Per-channel inner products without BLAS (see ClosestPointOperator.spectral_radius); numpy's
    # pairwise sums are deterministic, so results are bit-identical across processes.
    return np.sum(a * b, axis=0)


class LaggedDiffusivity:
    """Implicit Euler and BDF2 steps of a compact-stencil p-harmonic flow with lagged coefficients.

    Parameters
    ----------
    op : ClosestPointOperator
        The flow's operator (its workspace and, with a limiter, its bounded extension are used).
    tol : float
        Relative residual ``|b - A x| / |b|`` per channel that ends a solve.
    max_iterations : int
        BiCGStab iterations (two operator applications each) before :class:`SolverError`.
    """

    def __init__(self, op, tol: float = DEFAULT_TOLERANCE, max_iterations: int = DEFAULT_MAX_ITERATIONS):
        if getattr(op.flow, "stencil", None) != "compact":
            raise ValueError(f"regularize: scheme='semi-implicit' needs a flow on the compact stencil "
                             f"(PHarmonic(p, epsilon, stencil='compact'), TotalVariation()), got {op.flow!r}")
        self.op, self.tol, self.max_iterations = op, float(tol), int(max_iterations)
        domain = op.domain
        self.nbr = domain.neighbors
        self.inv_h2 = 1.0 / np.asarray(domain.spacing, dtype=float) ** 2
        shape = op.work.extended.shape
        self.k = np.zeros((len(domain), len(domain.spacing), shape[1]))  # a coefficient per face and channel
        self.diag = np.empty(shape)
        self.ext = np.empty(shape)
        self.av = np.empty(shape)

    def _apply(self, x, tau, out):
        """out = (I - tau A(k)) x, with the plain extension (the bounded one's clip is frozen in b)."""
        self.op.domain.extend(x, self.ext)
        implicit.frozen_operator(self.ext, x, self.nbr, self.inv_h2, self.k, self.av)
        np.subtract(x, tau * self.av, out=out)
        return out

    def solve(self, lagged, b, tau: float, guess, step: int):
        """x with ``(I - tau A(k(lagged))) x = b`` (b is modified), from ``guess``; returns (x, iterations)."""
        op = self.op
        w = op.extend(lagged, op.work.extended)
        self.k[...] = op.flow.face_coefficients(op.domain, w, op.work)
        implicit.frozen_diagonal(self.nbr, self.inv_h2, self.k, self.diag)
        if op.bounded:
            # the clip of the bounded extension at the lagged state, frozen for the step: E_b(u*) - E(u*)
            clip = w - op.domain.extend(lagged, self.ext)
            implicit.frozen_operator(clip, np.zeros_like(b), self.nbr, self.inv_h2, self.k, self.av)
            b += tau * self.av
        x = guess.copy()
        return x, self._bicgstab(b, x, tau, 1.0 / (1.0 + tau * self.diag), step)

    def euler(self, u, dt: float, step: int):
        """The implicit Euler step from u."""
        return self.solve(u, u.copy(), dt, u, step)

    def bdf2(self, u, previous, dt: float, step: int):
        """The BDF2 step from u = u^n and previous = u^{n-1}."""
        return self.solve(2.0 * u - previous, (4.0 * u - previous) / 3.0, 2.0 * dt / 3.0, u, step)

    def _bicgstab(self, b, x, tau, precond, step):
        """Right-preconditioned BiCGStab, every channel its own scalars; x holds the guess and the result."""
        m = b.shape[1]
        r = b - self._apply(x, tau, np.empty_like(b))
        r_hat = r.copy()
        norm_b = np.sqrt(_dots(b, b))
        norm_b[norm_b == 0] = 1.0
        rho, alpha, omega = np.ones(m), np.ones(m), np.ones(m)
        v = np.zeros_like(b)
        p = np.zeros_like(b)
        t = np.empty_like(b)
        residual = np.sqrt(_dots(r, r)) / norm_b
        iterations = 0
        while np.any(residual > self.tol) and iterations < self.max_iterations:
            iterations += 1
            active = residual > self.tol  # converged channels keep their x
            rho_new = _dots(r_hat, r)
            if np.any(active & ((rho_new == 0) | (omega == 0))):
                break  # breakdown: reported below with the residual reached
            beta = np.where(active, rho_new * alpha / np.where(active, rho * omega, 1.0), 0.0)
            p = r + beta * (p - omega * v)
            p_hat = precond * p
            self._apply(p_hat, tau, v)
            rv = _dots(r_hat, v)
            alpha = np.where(active & (rv != 0), rho_new / np.where(rv != 0, rv, 1.0), 0.0)
            s = r - alpha * v
            s_hat = precond * s
            self._apply(s_hat, tau, t)
            tt = _dots(t, t)
            omega = np.where(active & (tt > 0), _dots(t, s) / np.where(tt > 0, tt, 1.0), 0.0)
            x += alpha * p_hat + omega * s_hat
            r = s - omega * t
            rho = np.where(active, rho_new, rho)
            residual = np.sqrt(_dots(r, r)) / norm_b
        if np.any(residual > self.tol) or not np.all(np.isfinite(residual)):
            worst = int(np.nanargmax(np.where(np.isfinite(residual), residual, np.inf)))
            raise SolverError(
                f"regularize: the semi-implicit step {step} of the {self.op.flow.name} flow did not converge: "
                f"relative residual {residual[worst]:.3g} (channel {worst}) after {iterations} BiCGStab iterations, "
                f"tolerance {self.tol:.3g}; use a smaller dt, a larger tolerance or more iterations")
        return iterations
