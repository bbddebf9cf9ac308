"""Closest points on an intersection of level sets, by Gauss-Newton with tangential steps.

For manifolds without an exact closest-point map: alternate a Gauss-Newton
projection onto the intersection (y <- y - G (G^T G)^-1 psi(y)) with a tangential
step towards x (y <- y + P_G(y) (x - y)), halving the tangential step where it does
not bring y closer to x, until x - y is normal to M at y.
"""
from __future__ import annotations

import numpy as np

__all__ = ["project_onto", "newton_step"]


def project_onto(manifold, x, tol: float = 1e-10, max_iter: int = 40) -> np.ndarray:
    """Closest points on ``manifold`` (an :class:`~cortexflow.core.implicit.ImplicitManifold`) of (P, n) points.

    Iterates until the tangential part of ``x - y`` at ``y`` is below ``tol``.
    Points whose projection fails (psi undefined there) come back as NaN.
    """
    x = np.asarray(x, dtype=float)
    y = x.copy()
    for _ in range(4):
        y = y - newton_step(manifold, y)
    alpha = np.ones(len(x))
    todo = np.arange(len(x))
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for _ in range(max_iter):
            if todo.size == 0:
                break
            z = y[todo]
            q, _ = np.linalg.qr(manifold.gradient(z))
            r = x[todo] - z
            tangential = r - np.einsum("pnk,pk->pn", q, np.einsum("pnk,pn->pk", q, r))
            trial = z + alpha[todo, None] * tangential
            for _ in range(3):
                trial = trial - newton_step(manifold, trial)
            # Accept steps that bring the point on M closer to x; else halve them (curved M, far x).
            better = np.linalg.norm(x[todo] - trial, axis=1) <= np.linalg.norm(r, axis=1) * (1 + 1e-12)
            y[todo[better]] = trial[better]
            alpha[todo[~better]] *= 0.5
            alpha[todo[better]] = np.minimum(1.0, 2 * alpha[todo[better]])
            converged = np.linalg.norm(tangential, axis=1) < tol
            # A point whose steps no longer improve has reached the accuracy of psi's gradients.
            todo = todo[~(converged | (alpha[todo] < 1e-6))]
    return y


def newton_step(manifold, y) -> np.ndarray:
    """The minimum-norm Gauss-Newton correction G (G^T G)^-1 psi(y) (subtract it from y)."""
    G = manifold.gradient(y)
    psi = manifold.values(y)
    gtg = np.einsum("pnk,pnl->pkl", G, G)
    # A tiny Tikhonov term keeps points where the gradients vanish (far from M) finite.
    gtg += 1e-14 * (np.trace(gtg, axis1=1, axis2=2)[:, None, None] + 1e-300) * np.eye(manifold.codim)
    lam = np.linalg.solve(gtg, psi[..., None])[..., 0]
    return np.einsum("pnk,pk->pn", G, lam)
