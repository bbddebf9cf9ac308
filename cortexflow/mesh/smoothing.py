"""Regularize per-vertex data of a cortex mesh: mesh -> band -> flow -> vertices.

:func:`smooth_vertex_values` is the whole path behind ``cortexflow smooth``: it
builds the mesh's narrow-band level set, carries the vertex values onto the band
(constant along normals), runs :func:`cortexflow.regularize` and interpolates the
result back to the vertices.
"""
from __future__ import annotations

import time as _time

import numpy as np

from ..flows import Flow, Heat, flow_from_name, regularize
from .levelset import mesh_level_set
from .transfer import band_to_vertices, vertex_to_band

__all__ = ["smooth_vertex_values", "fwhm_to_time", "as_frames"]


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
    return fwhm**2 / (16.0 * np.log(2.0))


def as_frames(values, n_vertices: int, name: str = "values") -> np.ndarray:
    """Per-vertex data as a (T, V, m) float array.

    (V,) -> (1, V, 1); (V, m) -> (1, V, m); (T, V) with T != V -> (T, V, 1) (one
    scalar map per time point, as GIFTI time series store them); (T, V, m) as is.
    """
    arr = np.asarray(values, dtype=float)
    V = int(n_vertices)
    if arr.ndim == 1 and arr.shape[0] == V:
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


def smooth_vertex_values(vertices, faces, values, flow, time: float | None = None, spacing: float | None = None,
                         unit: str = "mm", fwhm: float | None = None, *, beta: float | None = None,
                         p: float | None = None, epsilon: float | None = None, half_width: float | None = None,
                         allow_self_intersections: bool = False, progress: bool = False, name: str = "mesh"):
    """Regularize per-vertex values intrinsically on the surface of a closed mesh.

    Parameters
    ----------
    vertices : (V, 3) array
        Mesh coordinates, in ``unit``.
    faces : (F, 3) int array
        Triangles of a closed surface (checked; see :func:`cortexflow.mesh.check_mesh`).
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
    progress : bool
        Progress bars for the flow.
    name : str
        Used in messages.

    Returns
    -------
    regularized : (T, V, m) float64
        The regularized values at the vertices.
    info : dict
        ``spacing``, ``half_width`` (spacings), ``band_size``, ``unit``, ``time``,
        ``fwhm`` (or None), ``flow`` (name), ``flow_parameters``, ``folds`` (the
        fold report's fractions), ``n_polyhedral``, ``seconds_level_set``,
        ``seconds_flow``, ``steps`` and ``stop_reasons`` (per run).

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
    flow_obj = flow if isinstance(flow, Flow) else flow_from_name(flow, beta=beta, p=p, epsilon=epsilon)
    if fwhm is not None:
        if time is not None:
            raise ValueError("smooth_vertex_values: give either time or fwhm, not both")
        if not isinstance(flow_obj, Heat):
            raise ValueError(f"smooth_vertex_values: fwhm is defined for the heat flow only, got {flow_obj.name}")
        time = fwhm_to_time(fwhm)
    if time is None:
        raise ValueError("smooth_vertex_values: time (in unit^2) or fwhm (in unit) is required")
    time = float(time)
    if not np.isfinite(time) or time < 0:
        raise ValueError(f"smooth_vertex_values: time must be a finite number >= 0, got {time}")
    frames = as_frames(values, len(np.asarray(vertices)), "smooth_vertex_values: values")
    T, V, m = frames.shape

    start = _time.perf_counter()
    ls = mesh_level_set(vertices, faces, spacing, half_width=half_width, unit=unit,
                        allow_self_intersections=allow_self_intersections, name=name)
    if len(ls.vertices) != V:
        raise ValueError(f"{name}: repairing the mesh changed its vertex count ({V} -> {len(ls.vertices)}: "
                         f"duplicate or unreferenced vertices); repair it first (cortexflow.mesh.repair_mesh) "
                         f"and map the values to the repaired vertices")
    seconds_ls = _time.perf_counter() - start

    # the heat flow acts on each channel alone: all frames go through one run
    batches = [frames.transpose(1, 0, 2).reshape(V, T * m)] if isinstance(flow_obj, Heat) else list(frames)
    out, steps, reasons, seconds_flow = [], [], [], 0.0
    for batch in batches:
        result = regularize(ls.manifold, vertex_to_band(ls, batch), flow_obj, time, progress=progress)
        out.append(band_to_vertices(ls, result.u))
        steps.append(result.steps)
        reasons.append(result.stop_reason)
        seconds_flow += result.seconds
    if isinstance(flow_obj, Heat):
        regularized = out[0].reshape(V, T, m).transpose(1, 0, 2)
    else:
        regularized = np.stack(out)
    info = {"spacing": ls.spacing, "half_width": ls.half_width, "band_size": len(ls.band), "unit": unit,
            "time": time, "fwhm": None if fwhm is None else float(fwhm), "flow": flow_obj.name,
            "flow_parameters": flow_obj.parameters(), "folds": ls.folds.summary(),
            "n_polyhedral": ls.n_polyhedral, "seconds_level_set": seconds_ls, "seconds_flow": seconds_flow,
            "steps": steps, "stop_reasons": reasons}
    return np.ascontiguousarray(regularized), info
