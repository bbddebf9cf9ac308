"""The flows: which PDE a regularization runs, with its parameters validated up front.

Each flow knows its stencil reach, how stiff it can get (a bound on its
diffusion coefficient, which scales the stable time step), and how to evaluate
its velocity F(w) and its energy density on band data w that are already
extended along the normals. The equations are in docs/math.md.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numba
import numpy as np

from ..kernels import fused, fused3, implicit
from ..utils import Registry
from .contacts import band_links, contact_closure, contact_links

__all__ = ["Flow", "Heat", "Beltrami", "PHarmonic", "TotalVariation", "Isotropic", "JointBeltrami", "JointPHarmonic",
           "JointTotalVariation", "FLOWS", "CHANNEL_COUPLINGS", "flow_from_name", "band_links", "contact_links"]

# beta^2 must stay finite (and leave room for |grad u|^2)
_BETA_MAX = 1e150

#: how the channels of one run share a nonlinear flow's metric (see :func:`flow_from_name`)
CHANNEL_COUPLINGS = ("coupled", "frame", "joint")


class Flow:
    """Base class; subclasses set ``hops`` and implement the kernels' calls.

    ``joint`` flows are equivariant under orthogonal mixing of their channels (and under
    appending zero channels): what the subspace route of a recording needs.
    """

    hops = 2
    name = "flow"
    joint = False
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

    def check_channels(self, m: int):
        """Raise if the flow cannot run on m channels."""

    def penalized_velocity(self, domain, u, w, work, penalty, out):
        """F(w) - penalty c(x) (u - w): the stabilised closest-point velocity at state u, w = E u."""
        raise NotImplementedError

    def velocity(self, domain, w, work, out):
        """F(w) alone (no penalty)."""
        return self.penalized_velocity(domain, w, w, work, 0.0, out)

    def energy_density(self, domain, w, work) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self):
        params = ", ".join(f"{k}={v!r}" for k, v in self.parameters().items())
        return f"{type(self).__name__}({params})"


def _scratch(work, domain, m, kernels):
    """The fused kernels' scratch (``kernels.scratch_shape``), kept on the workspace across evaluations."""
    shape = kernels.scratch_shape(len(domain), m, domain.normals.shape[1], len(domain.spacing),
                                  numba.config.NUMBA_NUM_THREADS)
    if work.scratch is None or work.scratch.shape != shape:
        work.scratch = np.empty(shape)
    return work.scratch


class _Projected(Flow):
    """Flows in the paper's projected divergence form, evaluated by the fused kernels."""

    def _flux(self, m: int):
        """(kind, group, beta, p, epsilon) for :mod:`cortexflow.kernels.fused`."""
        raise NotImplementedError

    @staticmethod
    def _kernels(domain, kind):
        if domain.normals.shape[1:] == (3, 1) and kind != fused.BELTRAMI_GRAM_SCHMIDT:
            return fused3
        return fused

    def penalized_velocity(self, domain, u, w, work, penalty, out):
        kind, group, beta, p, eps = self._flux(w.shape[1])
        spacing = np.asarray(domain.spacing, dtype=float)
        kernels = self._kernels(domain, kind)
        kernels.velocity(u, w, domain.neighbors, band_links(domain), contact_links(domain), domain.normals,
                         1.0 / spacing, 0.5 / spacing, kind, group, beta, p, eps, float(penalty),
                         _scratch(work, domain, w.shape[1], kernels), out)
        closure = contact_closure(domain, diagonals=True)
        if closure is not None:
            closure.flux_velocity(u, w, kind, group, beta, p, eps, float(penalty), out)
        return out

    def energy_density(self, domain, w, work):
        kind, group, beta, p, eps = self._flux(w.shape[1])
        spacing = np.asarray(domain.spacing, dtype=float)
        self._kernels(domain, kind).energy_density(w, domain.neighbors, band_links(domain), domain.normals,
                                                   0.5 / spacing, kind, group, beta, p, eps, work.density)
        return work.density


