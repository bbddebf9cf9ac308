"""Regularize per-vertex data of a cortex mesh: mesh -> band -> flow -> vertices.

:func:`regularize_vertices` is the one path from vertex values to regularized vertex
values on a mesh's level set: it carries the values onto the band (constant along
normals), runs :func:`cortexflow.regularize` and interpolates the result back to the
vertices. :func:`smooth_vertex_values` (``cortexflow smooth``) builds the level set and
calls it; so does the pipelines' :class:`cortexflow.pipeline.Regularizer`, frame by frame.
"""
from __future__ import annotations

import dataclasses
import time as _time

import numpy as np

from ..flows import Beltrami, Flow, Heat, PHarmonic, flow_from_name, regularize
from ..flows.integrators import DEFAULT_MAX_STAGES
from ..flows.stepping import MAX_STEPS
from ..utils import Registry, check_number
from .checks import validate_arrays
from .io import Mesh
from .parts import SurfaceLevelSet, surface_level_set
from .transfer import band_to_vertices, vertex_to_band

__all__ = ["smooth_vertex_values", "regularize_vertices", "flow_and_time", "fwhm_to_time", "as_frames",
           "VALUE_LAYOUTS"]


def fwhm_to_time(fwhm: float) -> float:
    """Heat-flow time whose kernel has the given full width at half maximum.

    The heat kernel is proportional to exp(-r^2 / (4 t)), a Gaussian of variance
    sigma^2 = 2 t, and FWHM = 2 sqrt(2 ln 2) sigma, so t = FWHM^2 / (16 ln 2).
    (Exact in the plane; on a curved surface it holds for FWHM small against the
    curvature radii.)
    """
    fwhm = float(fwhm)
    if not np.isfinite(fwhm) or fwhm <= 0:
        raise ValueError(f"fwhm must be a finite number > 0, got {fwhm}")
    with np.errstate(over="ignore"):
        time = float(np.float64(fwhm) ** 2 / (16.0 * np.log(2.0)))
    if not np.isfinite(time):
        raise ValueError(f"fwhm {fwhm:g} is out of floating-point range (its diffusion time fwhm^2 / (16 ln 2) "
                         f"overflows)")
    return time


#: axes of a 2-D array of per-vertex values (``as_frames(layout=...)``, ``[values] layout``, ``--values-layout``)
VALUE_LAYOUTS = Registry("values layout", [
    ("vertices x channels", None, "one frame: a row per vertex, a column per channel (e.g. a vector field)"),
    ("vertices x time", None, "a row per vertex, a column per frame"),
    ("time x vertices", None, "a row per frame, a column per vertex (as GIFTI time series)"),
])


def as_frames(values, n_vertices: int, name: str = "values", layout: str | None = None) -> np.ndarray:
    """Per-vertex data as a (T, V, m) float array.

    (V,) -> (1, V, 1); (V, m) -> (1, V, m); (T, V) with T != V -> (T, V, 1) (one
    scalar map per time point, as GIFTI time series store them); (T, V, m) as is.
    A (V, V) array says nothing about its axes: it needs ``layout`` (one of
    :data:`VALUE_LAYOUTS`), which also overrides the rules above for any 2-D array.
    """
    arr = np.asarray(values)
    if np.iscomplexobj(arr):
        raise ValueError(f"{name}: complex values (dtype {arr.dtype}); regularize the real and imaginary parts "
                         f"(or the magnitude) as separate maps")
    arr = np.asarray(arr, dtype=float)
    V = int(n_vertices)
    if layout is not None:
        VALUE_LAYOUTS.get(layout, f"{name}: layout")
        if arr.ndim != 2:
            raise ValueError(f"{name}: layout {layout!r} is for 2-D arrays, got shape {arr.shape}")
        axis = 1 if layout == "time x vertices" else 0
        if arr.shape[axis] != V:
            raise ValueError(f"{name}: layout {layout!r} puts the vertices on axis {axis}, of length "
                             f"{arr.shape[axis]}, not the mesh's {V} vertices (shape {arr.shape})")
        arr = {"vertices x channels": arr[None], "vertices x time": arr.T[:, :, None],
               "time x vertices": arr[:, :, None]}[layout]
    elif arr.ndim == 2 and arr.shape == (V, V):
        raise ValueError(f"{name}: shape {arr.shape} does not say which axis is the vertices' and what the other "
                         f"is; pass layout ({', '.join(map(repr, VALUE_LAYOUTS.names))})")
    elif arr.ndim == 1 and arr.shape[0] == V:
        arr = arr[None, :, None]
    elif arr.ndim == 2 and arr.shape[0] == V:
        arr = arr[None]
    elif arr.ndim == 2 and arr.shape[1] == V:
        arr = arr[:, :, None]
    elif not (arr.ndim == 3 and arr.shape[1] == V):
        raise ValueError(f"{name}: expected shape ({V},), ({V}, m), (T, {V}) or (T, {V}, m) for a mesh with "
                         f"{V} vertices, got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: no values (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: {int(np.sum(~np.isfinite(arr)))} entries are NaN or infinite")
    return np.ascontiguousarray(arr)


