"""The steps of a cortexflow pipeline, each usable alone from Python.

================================  ===================================================
step                              what it does
================================  ===================================================
:func:`load_mesh`                 a mesh file, or a built-in fsaverage5 surface
:func:`load_values`               per-vertex data as a (T, V, m) array
:func:`load_mask`                 the region the flows run on (labels, annotations, arrays)
:func:`load_montage`              electrode positions (MNE name or file)
:func:`load_signals`              EEG recordings, channels x time, in volts
:func:`sensor_operator`           the (V, C) operator carrying sensors onto vertices
:func:`build_levelset`            the narrow-band level set of the mesh
:class:`Regularizer`              one frame (V, m) -> regularized frame, picklable
:func:`write_maps`                maps -> resumable HDF5 file (:class:`OutputFile`,
                                  :class:`StoredMap`, :class:`ComputedMap`), on any backend
:func:`render`                    PNG figures and the HTML report of an HDF5 file
================================  ===================================================

Frames are (V, m) arrays: V vertices, m channels per vertex (1 for EEG
potentials or a thickness map, 3 for a vector field).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..flows import constraints as _constraints
from ..flows.integrators import DEFAULT_MAX_STAGES
from ..flows.stepping import MAX_STEPS
from ..flows import integrators as _integrators
from ..io import Writer
from ..mesh.budget import FLOW_BYTES_PER_NODE_CHANNEL
from ..mesh.recording import factor_frames
from ..io.safety import check_free_space, storage_error
from ..utils import check_number, check_option
from .backends import run_frames

__all__ = [
    "BUILTIN_PREFIX",
    "load_mesh",
    "load_values",
    "load_mask",
    "load_montage",
    "load_signals",
    "sensor_operator",
    "build_levelset",
    "fold_warnings",
    "levelset_arrays",
    "Regularizer",
    "OutputFile",
    "StoredMap",
    "ComputedMap",
    "write_maps",
    "render",
]

BUILTIN_PREFIX = "fsaverage5:"
_FS_SURFACES = {"pial": "pial", "white": "white_matter", "inflated": "inflated", "sphere": "sphere"}
_FS_MAPS = {"thickness": "thickness", "sulc": "sulcal", "curv": "curvature", "area": "area"}
_HEMIS = {"left": "left", "right": "right", "lh": "left", "rh": "right"}


def _split_builtin(name, table, what):
    """(nilearn's name, hemispheres) of ``fsaverage5:<kind>[_<hemi>]``; no hemisphere means both."""
    spec = name[len(BUILTIN_PREFIX):]
    kind, _, hemi = spec.rpartition("_") if spec.rpartition("_")[2] in _HEMIS else (spec, "", "")
    if kind not in table or (hemi and hemi not in _HEMIS):
        raise ValueError(f"{name!r}: expected {BUILTIN_PREFIX}<{what}>[_<hemi>] with <{what}> one of "
                         f"{', '.join(table)} and <hemi> one of left, right (none: both hemispheres; e.g. "
                         f"{BUILTIN_PREFIX}{next(iter(table))}_left)")
    return table[kind], ((_HEMIS[hemi],) if hemi else ("left", "right"))


def _concatenate(meshes, names, source):
    """One mesh of several parts (vertex blocks in order), e.g. two hemispheres."""
    from ..mesh import Mesh

    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    return Mesh(np.vstack([m.vertices for m in meshes]), np.vstack([m.faces + o for m, o in zip(meshes, offsets)]),
                meshes[0].unit, source, tuple(names),
                np.repeat(np.arange(len(meshes)), [len(m.vertices) for m in meshes]))


def _fsaverage5_surface(kind, hemi):
    from nilearn import datasets

    from ..mesh import Mesh, untangle
    from ..utils import logger

    part = datasets.load_fsaverage("fsaverage5")[kind].parts[hemi]
    vertices = np.asarray(part.coordinates, dtype=float)
    faces = np.asarray(part.faces, dtype=np.int64)
    name = f"{BUILTIN_PREFIX}{kind}_{hemi}"
    # nilearn's right hemispheres have 4 crossed faces: move their 6 vertices (about 1.5 mm) apart
    vertices, moved, shift = untangle(vertices, faces, name=name)
    if len(moved):
        logger.info("%s: moved %d vertices by at most %.2f mm so that no faces intersect", name, len(moved), shift)
    return Mesh(vertices, faces, "mm", name)


def load_mesh(path, *, unit="mm"):
    """Read a surface: a mesh file, a pair of hemisphere files, or a built-in fsaverage5 surface.

    Parameters
    ----------
    path : str, Path or sequence of them
        A mesh file (see :func:`cortexflow.mesh.read_mesh`); several files (e.g.
        ``["lh.pial", "rh.pial"]``): one mesh of several parts, named after the files;
        or a built-in surface ``fsaverage5:<pial|white|inflated|sphere>[_<left|right>]``
        (nilearn's, in mm; without a hemisphere, both, as parts ``left`` and ``right``).
    unit : str
        Length unit of the file's coordinates (built-in surfaces are in mm).

    Returns
    -------
    cortexflow.mesh.Mesh
    """
    from ..mesh import read_mesh

    if not isinstance(path, (str, Path)):
        paths = [str(p) for p in path]
        meshes = [load_mesh(p, unit=unit) for p in paths]
        return _concatenate(meshes, [Path(p).name for p in paths], " + ".join(paths))
    path = str(path)
    if path.startswith(BUILTIN_PREFIX):
        if unit != "mm":
            raise ValueError(f"{path}: built-in surfaces are in millimetres; got unit={unit!r}")
        kind, hemis = _split_builtin(path, _FS_SURFACES, "surface")
        meshes = [_fsaverage5_surface(kind, h) for h in hemis]
        return meshes[0] if len(meshes) == 1 else _concatenate(meshes, hemis, path)
    return read_mesh(path, unit=unit)


def load_values(path, mesh, *, layout=None):
    """Per-vertex data for ``mesh`` as (T, V, m).

    Parameters
    ----------
    path : str or Path
        NPY, CSV, GIFTI or FreeSurfer morphometry file (see
        :func:`cortexflow.mesh.read_vertex_values`), or a built-in fsaverage5 map
        ``fsaverage5:<thickness|sulc|curv|area>[_<left|right>]`` (both hemispheres without one).
    mesh : Mesh
    layout : str, optional
        Axes of a 2-D array (:data:`cortexflow.mesh.smoothing.VALUE_LAYOUTS`); required where
        the shape does not say them: (V, k) with k > 1 (k channels of one frame, or k frames?)
        and (V, V).
    """
    from ..mesh import read_vertex_values
    from ..mesh.smoothing import as_frames

    path = str(path)
    if path.startswith(BUILTIN_PREFIX):
        from nilearn import datasets

        kind, hemis = _split_builtin(path, _FS_MAPS, "map")
        data = datasets.load_fsaverage_data("fsaverage5", "pial", kind).data
        values = np.concatenate([np.asarray(data.parts[h], dtype=float) for h in hemis])
    else:
        values = read_vertex_values(path, n_vertices=len(mesh.vertices))
    V = len(mesh.vertices)
    if layout is None and values.ndim == 2 and values.shape[0] == V and 1 < values.shape[1] != V:
        raise ValueError(f"{path}: values of shape {values.shape} are {values.shape[1]} channels of one frame, or "
                         f"{values.shape[1]} frames; say which with layout ('vertices x channels' or "
                         f"'vertices x time'; --values-layout, [values] layout)")
    return as_frames(values, V, name=path, layout=layout)


#: fsaverage's mean cortical thickness (nilearn's, offline) below which a vertex is medial wall: FreeSurfer
#: gives non-cortex vertices thickness 0, so the average is low where most subjects had none; below
#: 1 mm lie 602 (left) and 588 (right) of fsaverage5's 10242 vertices per hemisphere, almost all in
#: one region on the medial wall (cortex itself is thicker than 1.5 mm)
CORTEX_MIN_THICKNESS = 1.0


def load_mask(source, mesh):
    """A vertex mask (V,) for ``mesh``: a mask file or array (:func:`cortexflow.mesh.read_mask`), one file
    per part of the mesh (e.g. ``["lh.cortex.label", "rh.cortex.label"]``), or the built-in
    ``fsaverage5:cortex[_<left|right>]`` (fsaverage5 without its medial wall: mean thickness >= 1 mm)."""
    from ..mesh import mesh_parts, read_mask

    V = len(mesh.vertices)
    if isinstance(source, (list, tuple)):
        parts = mesh_parts(mesh)
        if len(source) != len(parts):
            raise ValueError(f"mask: {len(source)} files for a surface of {len(parts)} parts "
                             f"({', '.join(p.name for p in parts)}); give one per part, in order")
        mask = np.zeros(V, dtype=bool)
        for part, item in zip(parts, source):
            mask[part.vertices] = load_mask(item, part.mesh)
        return mask
    if isinstance(source, str) and source.startswith(BUILTIN_PREFIX):
        from nilearn import datasets

        kind, hemis = _split_builtin(source, {"cortex": "thickness"}, "mask")
        data = datasets.load_fsaverage_data("fsaverage5", "pial", kind).data
        mask = np.concatenate([np.asarray(data.parts[h], dtype=float) >= CORTEX_MIN_THICKNESS for h in hemis])
        if len(mask) != V:
            raise ValueError(f"{source}: {len(mask)} vertices, the mesh {mesh.source or ''} has {V}; use it with "
                             f"the fsaverage5 surface of the same hemispheres")
        return mask
    return read_mask(source, V)


def load_montage(source, *, unit=None, bads=None):
    """Electrode positions in metres (see :func:`cortexflow.sensors.read_montage`)."""
    from ..sensors.montage import read_montage

    return read_montage(source, unit, bads=bads)


def load_signals(path, *, layout=None, sfreq=None, unit=None, channels=None, tmin=None, tmax=None,
                 average_reference=False):
    """EEG signals, channels x time, in volts (see :func:`cortexflow.sensors.read_signals`)."""
    from ..sensors.signals import read_signals

    return read_signals(path, sfreq=sfreq, unit=unit, layout=layout, ch_names=channels or None, tmin=tmin,
                        tmax=tmax, average_reference=average_reference)


def sensor_operator(montage, mesh, *, method="spline"):
    """The (V, C) operator from the montage's channels to the mesh's vertices, as a dense array.

    The montage must be in the mesh's frame (metres vs the mesh's unit is handled).
    """
    from ..sensors.interpolation import interpolation_operator

    op = interpolation_operator(montage, mesh.vertices, mesh.faces, method=method, surface_unit=mesh.unit)
    matrix = op.matrix
    return np.asarray(matrix.toarray() if hasattr(matrix, "toarray") else matrix, dtype=float)


def build_levelset(mesh, *, spacing=None, max_memory=None, channels=1, extra_bytes=0,
                   bytes_per_channel=FLOW_BYTES_PER_NODE_CHANNEL):
    """The narrow-band level sets of a closed mesh's parts (see :func:`cortexflow.mesh.surface_level_set`).

    Parameters
    ----------
    mesh : Mesh
        One closed surface, or several (two hemispheres): each part gets its own band.
    spacing : float, optional
        Grid spacing in mesh units (default: chosen from the mesh's edges and folds);
        at most a tenth of the mesh's smallest extent.
    max_memory, channels, extra_bytes : optional
        The memory check before building (see :func:`cortexflow.mesh.surface_level_set`):
        refused if the estimate for a flow of ``channels`` channels plus ``extra_bytes``
        exceeds ``max_memory`` bytes (default: the memory available now).

    Returns
    -------
    cortexflow.mesh.SurfaceLevelSet
    """
    from ..mesh import surface_level_set

    name = mesh.source or "mesh"
    extent = float(np.min(np.ptp(mesh.vertices, axis=0)))
    if spacing is not None and spacing > extent / 10:
        raise ValueError(f"{name}: spacing {spacing:g} {mesh.unit} is too coarse for a surface {extent:.3g} "
                         f"{mesh.unit} across (at most {extent / 10:.3g}: ten grid points across); "
                         f"omit it to have one chosen from the mesh")
    return surface_level_set(mesh, spacing, max_memory=max_memory, channels=channels, extra_bytes=extra_bytes,
                             bytes_per_channel=bytes_per_channel)


def fold_warnings(levelset, threshold=0.01):
    """Plain-language warnings about the folds the band does not resolve (a SurfaceLevelSet)."""
    s = levelset.fold_summary()
    out = []
    if s["fraction_vertices_unresolved"] > threshold:
        out.append(f"{100 * s['fraction_vertices_unresolved']:.1f}% of the vertices have the opposite bank of a "
                   f"fold closer than 4 grid spacings ({levelset.spacing:g} {levelset.unit}): the grid does not "
                   f"resolve the surface there; stencils are kept on their own bank by the normal tags, but "
                   f"accuracy is lower (a finer spacing helps)")
    if s["fraction_band_nodes_at_contact"] > threshold:
        out.append(f"{100 * s['fraction_band_nodes_at_contact']:.1f}% of the band's nodes touch a node of the "
                   f"opposite bank")
    return out


def levelset_arrays(levelset):
    """The ``/levelset/`` content of a SurfaceLevelSet: per part, the grid, band indices, signed
    distance, closest faces and half-width."""
    out = {}
    for part, ls in zip(levelset.parts, levelset.levelsets):
        band = ls.band
        out[part.name] = {"origin": band.grid.origin, "spacing": band.grid.spacing, "shape": band.grid.shape,
                          "band_indices": band.flat, "values": ls.distance, "unit": ls.unit,
                          "closest_face": ls.closest_face, "half_width": np.float64(ls.half_width),
                          "vertices": part.vertices}
    return out


class Regularizer:
    """Regularize one frame of vertex values on a mesh's level set; picklable, so that workers can run it.

    Vertex values go to the band (constant along the normals, barycentric on the
    closest face), the flow runs for the given time, and the band values are
    sampled back at the vertices (cubic interpolation, normal tags keeping the
    banks of a fold apart).

    Parameters
    ----------
    levelset : cortexflow.mesh.MeshLevelSet
    flow : str
        'heat', 'isotropic', 'beltrami', 'tv' or 'pharmonic'.
    time : float, optional
        Diffusion time in (mesh unit)^2.
    fwhm : float, optional
        For the heat flow instead of ``time``: the FWHM of the equivalent Gaussian kernel.
    beta, p, epsilon : float, optional
        Flow parameters (see :func:`cortexflow.flows.flow_from_name`).
    constraint : {'none', 'tangent', 'unit'}
        Constraint on the values (:mod:`cortexflow.flows.constraints`): vectors tangent
        to the surface (m = 3), or unit vectors.
    max_steps : int
        Refuse a frame whose flow needs more time steps (see :func:`cortexflow.regularize`).
    tolerance : float, optional
        Steps chosen for this time-integration error (see :func:`cortexflow.regularize`).
    scheme : str, optional
        Time integrator (:data:`cortexflow.flows.INTEGRATORS`; default: the flow's).
    max_stages : int
        Most RKL2 stages per step when the steps are chosen automatically (:func:`cortexflow.regularize`):
        more give fewer, longer steps, whose time error grows like the step squared.

    Examples
    --------
    >>> reg = Regularizer(levelset, "beltrami", time=4.0, beta=1.0)   # doctest: +SKIP
    >>> smoothed, diagnostics = reg(frame)                             # doctest: +SKIP
    """

    def __init__(self, levelset, flow, *, time=None, fwhm=None, beta=None, p=None, epsilon=None, constraint="none",
                 max_steps=MAX_STEPS, tolerance=None, scheme=None, max_stages=DEFAULT_MAX_STAGES):
        from ..mesh.smoothing import flow_and_time

        self.flow, self.time = flow_and_time(flow, time, fwhm, beta=beta, p=p, epsilon=epsilon, where="Regularizer")
        check_option("constraint", constraint, _constraints.CONSTRAINTS.names, "Regularizer")
        self.constraint = constraint
        self.max_steps = int(max_steps)
        self.tolerance = tolerance
        self.max_stages = check_number("max_stages", max_stages, minimum=2, integer=True, where="Regularizer")
        self.scheme = None if scheme is None else _integrators.INTEGRATORS.get(scheme, "Regularizer").name
        self.levelset = levelset
        self.parameters = {"flow": flow, "time": self.time, "fwhm": fwhm, "constraint": constraint,
                           "tolerance": tolerance, "max_stages": self.max_stages,
                           "spacing": levelset.spacing,
                           "unit": levelset.unit, **{k: v for k, v in self.flow.parameters().items()},
                           **({} if scheme is None else {"scheme": scheme})}

    def __call__(self, frame):
        """Regularize one (V, m) frame; returns (values (V, m), diagnostics dict)."""
        from ..mesh.smoothing import regularize_vertices

        values, results = regularize_vertices(self.levelset, np.asarray(frame, dtype=float)[None], self.flow,
                                              self.time, constraint=_constraints.constraint_from_names(self.constraint),
                                              max_steps=self.max_steps, tolerance=self.tolerance,
                                              scheme=self.scheme, max_stages=self.max_stages)
        return values[0], _diagnostics(results)


def _diagnostics(results):
    """One frame's diagnostics from its runs, one per part of the surface: the energy is additive over the
    parts (each curve on the first part's times), steps and residuals the largest, seconds the sum."""
    if not results:  # every vertex outside the mask
        return {"energy_initial": np.nan, "energy_final": np.nan, "seconds": 0.0, "steps": 0, "residual": np.nan,
                "energy": np.empty(0), "energy_time": np.empty(0)}
    times = np.asarray(results[0].times, dtype=float)
    energy = np.zeros(times.shape)
    for res in results:
        t, e = np.asarray(res.times, dtype=float), np.asarray(res.energies, dtype=float)
        energy = energy + (np.interp(times, t, e) if e.size else np.nan)
    residuals = np.concatenate([np.asarray(r.residuals, dtype=float) for r in results])
    return {"energy_initial": energy[0] if energy.size else np.nan,
            "energy_final": energy[-1] if energy.size else np.nan,
            "seconds": float(sum(r.seconds for r in results)), "steps": max(r.steps for r in results),
            "residual": residuals.max() if residuals.size else np.nan,
            "energy": energy, "energy_time": times}


@dataclass
class OutputFile:
    """One output file: where, what identifies its run, and its static content (everything but the maps).

    Attributes
    ----------
    path : Path
        The ``.h5`` file; it appears only when every frame is done.
    key : str
        Hash of everything that determines the result; a partial file left by an
        interrupted run with the same key is resumed, keeping its finished frames.
    config : dict
        Full configuration, stored in the file.
    mesh : Mesh
    n_frames : int
    inputs : dict
        ``{role: path}`` of input files (hashed into the file).
    times : (T,) array, optional
        Frame times in seconds.
    sensors : dict, optional
        ``names``, ``positions`` (metres) and optionally ``data`` (T, C), ``sfreq``,
        ``distance_to_surface`` and ``distance_to_scalp`` (C,) (metres, the coregistration check's),
        ``attrs`` (the check's thresholds, stored as attributes of ``/sensors``).
    levelset : SurfaceLevelSet, optional
        Stored under ``/levelset`` (one part) or ``/levelsets/<part>``.
    warnings : list of str
    dtype : {'float64', 'float32'}
        Storage type of the maps.
    compress : bool
        gzip the maps when publishing.
    overwrite : bool
    """

    path: Path
    key: str
    config: dict
    mesh: object
    n_frames: int
    inputs: dict = field(default_factory=dict)
    times: np.ndarray | None = None
    sensors: dict | None = None
    levelset: object = None
    warnings: list = field(default_factory=list)
    dtype: str = "float64"
    compress: bool = False
    overwrite: bool = False


@dataclass
class StoredMap:
    """A map whose frames are known without a per-frame computation.

    ``block(start, stop)`` gives frames ``start:stop`` as (k, V, m); with ``factors``
    (``spatial`` (V, r), ``temporal`` (r, T)[, singular values]) the block function is
    their product and the factors are stored too. ``diagnostics``: arrays stored under
    ``/diagnostics/<name>/`` (e.g. the flow's energy curve of a joint run).
    """

    name: str
    unit: str
    step: str
    parameters: dict
    n_components: int = 1
    block: Callable | None = None
    factors: tuple | None = None
    attrs: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)

    def frames(self, start, stop):
        if self.block is not None:
            return self.block(start, stop)
        return factor_frames(*self.factors[:2], start, stop)