@dataclass(repr=False)
class Heat(Flow):
    """u_t = Laplace-Beltrami(u): the closest-point Laplacian of the extended data.

    The fast path for isotropic diffusion: for data constant along the normal
    space the ambient (2n+1)-point Laplacian equals the Laplace-Beltrami
    operator on M (the closest point principle), so no projection is needed.
    Along an axis that meets another sheet of the surface (two banks of a fold)
    the second difference is dropped; a region's border is a closed face
    (:func:`contact_links`).
    """

    hops = 1
    name = "heat"
    is_linear = True

    def penalized_velocity(self, domain, u, w, work, penalty, out):
        fused.heat_velocity(u, w, domain.neighbors, contact_links(domain),
                            1.0 / np.asarray(domain.spacing, dtype=float) ** 2, float(penalty), out)
        closure = contact_closure(domain)
        if closure is not None:
            closure.apply(u, w, float(penalty), out)
        return out

    def energy_density(self, domain, w, work):
        return Isotropic().energy_density(domain, w, work)


@dataclass(repr=False)
class PHarmonic(_Projected):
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
        label = type(self).__name__
        if not np.isfinite(self.p) or not (1.0 <= self.p <= 2.0):
            raise ValueError(f"{label}: p must be in [1, 2], got {self.p}")
        if not np.isfinite(self.epsilon) or self.epsilon <= 0:
            raise ValueError(f"{label}: epsilon must be > 0 (it regularizes |Du| near 0), got {self.epsilon}")
        if self.epsilon ** 2 < np.finfo(float).tiny:  # |Du|^2 + epsilon^2 would not regularize where Du = 0
            raise ValueError(f"{label}: epsilon must be at least {np.sqrt(np.finfo(float).tiny):.2g} (its square "
                             f"regularizes |Du|^2 and would underflow to 0), got {self.epsilon}")
        if self.p == 2.0 and self.stencil is None:
            self.stencil = "projected"
        if self.stencil not in (None, "compact", "projected"):
            raise ValueError(f"{label}: stencil must be 'compact' or 'projected', got {self.stencil!r}")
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
        """The compact stencil's face coefficients k (N, n, m) of data w = E u."""
        shape = (len(bm), len(bm.spacing), w.shape[1])
        if work.faces is None or work.faces.shape != shape:
            work.faces = np.empty(shape)
        gradient_shape = (len(bm), bm.normals.shape[1], w.shape[1])
        if work.gradients is None or work.gradients.shape != gradient_shape:
            work.gradients = np.empty(gradient_shape)  # kept: a fresh array per call costs its page faults
        spacing = np.asarray(bm.spacing, dtype=float)
        implicit.face_coefficients(w, bm.neighbors, band_links(bm), bm.normals, 1.0 / spacing, 0.5 / spacing,
                                   float(self.p), float(self.epsilon), work.faces, work.gradients)
        return work.faces

    def penalized_velocity(self, bm, u, w, work, penalty, out):
        if self.stencil != "compact":
            return super().penalized_velocity(bm, u, w, work, penalty, out)
        implicit.frozen_operator(w, u, bm.neighbors, contact_links(bm), 1.0 / np.asarray(bm.spacing, dtype=float) ** 2,
                                 self.face_coefficients(bm, w, work), out)
        closure = contact_closure(bm, diagonals=True)
        if closure is not None:
            closure.compact_velocity(w, u, float(self.p), float(self.epsilon), out)
        return out

    def _flux(self, m):
        eps = 0.0 if self.p == 2.0 else float(self.epsilon)
        return fused.PHARMONIC, 1, 0.0, float(self.p), eps


class Isotropic(PHarmonic):
    """Isotropic diffusion in the paper's projected form (p = 2)."""

    def __init__(self):
        super().__init__(2.0, stencil="projected")


