"""The flows: which PDE a regularization runs, with its parameters validated up front.

Each flow knows its stencil reach, how stiff it can get (a bound on its
diffusion coefficient, which scales the stable time step), and how to evaluate
its velocity F(w) and its energy density on band data w that are already
extended along the normals. The equations are in docs/math.md.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..kernels import implicit, stencils
from ..utils import Registry

__all__ = ["Flow", "Heat", "Beltrami", "PHarmonic", "TotalVariation", "Isotropic", "FLOWS", "flow_from_name"]


class Flow:
    """Base class; subclasses set ``hops`` and implement the kernels' calls."""

    hops = 2
    name = "flow"
    #: whether the channels share one metric (Beltrami): a per-channel limiter would break that
    couples_channels = False
    #: whether the flow is linear in the data: a fixed operator A, exp(t A) (scheme="chebyshev")
    is_linear = False
    #: the integrator :func:`~cortexflow.regularize` uses when none is asked for
    default_scheme = "rkl2"

    def stiffness(self) -> float:
        """Upper bound of the flow's diffusion coefficient (1 for heat and Beltrami)."""
        return 1.0

    def for_domain(self, domain) -> "Flow":
        """The flow as it runs on ``domain`` (choices left open resolved for it): itself by default."""
        return self

    def linearised(self) -> "Flow":
        """The linear flow of the same stencil, whose spectral radius (times :meth:`stiffness`)
        bounds this flow's: the projected isotropic flow for the face-flux stencils."""
        return self if self.hops == 1 else PHarmonic(2.0, stencil="projected")

    def parameters(self) -> dict:
        return {}

    def velocity(self, bm, w, work, out):
        """F(w) on the band, and the nodes' diffusion coefficients in ``work.coef``."""
        raise NotImplementedError

    def penalized_velocity(self, bm, u, w, work, penalty, out):
        """F(w) - penalty coef (u - w): the stabilised closest-point velocity at state u, w = E u."""
        self.velocity(bm, w, work, work.fw)
        stencils.penalized_velocity(work.fw, u, w, penalty, work.coef, out)

    def energy_density(self, bm, w, work) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self):
        params = ", ".join(f"{k}={v!r}" for k, v in self.parameters().items())
        return f"{type(self).__name__}({params})"


def _face_fluxes(bm, w, work, full, kind, beta, p, eps, out):
    """Face fluxes through the general kernel, or its codimension-1 closed-form fast path."""
    spacing = bm.spacing
    kernel = stencils.face_fluxes
    if bm.codim == 1 and kind != stencils.BELTRAMI_GRAM_SCHMIDT:
        kernel = stencils.face_fluxes_codim1
    kernel(w, work.grad, bm.neighbors, bm.normals, 1.0 / spacing, full, kind, beta, p, eps,
           work.tags, work.min_dot, work.flux, work.sqrt_g, work.coef)
    stencils.divergence(work.flux, work.sqrt_g, bm.neighbors, 1.0 / spacing, bm.active(2), out)


def _central(bm, w, work):
    full = bm.active(1)
    stencils.central_gradient(w, bm.neighbors, 0.5 / bm.spacing, full, work.tags, work.min_dot, work.grad)
    return full


@dataclass(repr=False)
class Heat(Flow):
    """u_t = Laplace-Beltrami(u): the closest-point Laplacian of the extended data.

    The fast path for isotropic diffusion: for data constant along the normal
    space the ambient (2n+1)-point Laplacian equals the Laplace-Beltrami
    operator on M (the closest point principle), so no projection is needed.
    """

    hops = 1
    name = "heat"
    is_linear = True

    def penalized_velocity(self, bm, u, w, work, penalty, out):
        stencils.laplacian(w, u, bm.neighbors, 1.0 / bm.spacing ** 2, bm.active(1),
                           work.tags, work.min_dot, penalty, out)

    def energy_density(self, bm, w, work):
        full = _central(bm, w, work)
        stencils.energy_density(work.grad, bm.normals, full, stencils.PHARMONIC, 0.0, 2.0, 0.0, work.density)
        return work.density


