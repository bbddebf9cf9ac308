"""The steps of a cortexflow pipeline, each usable alone from Python.

================================  ===================================================
step                              what it does
================================  ===================================================
:func:`load_mesh`                 a mesh file, or a built-in fsaverage5 surface
:func:`load_values`               per-vertex data as a (T, V, m) array
:func:`load_montage`              electrode positions (MNE name or file)
:func:`load_signals`              EEG recordings, channels x time, in volts
:func:`sensor_operator`           the (V, C) operator carrying sensors onto vertices
:func:`build_levelset`            the narrow-band level set of the mesh
:class:`Regularizer`              one frame (V, m) -> regularized frame, picklable
:func:`write_maps`                frames -> resumable HDF5 file, on any backend
:func:`render`                    PNG figures and the HTML report of an HDF5 file
================================  ===================================================

Frames are (V, m) arrays: V vertices, m channels per vertex (1 for EEG
potentials or a thickness map, 3 for a vector field).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..flows import constraints as _constraints
from ..io import Writer
from ..utils import check_option
from .backends import run_frames

__all__ = [
    "BUILTIN_PREFIX",
    "load_mesh",
    "load_values",
    "load_montage",
    "load_signals",
    "sensor_operator",
    "build_levelset",
    "fold_warnings",
    "levelset_arrays",
    "Regularizer",
    "write_maps",
    "render",
]

BUILTIN_PREFIX = "fsaverage5:"
_FS_SURFACES = {"pial": "pial", "white": "white_matter", "inflated": "inflated", "sphere": "sphere"}
_FS_MAPS = {"thickness": "thickness", "sulc": "sulcal", "curv": "curvature", "area": "area"}
_HEMIS = {"left": "left", "right": "right", "lh": "left", "rh": "right"}


def _split_builtin(name, table, what):
    spec = name[len(BUILTIN_PREFIX):]
    kind, _, hemi = spec.rpartition("_")
    if kind not in table or hemi not in _HEMIS:
        raise ValueError(f"{name!r}: expected {BUILTIN_PREFIX}<{what}>_<hemi> with <{what}> one of "
                         f"{', '.join(table)} and <hemi> one of left, right (e.g. {BUILTIN_PREFIX}"
                         f"{next(iter(table))}_left)")
    return table[kind], _HEMIS[hemi]


def load_mesh(path, *, unit="mm"):
    """Read a surface.

    Parameters
    ----------
    path : str or Path
        A mesh file (see :func:`cortexflow.mesh.read_mesh`), or a built-in surface
        ``fsaverage5:<pial|white|inflated|sphere>_<left|right>`` (nilearn's, in mm).
    unit : str
        Length unit of the file's coordinates.

    Returns
    -------
    cortexflow.mesh.Mesh
    """
    from ..mesh import Mesh, read_mesh

    path = str(path)
    if path.startswith(BUILTIN_PREFIX):
        from nilearn import datasets

        kind, hemi = _split_builtin(path, _FS_SURFACES, "surface")
        part = datasets.load_fsaverage("fsaverage5")[kind].parts[hemi]
        return Mesh(np.asarray(part.coordinates, dtype=float), np.asarray(part.faces, dtype=np.int64), "mm", path)
    return read_mesh(path, unit=unit)


def load_values(path, mesh):
    """Per-vertex data for ``mesh`` as (T, V, m).

    Parameters
    ----------
    path : str or Path
        NPY, CSV, GIFTI or FreeSurfer morphometry file (see
        :func:`cortexflow.mesh.read_vertex_values`), or a built-in fsaverage5 map
        ``fsaverage5:<thickness|sulc|curv|area>_<left|right>``.
    mesh : Mesh
    """
    from ..mesh import read_vertex_values
    from ..mesh.smoothing import as_frames

    path = str(path)
    if path.startswith(BUILTIN_PREFIX):
        from nilearn import datasets

        kind, hemi = _split_builtin(path, _FS_MAPS, "map")
        values = datasets.load_fsaverage_data("fsaverage5", "pial", kind).data.parts[hemi]
    else:
        values = read_vertex_values(path, n_vertices=len(mesh.vertices))
    return as_frames(values, len(mesh.vertices), name=path)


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


def build_levelset(mesh, *, spacing=None):
    """The narrow-band level set of a closed mesh (see :func:`cortexflow.mesh.mesh_level_set`).

    Parameters
    ----------
    mesh : Mesh
    spacing : float, optional
        Grid spacing in mesh units (default: chosen from the mesh's edges and folds);
        at most a tenth of the mesh's smallest extent.

    Returns
    -------
    cortexflow.mesh.MeshLevelSet
    """
    from ..mesh import mesh_level_set

    name = mesh.source or "mesh"
    extent = float(np.min(np.ptp(mesh.vertices, axis=0)))
    if spacing is not None and spacing > extent / 10:
        raise ValueError(f"{name}: spacing {spacing:g} {mesh.unit} is too coarse for a surface {extent:.3g} "
                         f"{mesh.unit} across (at most {extent / 10:.3g}: ten grid points across); "
                         f"omit it to have one chosen from the mesh")
    return mesh_level_set(mesh.vertices, mesh.faces, spacing, unit=mesh.unit, name=name)


def fold_warnings(levelset, threshold=0.01):
    """Plain-language warnings about the folds the band does not resolve."""
    s = levelset.folds.summary()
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
    """The ``/levelset/`` content of a MeshLevelSet (grid, band indices, signed distance, closest points)."""
    band = levelset.band
    return {"origin": band.grid.origin, "spacing": band.grid.spacing, "shape": band.grid.shape,
            "band_indices": band.flat, "values": levelset.distance, "unit": levelset.unit,
            "closest_face": levelset.closest_face, "half_width": np.float64(levelset.half_width)}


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

    Examples
    --------
    >>> reg = Regularizer(levelset, "beltrami", time=4.0, beta=1.0)   # doctest: +SKIP
    >>> smoothed, diagnostics = reg(frame)                             # doctest: +SKIP
    """

    def __init__(self, levelset, flow, *, time=None, fwhm=None, beta=None, p=None, epsilon=None, constraint="none"):
        from ..mesh.smoothing import flow_and_time

        self.flow, self.time = flow_and_time(flow, time, fwhm, beta=beta, p=p, epsilon=epsilon, where="Regularizer")
        check_option("constraint", constraint, _constraints.CONSTRAINTS.names, "Regularizer")
        self.constraint = constraint
        self.levelset = levelset
        self.parameters = {"flow": flow, "time": self.time, "fwhm": fwhm, "constraint": constraint,
                           "spacing": levelset.spacing,
                           "unit": levelset.unit, **{k: v for k, v in self.flow.parameters().items()}}

    def __call__(self, frame):
        """Regularize one (V, m) frame; returns (values (V, m), diagnostics dict)."""
        from ..mesh.smoothing import regularize_vertices

        values, (res,) = regularize_vertices(self.levelset, np.asarray(frame, dtype=float)[None], self.flow,
                                             self.time, constraint=_constraints.constraint_from_names(self.constraint))
        energies = np.asarray(res.energies, dtype=float)
        residuals = np.asarray(res.residuals, dtype=float)
        diag = {"energy_initial": energies[0] if energies.size else np.nan,
                "energy_final": energies[-1] if energies.size else np.nan,
                "seconds": res.seconds, "steps": res.steps,
                "residual": residuals.max() if residuals.size else np.nan,
                "energy": energies, "energy_time": np.asarray(res.times, dtype=float)}
        return values[0], diag


def write_maps(output, *, key, config, mesh, n_frames, frame, func, maps, result, times=None, inputs=None,
               sensors=None, levelset=None, warnings=(), backend="serial", workers=None, scheduler=None,
               overwrite=False, quiet=False, energy_samples=32, on_frame=None):
    """Compute every frame with ``func`` and stream the results into a resumable HDF5 file.

    Parameters
    ----------
    output : path-like
        The ``.h5`` file; it appears only when every frame is done.
    key : str
        Hash of everything that determines the result; a partial file left by an
        interrupted run with the same key is resumed, keeping its finished frames.
    config : dict
        Full configuration, stored in the file.
    mesh : Mesh
    n_frames : int
    frame : callable
        ``frame(i) -> (V, m)`` input of frame ``i`` (computed lazily, in this process).
    func : callable
        ``func(frame) -> (values (V, m), diagnostics dict)``; picklable for the
        parallel backends (e.g. a :class:`Regularizer`).
    maps : dict
        ``{name: (frame_fn, unit, step, parameters)}`` of maps stored as they are
        (e.g. the input, a ground truth); ``frame_fn(i) -> (V, m')``.
    result : tuple
        ``(name, unit, step, parameters)`` of the map ``func`` makes.
    times : (T,) array, optional
        Frame times in seconds.
    inputs : dict, optional
        ``{role: path}`` of input files (hashed into the file).
    sensors : dict, optional
        ``names``, ``positions`` (metres) and optionally ``data`` (T, C), ``sfreq``.
    levelset : dict, optional
        Arrays for ``/levelset/`` (``origin``, ``spacing``, ``shape``, ``band_indices``,
        ``values`` and extras).
    warnings : sequence of str
    backend, workers, scheduler
        See :func:`cortexflow.pipeline.backends.run_frames`.
    overwrite : bool
    quiet : bool
    energy_samples : int
        Samples of each frame's energy curve kept in ``/diagnostics``.
    on_frame : callable, optional
        ``on_frame(i)`` after frame ``i`` is safely on disk.

    Returns
    -------
    Path
        The published file.
    """
    output = Path(output)
    probe = np.asarray(frame(0))
    V = len(mesh.vertices)
    if probe.ndim != 2 or probe.shape[0] != V:
        raise ValueError(f"write_maps: frames must be (V, m) with V = {V}, got {probe.shape}")
    with Writer(output, key=key, config=config, inputs=inputs, overwrite=overwrite) as w:
        if not w.resumed:
            w.write_surface(mesh.vertices, mesh.faces, unit=mesh.unit)
            if sensors is not None:
                w.write_sensors(sensors["names"], sensors["positions"], sensors.get("data"),
                                unit="V", position_unit="m", sfreq=sensors.get("sfreq"))
            if times is not None:
                w.write_times(times)
            if levelset is not None:
                w.write_levelset(**levelset)
            for name, (fn, unit, step, params) in maps.items():
                w.create_map(name, n_frames, V, np.asarray(fn(0)).shape[1], unit=unit, step=step,
                             parameters=params)
            name, unit, step, params = result
            w.create_map(name, n_frames, V, probe.shape[1], unit=unit, step=step, parameters=params,
                         diagnostics=True, energy_samples=energy_samples)
            w.set_warnings(list(warnings))
            w.mark_ready()
        name = result[0]
        todo = np.flatnonzero(~w.done(name))

        def store(i, values, diag):
            for other, (fn, *_rest) in maps.items():
                w.write_frame(other, i, fn(i))
            w.write_frame(name, i, values, diag)
            if on_frame is not None:
                on_frame(i)

        run_frames(func, frame, todo, store, backend=backend, workers=workers, scheduler=scheduler,
                   quiet=quiet, total=n_frames, desc=name)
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
    if figures:
        stem = h5_path.with_suffix("")
        for name, fig in result_figures(h5_path).items():
            made["figures"].append(save(fig, f"{stem}_{name}.png"))
    if report:
        made["report"] = write_report(h5_path, warnings=warnings, summary=summary, title=title)
    return made