@dataclass
class ComputedMap:
    """A map computed frame by frame: ``func(source(i)) -> (values (V, m), diagnostics)`` on a backend
    (``func`` picklable for the parallel ones, e.g. a :class:`Regularizer`)."""

    name: str
    unit: str
    step: str
    parameters: dict
    func: Callable
    source: Callable
    energy_samples: int = 32
    attrs: dict = field(default_factory=dict)


def _write_static(w, out: OutputFile, maps, computed):
    mesh = out.mesh
    parts = (mesh.part_names, mesh.part_of) if mesh.part_of is not None else None
    w.write_surface(mesh.vertices, mesh.faces, unit=mesh.unit, parts=parts)
    if out.sensors is not None:
        s = out.sensors
        w.write_sensors(s["names"], s["positions"], s.get("data"), unit="V", position_unit="m", sfreq=s.get("sfreq"),
                        extra={k: s[k] for k in ("distance_to_surface", "distance_to_scalp") if k in s},
                        attrs=s.get("attrs"))
    if out.times is not None:
        w.write_times(out.times)
    if out.levelset is not None:
        arrays = levelset_arrays(out.levelset)
        for part, a in arrays.items():
            w.write_levelset(**a, part=None if len(arrays) == 1 else part)
    V = len(mesh.vertices)
    for m in maps:
        w.create_map(m.name, out.n_frames, V, m.n_components, unit=m.unit, step=m.step, parameters=m.parameters,
                     attrs=m.attrs)
        if m.factors is not None:
            w.write_factors(m.name, *m.factors)
        for key, value in m.diagnostics.items():
            w.write_diagnostics_array(m.name, key, value)
    if computed is not None:
        probe = np.asarray(computed.source(0))
        if probe.ndim != 2 or probe.shape[0] != V:
            raise ValueError(f"write_maps: frames must be (V, m) with V = {V}, got {probe.shape}")
        w.create_map(computed.name, out.n_frames, V, probe.shape[1], unit=computed.unit, step=computed.step,
                     parameters=computed.parameters, diagnostics=True, energy_samples=computed.energy_samples,
                     attrs=computed.attrs)
    w.set_warnings(list(out.warnings))
    w.mark_ready()