@dataclass(repr=False)
class PHarmonic(Flow):
    """v_t = g0^-1/2 div(g0^1/2 P grad v / |P grad v|_eps^(2-p)), channel by channel (paper eq. 14).

    Parameters
    ----------
    p : float in [1, 2]
        2 is isotropic diffusion (projected form), 1 total variation.
    epsilon : float > 0
        |Du|_eps = sqrt(|Du|^2 + epsilon^2) regularizes the flux where Du = 0,
        in data units per length unit; ignored for p = 2. The stable time step
        shrinks like epsilon^(2-p).
    stencil : {"compact", "projected"}, optional
        "projected": the paper's projected face fluxes ``sqrt(g0) P X / |P X|_eps^(2-p)``;
        "compact": the flux across a face is ``k_f (w_j - w_i) / h`` with the face
        coefficient ``k_f = |P X|_eps^(p-2)`` (the closest-point form; monotone, so with the
        limiter its values keep the input's range; :mod:`cortexflow.kernels.implicit`),
        which the semi-implicit scheme solves. Default (None): compact for p < 2 on domains
        whose (2n+1)-point Laplacian is the Laplace-Beltrami operator (implicit bands),
        projected for p = 2 and on parametrised graphs (:meth:`for_domain`).
    """

    p: float = 2.0
    epsilon: float = 1e-2
    stencil: str | None = None

    def __post_init__(self):
        if not np.isfinite(self.p) or not (1.0 <= self.p <= 2.0):
            raise ValueError(f"PHarmonic: p must be in [1, 2], got {self.p}")
        if not np.isfinite(self.epsilon) or self.epsilon <= 0:
            raise ValueError(f"PHarmonic: epsilon must be > 0 (it regularizes |Du| near 0), got {self.epsilon}")
        if self.p == 2.0 and self.stencil is None:
            self.stencil = "projected"
        if self.stencil not in (None, "compact", "projected"):
            raise ValueError(f"PHarmonic: stencil must be 'compact' or 'projected', got {self.stencil!r}")
        self.name = "isotropic" if self.p == 2.0 else ("tv" if self.p == 1.0 else "pharmonic")

    def stiffness(self):
        return 1.0 if self.p == 2.0 else self.epsilon ** (self.p - 2.0)

    @property
    def is_linear(self):
        return self.p == 2.0

    def for_domain(self, domain):
        if self.stencil is not None:
            return self
        flow = copy.copy(self)
        flow.stencil = "compact" if domain.closest_point_laplacian else "projected"
        return flow

    @property
    def default_scheme(self):
        return "semi-implicit" if self.stencil == "compact" and self.p < 2.0 else "rkl2"

    def linearised(self):
        return Heat() if self.stencil == "compact" else super().linearised()

    def parameters(self):
        chosen = {} if self.stencil is None else {"stencil": self.stencil}  # None: the domain's (for_domain)
        return {"p": self.p, "epsilon": self.epsilon, **chosen}

    def face_coefficients(self, bm, w, work):
        """The compact stencil's face coefficients k (N, n, m) of data w = E u (in ``work.flux``)."""
        full = _central(bm, w, work)
        implicit.face_coefficients(w, work.grad, bm.neighbors, bm.normals, 1.0 / bm.spacing, full, float(self.p),
                                   float(self.epsilon), work.tags, work.min_dot, work.flux)
        return work.flux

    def penalized_velocity(self, bm, u, w, work, penalty, out):
        if self.stencil == "projected":
            return super().penalized_velocity(bm, u, w, work, penalty, out)
        implicit.frozen_operator(w, u, bm.neighbors, 1.0 / bm.spacing ** 2, self.face_coefficients(bm, w, work), out)

    def velocity(self, bm, w, work, out):
        full = _central(bm, w, work)
        _face_fluxes(bm, w, work, full, stencils.PHARMONIC, 0.0, float(self.p), float(self.epsilon), out)

    def energy_density(self, bm, w, work):
        full = _central(bm, w, work)
        eps = 0.0 if self.p == 2.0 else float(self.epsilon)
        stencils.energy_density(work.grad, bm.normals, full, stencils.PHARMONIC, 0.0, float(self.p), eps,
                                work.density)
        return work.density


