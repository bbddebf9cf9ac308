"""Whole recordings on a surface: linear flows as operators, coupled flows in the sensor subspace.

Every frame of an EEG map on the cortex is ``Phi x_t``, with ``Phi`` (V x C) the sensor
interpolation operator and ``x_t`` the C sensor values at time t. Two consequences
make a recording of any length cost about as much as C frames:

- A linear flow (heat, isotropic diffusion) commutes with ``Phi``: regularizing its C
  columns once gives the regularized operator ``R`` (V x C), and every frame is
  ``R x_t`` (:func:`regularize_operator`). The maximum-principle limiter is nonlinear,
  so these runs go without it (``limiter=False``), equal to frame-by-frame runs without it.
- A coupled flow whose channels share one metric (the vector Beltrami flow of the
  paper, the vectorial p-harmonic and TV flows) commutes with orthogonal mixing of its
  channels, ``flow(U Q) = flow(U) Q``. With the SVD of the sensor data
  ``X = U_s S V_s^T`` (rank r <= C), the coupled flow of all T frames equals the flow
  of the r columns ``Phi U_s S``, times ``V_s^T`` (:func:`regularize_recording`).

Both return the result as factors, spatial (V, r) and temporal (r, T): frames are
formed block by block when written, never as a whole (T, V) array.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..flows import Beltrami, Flow, JointBeltrami, JointPHarmonic, PHarmonic
from ..flows.integrators import DEFAULT_MAX_STAGES
from ..flows.stepping import MAX_STEPS
from ..utils import Registry, check_number, logger
from .smoothing import regularize_vertices

__all__ = ["LINEAR_FLOWS", "COUPLINGS", "is_linear", "joint_flow", "regularize_operator", "RecordingFactors",
           "factor_frames", "subspace", "regularize_recording"]

#: flows that are linear in the data (their regularization is an operator)
LINEAR_FLOWS = ("heat", "isotropic")


#: how the frames of a recording are regularized
COUPLINGS = Registry("coupling", [
    ("joint", None, "one metric shared by all frames (edges that stay where they are over time), computed "
                    "in the sensor subspace: the cost does not depend on the number of frames"),
    ("frame", None, "each frame its own metric, one flow per frame"),
])


def is_linear(flow: Flow) -> bool:
    """Heat and isotropic diffusion (p = 2) are linear (:attr:`Flow.is_linear`); the edge-preserving
    flows are not. A linear flow is an operator only without the (nonlinear) limiter."""
    return bool(flow.is_linear)


def regularize_operator(levelset, operator, flow: Flow, time: float, *, progress=None, max_steps=MAX_STEPS,
                        tolerance=None, scheme=None, max_stages: int = DEFAULT_MAX_STAGES, columns=None):
    """The regularized operator ``R`` (V x C): the linear flow applied to every column of ``operator``.

    Parameters
    ----------
    levelset : MeshLevelSet or SurfaceLevelSet
    operator : (V, C) array
        Sensor values -> vertex values (e.g. ``SensorOperator.matrix``).
    flow : Flow
        A linear flow (:func:`is_linear`).
    time : float
        Diffusion time in (mesh unit)^2.
    tolerance : float, optional
        Steps chosen for this time-integration error (see :func:`cortexflow.regularize`),
        the same steps for every column, so that R stays one linear map.
    scheme : str, optional
        Time integrator (default: the flow's, RKL2; "chebyshev" takes one polynomial step).
    max_stages : int
        Most RKL2 stages per step when the steps are chosen automatically (:func:`cortexflow.regularize`).
    columns : int, optional
        At most this many columns in one flow run (default: all C at once). The columns of a linear
        flow do not interact, so runs of fewer columns give the same R (to rounding) in less memory:
        a flow holds about ``FLOW_BYTES_PER_NODE_CHANNEL`` bytes per band node and column.

    Returns
    -------
    R : (V, C) float64
        ``R @ x`` equals the flow applied to ``operator @ x`` for every x (to rounding), run
        without the limiter (``regularize_vertices(..., limiter=False)``).
    results : list of FlowResult
    """
    if not is_linear(flow):
        raise ValueError(f"regularize_operator: the {flow.name} flow is not linear, so it is no operator; "
                         f"linear flows are {', '.join(LINEAR_FLOWS)} (coupled flows: regularize_recording)")
    op = np.asarray(operator, dtype=float)
    if op.ndim != 2:
        raise ValueError(f"regularize_operator: operator must be (V, C), got shape {op.shape}")
    C = op.shape[1]
    size = C if columns is None else check_number("columns", columns, minimum=1, integer=True,
                                                   where="regularize_operator")
    R, results = np.empty_like(op), []
    for a in range(0, C, size):
        out, done = regularize_vertices(levelset, op[None, :, a:a + size], flow, time, progress=progress,
                                        max_steps=max_steps, tolerance=tolerance, limiter=False, scheme=scheme,
                                        max_stages=max_stages)
        R[:, a:a + size] = out[0]
        results.extend(done)
    return R, results


def joint_flow(flow: Flow, time: float, n_frames: int):
    """The joint (recording-coupled) form of a flow for ``n_frames`` frames, and its flow time.

    Scaled so that the parameters keep their per-frame meaning (the joint flow of T equal
    frames is the flow of one): the metric sums the squared gradients of all frames, so
    Beltrami's beta becomes beta / sqrt(T) (the RMS over frames), and the vectorial
    p-harmonic flow, whose flux divides by (|J|^2 / T + eps^2)^((2 - p) / 2), becomes the
    flow with epsilon sqrt(T) run for time T^((2 - p) / 2) t. Linear flows are their own
    joint form.
    """
    if is_linear(flow):
        return flow, time
    T = int(n_frames)
    if isinstance(flow, Beltrami):
        return JointBeltrami(flow.beta / np.sqrt(T)), time
    if isinstance(flow, PHarmonic):
        return JointPHarmonic(flow.p, flow.epsilon * np.sqrt(T)), time * T ** ((2.0 - flow.p) / 2.0)
    raise ValueError(f"joint coupling: no joint form of the {flow.name} flow")


@dataclass
class RecordingFactors:
    """A recording's map as factors: frame t is ``spatial @ temporal[:, t]``.

    Attributes
    ----------
    spatial : (V, r) array
    temporal : (r, T) array
        Orthonormal rows (the right singular vectors of the sensor data).
    singular_values : (r,) array
        The sensor data's singular values kept (volts).
    rank : int
        r, the number of components kept.
    discarded : float
        Relative Frobenius norm of the part of the data left out (0: none).
    results : list of FlowResult
        The flow runs (one per part of the surface); empty before regularization.
    """

    spatial: np.ndarray
    temporal: np.ndarray
    singular_values: np.ndarray
    rank: int
    discarded: float
    results: list

    def frames(self, start: int, stop: int) -> np.ndarray:
        """Frames ``start:stop`` as a (stop - start, V, 1) array."""
        return factor_frames(self.spatial, self.temporal, start, stop)


def factor_frames(spatial, temporal, start: int, stop: int) -> np.ndarray:
    """Frames ``start:stop`` of the map ``spatial (V, r) @ temporal (r, T)`` as a C-ordered (k, V, 1) array."""
    # formed frame-major by the product itself: transposing a (V, k) block costs more than writing it
    return (temporal[:, start:stop].T @ spatial.T)[:, :, None]


def subspace(data, rank_tolerance: float = 0.0, name: str = "signals"):
    """The sensor data's SVD ``X = U S V^T`` restricted to the singular values worth keeping.

    Parameters
    ----------
    data : (C, T) array
        Channels x time.
    rank_tolerance : float in [0, 1)
        Drop singular values below this fraction of the largest. 0 keeps the data's
        numerical rank (what is above rounding: max(C, T) eps times the largest).

    Returns
    -------
    U : (C, r), S : (r,), Vt : (r, T), discarded : float
    """
    X = np.asarray(data, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"{name}: expected channels x time (C, T), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name}: {int(np.sum(~np.isfinite(X)))} values are NaN or infinite")
    tol = check_number("rank_tolerance", rank_tolerance, minimum=0.0, maximum=1.0, where=name)
    U, S, Vt = np.linalg.svd(X, full_matrices=False)
    if not S.size or S[0] == 0:
        raise ValueError(f"{name}: the signals are zero everywhere (rank 0): nothing to regularize")
    floor = max(tol, max(X.shape) * np.finfo(float).eps)
    keep = S > floor * S[0]
    discarded = float(np.sqrt(np.sum(S[~keep] ** 2) / np.sum(S ** 2)))
    return U[:, keep], S[keep], Vt[keep], discarded


def regularize_recording(levelset, operator, data, flow: Flow, time: float, *, rank_tolerance: float = 0.0,
                         progress=None, name: str = "signals", max_steps: int = MAX_STEPS,
                         tolerance=None, scheme=None, max_stages: int = DEFAULT_MAX_STAGES) -> RecordingFactors:
    """Regularize every frame of a recording with one flow that couples them (or a linear flow).

    The coupled flow runs on the r columns ``operator @ U S`` of the data's sensor subspace
    (:func:`subspace`); its result times ``V^T`` is the flow of all T frames together.

    Parameters
    ----------
    levelset : MeshLevelSet or SurfaceLevelSet
    operator : (V, C) array
        Sensor interpolation operator.
    data : (C, T) array
        The recording, channels x time (volts).
    flow : Flow
        Equivariant under orthogonal mixing of its channels: a linear flow, or a joint
        flow (one metric over all channels; e.g. the Beltrami flow's joint form). Its
        parameters are used as given: a joint Beltrami flow of T frames needs beta /
        sqrt(T) to keep beta's per-frame meaning (the pipelines do this).
    time : float
    rank_tolerance : float
        See :func:`subspace`; the rank kept is reported.
    tolerance : float, optional
        Steps chosen for this time-integration error (see :func:`cortexflow.regularize`).
    scheme : str, optional
        Time integrator (default: the flow's).
    max_stages : int
        Most RKL2 stages per step when the steps are chosen automatically (:func:`cortexflow.regularize`).

    Returns
    -------
    RecordingFactors
        Runs without the limiter (a per-channel clip breaks the equivariance).
    """
    op = np.asarray(operator, dtype=float)
    U, S, Vt, discarded = subspace(data, rank_tolerance, name)
    if op.ndim != 2 or op.shape[1] != U.shape[0]:
        raise ValueError(f"{name}: the operator maps {op.shape[-1]} channels, the signals have {U.shape[0]}")
    logger.info("%s: %d frames in a subspace of rank %d (%.2g of the data's norm left out)", name, Vt.shape[1],
                len(S), discarded)
    columns = op @ (U * S)
    spatial, results = regularize_vertices(levelset, columns[None], flow, time, progress=progress,
                                           max_steps=max_steps, tolerance=tolerance, limiter=False,
                                           scheme=scheme, max_stages=max_stages)
    return RecordingFactors(spatial[0], Vt, S, len(S), discarded, results)
