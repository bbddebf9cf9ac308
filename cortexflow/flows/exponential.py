"""exp(t A) for the linear flows by a Chebyshev polynomial: long times in few evaluations.

For a linear flow (heat, isotropic) the closest-point operator A is a fixed matrix and the
flow's result is ``exp(t A) u0``. Its eigenvalues lie close to the negative real axis
(measured on the unit sphere at h = 0.25: all within |Im| <= 1.5% of the spectral radius,
the largest real part 0 for the constant mode), in [-rho, 0]. With ``X = 2 A / rho + I``,
whose spectrum is in [-1, 1], and ``a = t rho / 2``,

    exp(t A) = exp(-a) exp(a X) = I_0(a)e^-a + 2 sum_k I_k(a) e^-a T_k(X),

where ``I_k`` are modified Bessel functions and ``T_k`` Chebyshev polynomials, applied by
the three-term recurrence ``T_{k+1} = 2 X T_k - T_{k-1}`` (one operator evaluation per
term, four band arrays of memory). The coefficients fall like ``exp(-k^2 / 2a)``, so the
degree is about ``sqrt(2 a ln(1/tol))``: it grows like the square root of ``t rho``, where
explicit super-steps of bounded error grow like ``t rho`` (tested: heat for t = 8 on the
unit sphere at h = 0.1 takes fewer than half RKL2's evaluations; ``benchmarks/bench_stiff.py
--case linear`` compares them on the cortex). The interval's end
is the power-iteration estimate times 1.1 (the estimate approaches rho from below); an
eigenvalue left outside makes ``T_k`` grow exponentially, which is checked every 16 terms and
never returned. The grown term is then dominated by the eigenvectors outside the interval, so
one evaluation of A on it measures them: an eigenvalue with a positive real part (a growing
mode of the band, which no interval covers) is reported as an error; a negative one beyond the
estimate (20 power iterations can fall short by more than the margin, as on fsaverage5's left
pial surface at 1 mm: ``benchmarks/bench_stiff.py --case linear --spacing 1.0``) widens the
interval to 1.1 times it, and to at least 1.25 times the previous one (the grown term can hold
several eigenvectors), and the step is computed again, at most ``MAX_WIDENINGS`` times.
"""
from __future__ import annotations

import numpy as np
from scipy import special

from ..kernels.polynomial import chebyshev_step

__all__ = ["ChebyshevExponential", "chebyshev_coefficients", "SPECTRAL_MARGIN", "DEFAULT_TOLERANCE",
           "MAX_WIDENINGS"]

SPECTRAL_MARGIN = 1.1
#: retries of a step with a wider interval after the polynomial grew
MAX_WIDENINGS = 3
DEFAULT_TOLERANCE = 1e-10
# |T_k(X) v| stays below ~|v| for a real spectrum in [-1, 1]; the small imaginary parts let it grow
# by about 1e3 over 300 terms (sphere, measured); an eigenvalue outside the interval makes it explode.
GROWTH_LIMIT = 1e6


def chebyshev_coefficients(a: float, tol: float) -> np.ndarray:
    """Coefficients c_k of exp(a (x - 1)) = sum_k c_k T_k(x) on [-1, 1], truncated where the
    remaining ones sum below ``tol`` (their sum is the error bound on the spectrum)."""
    k = np.arange(0, int(a + 40 * np.sqrt(a + 1) + 40))
    c = special.ive(k, a)
    c[1:] *= 2.0
    tail = np.cumsum(c[::-1])[::-1]  # tail[j] = sum_{k >= j} c_k
    degree = int(np.argmax(tail < tol)) if np.any(tail < tol) else len(c)
    return c[:max(degree, 2)]


class ChebyshevExponential:
    """u -> exp(t A) u for a linear closest-point operator A with spectral radius <= rho.

    ``rho`` is the interval's end (the margin applied) and grows when a step finds an eigenvalue
    beyond it; ``evaluations`` and ``widenings`` count every attempt."""

    def __init__(self, op, rho: float, tol: float = DEFAULT_TOLERANCE, max_widenings: int = MAX_WIDENINGS):
        if not (np.isfinite(tol) and 0 < tol < 1):
            raise ValueError(f"regularize: the Chebyshev tolerance must be in (0, 1), got {tol}")
        self.op, self.rho, self.tol = op, SPECTRAL_MARGIN * float(rho), float(tol)
        self.max_widenings = int(max_widenings)
        self.evaluations = self.widenings = 0
        shape = op.work.extended.shape
        self.buffers = [np.empty(shape) for _ in range(3)]
        self.av = np.empty(shape)

    def degree(self, t: float) -> int:
        return len(chebyshev_coefficients(0.5 * t * self.rho, self.tol)) - 1

    def __call__(self, u, t: float, out, step: int):
        """Write exp(t A) u into ``out``; returns the number of operator evaluations (every attempt)."""
        spent = 0
        while True:
            grown, k, degree = self._polynomial(u, t, out)
            spent += k
            if grown is None:
                self.evaluations += spent
                return spent
            # the grown term is nearly an eigenvector outside the interval: one evaluation measures it
            v = grown / np.sqrt(np.sum(grown * grown, axis=0))
            self.op(v, self.av)
            spent += 1
            real = float(np.max(np.sum(v * self.av, axis=0)))
            magnitude = float(np.max(np.sqrt(np.sum(self.av * self.av, axis=0))))
            where = (f"regularize: the Chebyshev polynomial of the {self.op.flow.name} flow grew beyond "
                     f"{GROWTH_LIMIT:.0e} times the data at term {k} of {degree} (step {step}): the operator has ")
            if not (np.isfinite(real) and np.isfinite(magnitude)):
                raise FloatingPointError(where + f"eigenvalues outside [-{self.rho:.4g}, 0]; use scheme='rkl2'")
            if real >= 0.0:
                raise FloatingPointError(where + f"an eigenvalue with a positive real part (about {real:.3g}), a "
                                         f"growing mode no interval covers (see the level set's fold report); "
                                         f"use a finer spacing")
            if self.widenings >= self.max_widenings:
                raise FloatingPointError(where + f"eigenvalues outside [-{self.rho:.4g}, 0] after "
                                         f"{self.widenings} widenings; use scheme='rkl2'")
            self.widenings += 1
            self.rho = max(SPECTRAL_MARGIN * magnitude, 1.25 * self.rho)

    def _polynomial(self, u, t, out):
        """One attempt on the current interval: (None, evaluations, degree), or (the grown term, evaluations,
        degree) if T_k left the growth bound."""
        c = chebyshev_coefficients(0.5 * t * self.rho, self.tol)
        scale = 2.0 / self.rho
        t_km1, t_k, t_next = self.buffers
        t_km1[...] = u
        out[...] = c[0] * u
        self.op(u, self.av)
        np.add(u, scale * self.av, out=t_k)  # T_1 = X u
        out += c[1] * t_k
        bound = GROWTH_LIMIT * max(float(np.max(np.abs(u))), 1e-300)
        for k in range(2, len(c)):
            self.op(t_k, self.av)
            chebyshev_step(2.0 * scale, self.av, t_k, t_km1, float(c[k]), t_next, out)
            t_km1, t_k, t_next = t_k, t_next, t_km1
            if k % 16 == 0 and not float(np.max(np.abs(t_k))) < bound:
                self.buffers = [t_km1, t_k, t_next]
                return t_k, k, len(c) - 1
        self.buffers = [t_km1, t_k, t_next]
        return None, len(c) - 1, len(c) - 1