def flow_and_time(flow, time=None, fwhm=None, *, beta=None, p=None, epsilon=None, where="regularize"):
    """The flow object and its diffusion time from what a caller gave: one rule for every entry point.

    ``flow`` is a name (:data:`cortexflow.flows.FLOWS`) or a :class:`~cortexflow.flows.Flow`;
    exactly one of ``time`` (finite, > 0, in length unit^2) and ``fwhm`` (heat flow only,
    converted by :func:`fwhm_to_time`) must be given.
    """
    flow_obj = flow if isinstance(flow, Flow) else flow_from_name(flow, beta=beta, p=p, epsilon=epsilon)
    if (time is None) == (fwhm is None):
        raise ValueError(f"{where}: give exactly one of time (diffusion time, length unit^2) or fwhm (heat flow, "
                         f"length unit), got {'both' if time is not None else 'neither'}")
    if fwhm is not None:
        if not isinstance(flow_obj, Heat):
            raise ValueError(f"{where}: fwhm is defined for the heat flow only, got flow {flow_obj.name!r}")
        time = fwhm_to_time(fwhm)
    return flow_obj, check_number("time", time, minimum=0.0, exclusive_minimum=True, where=where)


def _batched(flow, constraint, m: int):
    """The flow that runs frames of m channels together as one run of their channels, or None.

    Heat and the channel-by-channel p-harmonic flows treat every channel alone; the Beltrami
    flow does with one metric per group of m channels (each frame as if alone). Joint flows
    couple all channels, and value constraints act per frame: those run frame by frame.
    """
    if constraint is not None or flow.joint:
        return None
    if isinstance(flow, (Heat, PHarmonic)):
        return flow
    if isinstance(flow, Beltrami) and flow.group is None:
        return dataclasses.replace(flow, group=m)
    return None