class TotalVariation(PHarmonic):
    """Total-variation flow (p = 1) with |Du| regularized by ``epsilon`` (stencils: :class:`PHarmonic`)."""

    def __init__(self, epsilon: float = 1e-2, stencil: str | None = None):
        super().__init__(1.0, epsilon, stencil)


@dataclass(repr=False)
class JointPHarmonic(PHarmonic):
    """The vectorial p-harmonic flow: the norm of the whole Jacobian couples the channels.

    v_t = g0^-1/2 div(g0^1/2 J_i / |J|_eps^(2-p)) for every channel i, with
    |J|^2 = sum over all channels of |P grad v_j|^2 (p = 1: vectorial TV). Equivariant under
    orthogonal mixing of the channels and under appending zero channels (docs/math.md).
    """

    joint = True
    couples_channels = True

    def __post_init__(self):
        # the compact stencil's face coefficients are per channel: the joint norm needs the face fluxes
        if self.stencil is None:
            self.stencil = "projected"
        if self.stencil != "projected":
            raise ValueError(f"{type(self).__name__}: the joint flows use the projected stencil, got {self.stencil!r}")
        super().__post_init__()
        self.name = "joint-" + self.name

    def _flux(self, m):
        kind, _, beta, p, eps = super()._flux(m)
        return kind, m, beta, p, eps


class JointTotalVariation(JointPHarmonic):
    """Vectorial total variation (p = 1): one |J|_eps over all channels."""

    def __init__(self, epsilon: float = 1e-2):
        super().__init__(1.0, epsilon)


@dataclass(repr=False)
class Beltrami(_Projected):
    """The implicit Beltrami flow of coupled channels (paper eqs. 7, 13, 17).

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
    group : int, optional
        Channels per metric: the m channels of a run are m / group independent
        vectors of ``group`` coupled channels, each with its own metric (1: a batch
        of scalar frames evaluated together; 3: colour frames). Default: all
        channels share one metric.
    """

    beta: float = 1.0
    form: str = "closed"
    group: int | None = None

    @property
    def couples_channels(self):
        return self.group != 1  # groups of one channel: a batch of scalar frames, each as if alone

    def __post_init__(self):
        if not np.isfinite(self.beta) or self.beta <= 0:
            raise ValueError(f"Beltrami: beta must be a finite number > 0, got {self.beta}")
        if self.beta > _BETA_MAX:
            raise ValueError(f"Beltrami: beta = {self.beta:g} is out of floating-point range (beta^2 |grad u|^2 "
                             f"overflows); choose beta of the data's scale, about 1 / |grad u|")
        if self.form not in ("closed", "gram-schmidt"):
            raise ValueError(f"Beltrami: form must be 'closed' or 'gram-schmidt', got {self.form!r}")
        if self.group is not None and (int(self.group) != self.group or self.group < 1):
            raise ValueError(f"Beltrami: group must be a whole number >= 1 of channels per metric, got {self.group}")
        self.name = "beltrami"

    def parameters(self):
        params = {"beta": self.beta, "form": self.form}
        if self.group is not None:
            params["group"] = int(self.group)
        return params

    def check_channels(self, m):
        if self.group is not None and m % int(self.group):
            raise ValueError(f"Beltrami: {m} channels cannot be split into groups of {int(self.group)}")

    def _flux(self, m):
        self.check_channels(m)
        kind = fused.BELTRAMI if self.form == "closed" else fused.BELTRAMI_GRAM_SCHMIDT
        return kind, m if self.group is None else int(self.group), float(self.beta), 2.0, 0.0