class Isotropic(PHarmonic):
    """Isotropic diffusion in the paper's projected form (p = 2)."""

    def __init__(self):
        super().__init__(2.0, stencil="projected")


class TotalVariation(PHarmonic):
    """Total-variation flow (p = 1) with |Du| regularized by ``epsilon`` (stencils: :class:`PHarmonic`)."""

    def __init__(self, epsilon: float = 1e-2, stencil: str | None = None):
        super().__init__(1.0, epsilon, stencil)


@dataclass(repr=False)
class Beltrami(Flow):
    """The implicit Beltrami flow of m coupled channels (paper eqs. 7, 13, 17).

    u_t = (g0 gamma)^-1/2 div((g0 gamma)^1/2 P J (I + beta^2 A)^-1), with
    J = P grad u, A = J^T J, gamma = det(I + beta^2 A).

    Parameters
    ----------
    beta : float > 0
        Embedding weight of the feature coordinates, in (data unit)^-1 x length
        unit. beta -> 0 gives the heat flow; large beta behaves like TV for
        scalar data and aligns the channels' edges for vector data.
    form : {"closed", "gram-schmidt"}
        Evaluate the flux from the closed form, or through the paper's
        Gram-Schmidt construction (Lemma 1); both give the same velocity.
    """

    beta: float = 1.0
    form: str = "closed"
    couples_channels = True

    def __post_init__(self):
        if not np.isfinite(self.beta) or self.beta <= 0:
            raise ValueError(f"Beltrami: beta must be a finite number > 0, got {self.beta}")
        if self.form not in ("closed", "gram-schmidt"):
            raise ValueError(f"Beltrami: form must be 'closed' or 'gram-schmidt', got {self.form!r}")
        self.name = "beltrami"

    def parameters(self):
        return {"beta": self.beta, "form": self.form}

    @property
    def _kind(self):
        return stencils.BELTRAMI if self.form == "closed" else stencils.BELTRAMI_GRAM_SCHMIDT

    def velocity(self, bm, w, work, out):
        full = _central(bm, w, work)
        _face_fluxes(bm, w, work, full, self._kind, float(self.beta), 2.0, 0.0, out)

    def energy_density(self, bm, w, work):
        full = _central(bm, w, work)
        stencils.energy_density(work.grad, bm.normals, full, stencils.BELTRAMI, float(self.beta), 2.0, 0.0,
                                work.density)
        return work.density


def _pharmonic(beta, p, epsilon):
    if p is None:
        raise ValueError("flow 'pharmonic' needs p in [1, 2]")
    return PHarmonic(float(p), 1e-2 if epsilon is None else float(epsilon))


#: the flows by name (configuration files and the command line); each target takes (beta, p, epsilon)
FLOWS = Registry("flow", [
    ("heat", lambda beta, p, epsilon: Heat(), "isotropic diffusion, the closest-point Laplacian (linear)"),
    ("isotropic", lambda beta, p, epsilon: Isotropic(), "isotropic diffusion in the paper's projected form (p = 2)"),
    ("beltrami", lambda beta, p, epsilon: Beltrami(1.0 if beta is None else float(beta)),
     "the Beltrami flow (edge-preserving; parameter beta)"),
    ("tv", lambda beta, p, epsilon: TotalVariation(1e-2 if epsilon is None else float(epsilon)),
     "total variation (edge-preserving; parameter epsilon)"),
    ("pharmonic", _pharmonic, "p-harmonic flow, 1 <= p <= 2 (parameters p, epsilon)"),
])


def flow_from_name(name: str, beta: float | None = None, p: float | None = None,
                   epsilon: float | None = None) -> Flow:
    """A flow by name (a key of :data:`FLOWS`), for configs and the command line."""
    key = str(name).lower()
    if key not in FLOWS:
        raise ValueError(f"unknown flow {name!r}; expected one of {', '.join(FLOWS.names)}")
    return FLOWS.get(key).target(beta, p, epsilon)