def regularize_vertices(levelset, frames, flow, time: float, *, constraint=None, progress=None,
                        max_steps: int = MAX_STEPS, tolerance=None, limiter=None, scheme=None,
                        max_stages: int = DEFAULT_MAX_STAGES):
    """Regularize frames of vertex values on a mesh's level set.

    Parameters
    ----------
    levelset : MeshLevelSet or SurfaceLevelSet
        With several parts, each part's vertices run on its own band.
    frames : (T, V, m) array
        Vertex values (see :func:`as_frames`).
    flow : Flow
    time : float
        Diffusion time in (mesh unit)^2.
    constraint : Constraint, optional
        Value constraint (:mod:`cortexflow.flows.constraints`), evaluated per frame.
    progress : bool, optional
        Progress bars (default: the package logger's level).
    max_steps : int
        Refuse a flow that needs more time steps (see :func:`cortexflow.regularize`).
    tolerance : float, optional
        Steps chosen for this time-integration error (see :func:`cortexflow.regularize`).
    limiter : bool, optional
        The maximum-principle limiter (:func:`cortexflow.regularize`; default: the flow's);
        a limited run is sampled at the vertices with the bounded interpolation.
    scheme : str or Integrator, optional
        The time integrator (:func:`cortexflow.regularize`; default: the flow's).
    max_stages : int
        Most RKL2 stages per step when the steps are chosen automatically (:func:`cortexflow.regularize`).

    Returns
    -------
    regularized : (T, V, m) float64
    results : list of FlowResult
        One per run (and part): frames share one run where the flow can run them as
        independent groups of channels (heat, p-harmonic, Beltrami, without a constraint);
        otherwise (joint flows, constraints) one run per frame.
    """
    run = {"progress": progress, "max_steps": max_steps, "tolerance": tolerance, "limiter": limiter,
           "scheme": scheme, "max_stages": max_stages}
    if isinstance(levelset, SurfaceLevelSet):  # each part on its own band
        out = np.empty(frames.shape)
        results = []
        for part, ls in zip(levelset.parts, levelset.levelsets):
            out[:, part.vertices], part_results = regularize_vertices(ls, frames[:, part.vertices], flow, time,
                                                                      constraint=constraint, **run)
            results.extend(part_results)
        return out, results
    T, V, m = frames.shape
    if V != len(levelset.vertices):
        raise ValueError(f"regularize_vertices: frames have {V} vertices, the level set's mesh "
                         f"{len(levelset.vertices)}")
    if levelset.vertex_labels is not None and not levelset.vertex_labels.any():  # all outside a mask
        return np.array(frames, dtype=float), []
    batched = _batched(flow, constraint, m)
    if batched is not None:  # every frame's channels in one run
        result = regularize(levelset.manifold, vertex_to_band(levelset, frames.transpose(1, 0, 2).reshape(V, T * m)),
                            batched, time, **run)
        regularized = band_to_vertices(levelset, result.u, result.limited).reshape(V, T, m).transpose(1, 0, 2)
        return _keep_outside(levelset, frames, regularized), [result]
    out, results = [], []
    for frame in frames:
        result = regularize(levelset.manifold, vertex_to_band(levelset, frame), flow, time, constraint=constraint,
                            **run)
        out.append(band_to_vertices(levelset, result.u, result.limited))
        results.append(result)
    return _keep_outside(levelset, frames, np.stack(out)), results


def _keep_outside(levelset, frames, regularized):
    """The vertices outside a mask keep their input values (the flow ran inside it only)."""
    regularized = np.ascontiguousarray(regularized)
    if levelset.vertex_labels is not None:
        outside = levelset.vertex_labels == 0
        regularized[:, outside] = frames[:, outside]
    return regularized