@dataclass(repr=False)
class JointBeltrami(_Projected):
    """The Beltrami flow of all channels with one shared metric, for many channels.

    The flux is the coupled Beltrami flux, evaluated in its n x n (tangent-space)
    form; the penalty's local coefficient is one scalar per node built from
    invariants, 1 / ((1 + beta^2 |J|_F^2) sqrt(gamma)), so that the velocity is
    equivariant under orthogonal mixing of the channels and under appending zero
    channels (docs/math.md). With one channel it is ``Beltrami(beta)``.

    Parameters
    ----------
    beta : float > 0
        As for :class:`Beltrami`, applied to the metric of all channels together
        (a recording's T frames: pass beta / sqrt(T) to keep beta's per-frame meaning,
        as :func:`cortexflow.mesh.recording.joint_flow` does).
    """

    beta: float = 1.0
    joint = True
    couples_channels = True

    def __post_init__(self):
        if not np.isfinite(self.beta) or self.beta <= 0:
            raise ValueError(f"JointBeltrami: beta must be a finite number > 0, got {self.beta}")
        if self.beta > _BETA_MAX:
            raise ValueError(f"JointBeltrami: beta = {self.beta:g} is out of floating-point range (beta^2 |grad u|^2 "
                             f"overflows); choose beta of the data's scale, about 1 / |grad u|")
        self.name = "joint-beltrami"

    def parameters(self):
        return {"beta": self.beta}

    def _flux(self, m):
        return fused.BELTRAMI_JOINT, m, float(self.beta), 2.0, 0.0


def _beltrami(beta, p, epsilon, coupling):
    b = 1.0 if beta is None else float(beta)
    if coupling == "joint":
        return JointBeltrami(b)
    return Beltrami(b, group=1 if coupling == "frame" else None)


def _tv(beta, p, epsilon, coupling):
    eps = 1e-2 if epsilon is None else float(epsilon)
    return JointTotalVariation(eps) if coupling == "joint" else TotalVariation(eps)


def _pharmonic(beta, p, epsilon, coupling):
    if p is None:
        raise ValueError("flow 'pharmonic' needs p in [1, 2]")
    eps = 1e-2 if epsilon is None else float(epsilon)
    return (JointPHarmonic if coupling == "joint" else PHarmonic)(float(p), eps)


#: the flows by name (configuration files and the command line); each target takes (beta, p, epsilon, coupling)
FLOWS = Registry("flow", [
    ("heat", lambda beta, p, epsilon, coupling: Heat(), "isotropic diffusion, the closest-point Laplacian (linear)"),
    ("isotropic", lambda beta, p, epsilon, coupling: Isotropic(),
     "isotropic diffusion in the paper's projected form (p = 2)"),
    ("beltrami", _beltrami, "the Beltrami flow (edge-preserving; parameter beta)"),
    ("tv", _tv, "total variation (edge-preserving; parameter epsilon)"),
    ("pharmonic", _pharmonic, "p-harmonic flow, 1 <= p <= 2 (parameters p, epsilon)"),
])


def flow_from_name(name: str, beta: float | None = None, p: float | None = None,
                   epsilon: float | None = None, coupling: str = "coupled") -> Flow:
    """A flow by name (a key of :data:`FLOWS`), for configs and the command line.

    ``coupling`` (one of :data:`CHANNEL_COUPLINGS`) says how the channels of a run share
    the nonlinear flows' metric: "coupled" (Beltrami: one metric for all channels;
    p-harmonic and TV: channel by channel), "frame" (every channel its own metric: a
    batch of scalar frames) or "joint" (:class:`JointBeltrami`, :class:`JointPHarmonic`:
    one metric, equivariant under mixing of the channels). Heat and isotropic diffusion
    are linear: the same for every coupling.
    """
    key = str(name).lower()
    if key not in FLOWS:
        raise ValueError(f"unknown flow {name!r}; expected one of {', '.join(FLOWS.names)}")
    if coupling not in CHANNEL_COUPLINGS:
        raise ValueError(f"flow_from_name: coupling must be one of {', '.join(CHANNEL_COUPLINGS)}, got {coupling!r}")
    return FLOWS.get(key).target(beta, p, epsilon, coupling)
