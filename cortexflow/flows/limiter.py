"""The maximum-principle limiter: flows whose output stays inside the input's range.

The continuous scalar flows obey a maximum principle; their discretisation does not by
itself. Three causes, measured on FreeSurfer thickness on fsaverage5 (docs/math.md):

1. the cubic closest-point extension overshoots next to a jump (11% of a cap indicator's
   jump on the unit sphere), and the edge-preserving flows keep the overshoot;
2. explicit steps relax the stiff penalty ``c pen (u - E u)`` with ``dt c pen`` above 1
   (1.44 for TV at the Euler limit): the off-manifold deviation changes sign and overshoots;
3. the projected flux stencils (the paper's form) are not monotone: their tangential
   components couple nodes with weights of either sign, strongly so where the TV
   coefficient ``1/|Du|_eps`` varies by orders of magnitude between faces.

The limiter bounds the extension and the sampling (every interpolated value is clipped to
the range of the data over the cell that contains its point,
:mod:`cortexflow.kernels.bounded`) and clips the state to the input's range, channel by
channel, after every step (which catches 2 and 3). It is nonlinear and acts channel by
channel: it is off for coupled channels (Beltrami with m > 1, whose flow commutes with
orthogonal mixing of the channels, a property a per-channel clip breaks), under a value
constraint, and wherever a linear flow is used as a linear operator.
"""
from __future__ import annotations

import numpy as np

from ..kernels.bounded import clip_channels

__all__ = ["RangeLimiter", "resolve_limiter"]


class RangeLimiter:
    """Clips band data to the per-channel range [lo, hi] of the input."""

    def __init__(self, u0: np.ndarray):
        self.lo = np.ascontiguousarray(np.min(u0, axis=0), dtype=float)
        self.hi = np.ascontiguousarray(np.max(u0, axis=0), dtype=float)
        self.largest_clip = 0.0

    def clip(self, u: np.ndarray) -> float:
        """Clip u (N, m) in place; returns (and keeps the largest so far of) the amount removed."""
        amount = float(clip_channels(u, self.lo, self.hi))
        self.largest_clip = max(self.largest_clip, amount)
        return amount

    def excess(self, u: np.ndarray) -> np.ndarray:
        """How far each channel of u leaves [lo, hi], relative to the channel's range (0 inside)."""
        below, above = self.lo - np.min(u, axis=0), np.max(u, axis=0) - self.hi
        return np.maximum(np.maximum(below, above), 0.0) / np.maximum(self.hi - self.lo, np.finfo(float).tiny)


def resolve_limiter(limiter, flow, m: int, constraint, domain) -> bool:
    """Whether a run is limited: ``limiter`` True/False as given, None for the flow's default
    (on for scalar data and for flows that act on each channel alone; off for coupled
    channels, under a value constraint and on a domain that cannot bound its extension).
    A limiter that cannot apply is refused."""
    coupled = m > 1 and flow.couples_channels
    if limiter is None:
        return constraint is None and not coupled and domain.bounded_extension
    if not isinstance(limiter, (bool, np.bool_)):
        raise TypeError(f"regularize: limiter must be True, False or None (the flow's default), got {limiter!r}")
    if limiter and not domain.bounded_extension:
        raise ValueError(f"regularize: limiter=True needs a bounded extension, which {domain.name} does not provide "
                         "(Domain.bounded_extension); use limiter=False")
    if limiter and constraint is not None:
        raise ValueError("regularize: limiter=True cannot be combined with a value constraint (the constraint's "
                         "target, not the input's range, bounds the values); use limiter=False")
    if limiter and coupled:
        raise ValueError(f"regularize: limiter=True clips channel by channel, which breaks the coupling of the "
                         f"{flow.name} flow's {m} channels (its commutation with orthogonal mixing); use limiter=False")
    return bool(limiter)