def smooth_vertex_values(vertices, faces, values, flow, time: float | None = None, spacing: float | None = None,
                         unit: str = "mm", fwhm: float | None = None, *, beta: float | None = None,
                         p: float | None = None, epsilon: float | None = None, half_width: float | None = None,
                         allow_self_intersections: bool = False, progress: bool | None = None, name: str = "mesh",
                         mask=None, tolerance: float | None = None):
    """Regularize per-vertex values intrinsically on the surface of a closed mesh.

    Parameters
    ----------
    vertices : (V, 3) array
        Mesh coordinates, in ``unit``.
    faces : (F, 3) int array
        Triangles of a closed surface, or of several (each part runs on its own band; see
        :func:`cortexflow.mesh.surface_level_set`); checked (:func:`cortexflow.mesh.check_mesh`).
    values : array
        (V,), (V, m), (T, V) or (T, V, m): m channels per vertex, T frames
        (time points) regularized independently.
    flow : str or Flow
        'heat', 'beltrami', 'tv', 'pharmonic', 'isotropic', or a flow object
        (``cortexflow.Heat()``, ``Beltrami(beta)``, ...).
    time : float, optional
        Diffusion time in ``unit``^2 (heat on a sphere of radius R multiplies a
        degree-l harmonic by exp(-l (l + 1) time / R^2)). Give ``time`` or ``fwhm``.
    spacing : float, optional
        Grid spacing in ``unit``; default :func:`cortexflow.mesh.default_spacing`.
    unit : str
        Length unit of the vertices ('mm' for neuroimaging surfaces).
    fwhm : float, optional
        Heat flow only: the kernel's full width at half maximum in ``unit``,
        converted by :func:`fwhm_to_time` (t = fwhm^2 / (16 ln 2)).
    beta, p, epsilon : float, optional
        Parameters of a flow given by name (Beltrami beta, p-harmonic p, TV /
        p-harmonic epsilon).
    half_width : float, optional
        Band half-width in spacings (default: what every flow's stencil needs).
    allow_self_intersections : bool
        Build the level set even if faces intersect.
    progress : bool, optional
        Progress bars for the flow (default: the package logger's level).
    name : str
        Used in messages.
    mask : (V,) bool array, optional
        The region the flow runs on (see :mod:`cortexflow.mesh.masks`): values outside it are
        returned as they are and nothing diffuses across its border.
    tolerance : float, optional
        Choose the flow's steps for this time-integration error, relative to the largest
        value, instead of a fixed stage count (see :func:`cortexflow.regularize`).

    Returns
    -------
    regularized : (T, V, m) float64
        The regularized values at the vertices.
    info : dict
        ``spacing``, ``half_width`` (spacings), ``band_size``, ``unit``, ``time``,
        ``fwhm`` (or None), ``flow`` (name), ``flow_parameters``, ``folds`` (the
        fold report's fractions), ``n_polyhedral``, ``seconds_level_set``,
        ``seconds_flow``, ``steps`` and ``stop_reasons`` (per run), ``tolerance``.

    Raises
    ------
    MeshError
        Unusable mesh (empty, NaN coordinates, bad indices, open, non-manifold,
        self-intersecting).
    ValueError
        Bad values, time/fwhm or flow parameters.

    Examples
    --------
    >>> from data_synth.surfaces import icosphere, real_spherical_harmonic
    >>> v, f = icosphere(4)
    >>> y = real_spherical_harmonic(1, 0, v)
    >>> out, info = smooth_vertex_values(v, f, y, "heat", time=0.1, spacing=0.1, unit="m")
    >>> out.shape
    (1, 2562, 1)
    """
    flow_obj, time = flow_and_time(flow, time, fwhm, beta=beta, p=p, epsilon=epsilon, where="smooth_vertex_values")
    frames = as_frames(values, len(np.asarray(vertices)), "smooth_vertex_values: values")
    start = _time.perf_counter()
    mesh = Mesh(*validate_arrays(vertices, faces, name), unit=unit, source=name)
    ls = surface_level_set(mesh, spacing, half_width=half_width, allow_self_intersections=allow_self_intersections)
    if mask is not None:
        ls = ls.with_mask(mask)
    seconds_ls = _time.perf_counter() - start
    regularized, results = regularize_vertices(ls, frames, flow_obj, time, progress=progress, tolerance=tolerance)
    info = {"spacing": ls.spacing, "half_width": ls.half_width, "band_size": ls.band_size, "unit": unit,
            "time": time, "fwhm": None if fwhm is None else float(fwhm), "tolerance": tolerance, "flow": flow_obj.name,
            "flow_parameters": flow_obj.parameters(), "folds": ls.fold_summary(),
            "n_polyhedral": ls.n_polyhedral, "seconds_level_set": seconds_ls,
            "seconds_flow": sum(r.seconds for r in results), "steps": [r.steps for r in results],
            "stop_reasons": [r.stop_reason for r in results]}
    return regularized, info