def write_maps(out: OutputFile, maps=(), computed: ComputedMap | None = None, *, backend="serial", workers=None,
               scheduler=None, quiet=False, on_frame=None, block=128):
    """Stream maps into a resumable HDF5 file: stored maps block by block, a computed map frame by frame.

    Parameters
    ----------
    out : OutputFile
    maps : sequence of StoredMap
        Written ``block`` frames at a time as they are formed (never a whole (T, V) array).
    computed : ComputedMap, optional
        Computed on ``backend`` (see :func:`cortexflow.pipeline.backends.run_frames`).
    on_frame : callable, optional
        ``on_frame(i)`` after frame ``i`` of the computed map is safely on disk.

    Returns
    -------
    Path
        The published file.
    """
    with Writer(out.path, key=out.key, config=out.config, inputs=out.inputs, overwrite=out.overwrite,
                dtype=out.dtype, compress=out.compress) as w:
        if not w.resumed:
            _write_static(w, out, maps, computed)
        # the maps' storage is allocated but sparse: refuse now rather than fail at a later frame
        check_free_space(w.path.parent, w.storage_needed(), str(w.path))
        for m in maps:
            done = w.done(m.name)
            for start in range(0, out.n_frames, block):
                stop = min(out.n_frames, start + block)
                if not done[start:stop].all():
                    w.write_frames(m.name, start, m.frames(start, stop))
        if computed is not None:
            def store(i, values, diag):
                w.write_frame(computed.name, i, values, diag)
                if on_frame is not None:
                    on_frame(i)

            run_frames(computed.func, computed.source, np.flatnonzero(~w.done(computed.name)), store,
                       backend=backend, workers=workers, scheduler=scheduler, quiet=quiet, total=out.n_frames,
                       desc=computed.name)
        return w.finish()


def render(h5_path, *, report=True, figures=True, warnings=None, summary=None, title=None):
    """Write the PNG figures (``OUT_maps.png``, ``OUT_energy_<map>.png``) and the HTML report (``OUT.html``).

    Returns
    -------
    dict
        ``{"report": Path or None, "figures": [Path, ...]}``.
    """
    from ..viz.figures import save
    from ..viz.report import result_figures, write_report

    h5_path = Path(h5_path)
    made = {"report": None, "figures": []}
    writing = None
    try:
        if figures:
            stem = h5_path.with_suffix("")
            for name, fig in result_figures(h5_path).items():
                writing = Path(f"{stem}_{name}.png")
                made["figures"].append(save(fig, writing))
        if report:
            writing = h5_path.with_suffix(".html")
            made["report"] = write_report(h5_path, warnings=warnings, summary=summary, title=title)
    except OSError as err:  # a full disk or a read-only directory: no half-written figure or report stays
        if writing is not None:
            writing.unlink(missing_ok=True)
        raise storage_error(writing, err, f" (the results are complete in {h5_path})") from None
    return made
