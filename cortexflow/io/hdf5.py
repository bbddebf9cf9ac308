"""The cortexflow HDF5 format: a versioned, crash-safe writer and a small reader.

A run writes frames into a *partial* file ``OUT.h5.partial`` whose datasets are
allocated in full before the first frame (contiguous, uncompressed), so that
writing a frame never changes HDF5 metadata: a process killed at any instant
leaves every finished frame intact, and the per-map ``done`` mask, written and
flushed after each frame's data, says which ones they are. When all frames are
done the partial file is repacked into a compressed file chunked per frame,
written to ``OUT.h5.tmp`` and renamed into place; only then does ``OUT.h5``
exist. The layout is documented in ``docs/hdf5-format.md``.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .._version import __version__

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "FormatError",
    "OutputExistsError",
    "PartialMismatchError",
    "Writer",
    "Result",
    "MapData",
    "read",
    "frame_rms",
    "describe",
    "sha256",
    "partial_path",
]

FORMAT = "cortexflow"
FORMAT_VERSION = "1.0"
_COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


class FormatError(ValueError):
    """A file is not a cortexflow HDF5 file, or has a format version this reader does not know."""


class OutputExistsError(FileExistsError):
    """The output file exists and overwriting was not asked for."""


class PartialMismatchError(ValueError):
    """A partial file left by an interrupted run was made by a different configuration."""


def sha256(path, chunk=1 << 20) -> str:
    """SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


def partial_path(path) -> Path:
    """Where the partial (resumable) file of output ``path`` lives."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def _tmp_path(path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".tmp")


def _json_attr(value) -> str:
    return json.dumps(value, sort_keys=True, default=_json_default)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot store {type(value).__name__} in a JSON attribute")


def _group(parent, name):
    """``parent[name]``, created if needed, keeping its members in creation order."""
    return parent[name] if name in parent else parent.create_group(name, track_order=True)


def _preallocated(group, name, shape, dtype):
    """A contiguous dataset with all its storage allocated now (writes then touch raw data only).
    Its content is undefined until written."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    # no fill: creating a long recording's file costs nothing (sparse); the done mask says what is valid
    dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
    dcpl.set_obj_track_times(False)
    dtype = np.dtype(dtype)
    space = h5py.h5s.create_simple(tuple(int(s) for s in shape))
    dsid = h5py.h5d.create(group.id, name.encode(), h5py.h5t.py_create(dtype), space, dcpl=dcpl)
    return h5py.Dataset(dsid)


class Writer:
    """Write one cortexflow file, frame by frame, resumably.

    Parameters
    ----------
    path : path-like
        The final output file (``.h5``).
    key : str
        A hash of everything that determines the result (inputs and parameters).
        A partial file is resumed only if its key matches.
    config : dict
        The full configuration, stored as JSON in the root attribute ``config``.
    inputs : dict, optional
        ``{role: file path}`` of the input files; names and SHA-256 are stored.
    overwrite : bool
        Replace an existing output, or a partial file with another key.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``overwrite`` is false.
    PartialMismatchError
        A partial file with a different key exists and ``overwrite`` is false.

    Notes
    -----
    Use :attr:`resumed` to know whether the static content (surface, sensors,
    times, level set, map declarations) is already there; otherwise write it and
    call :meth:`mark_ready` before the first frame. :meth:`finish` publishes the
    file; :meth:`discard` removes everything written.
    """

    def __init__(self, path, *, key, config, inputs=None, overwrite=False):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.key = str(key)
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"{self.path}: output directory {self.path.parent} does not exist")
        if self.path.exists() and not overwrite:
            raise OutputExistsError(f"{self.path}: output exists; pass overwrite (--overwrite) to replace it")
        self.resumed = False
        if self.partial.exists():
            found = _partial_key(self.partial)
            if found == self.key:
                self.resumed = True
            elif not overwrite and found is not None:
                raise PartialMismatchError(
                    f"{self.partial}: an interrupted run with a different configuration left this file; "
                    "pass overwrite (--overwrite) to discard it and start again"
                )
            else:  # unreadable, or set up only half-way, or overwrite asked: start afresh
                self.partial.unlink()
        if self.resumed:
            self._file = h5py.File(self.partial, "r+", track_order=True)
        else:
            self._file = h5py.File(self.partial, "w", track_order=True)
            self._write_root(config, inputs or {})

    # -- static content ---------------------------------------------------
    def _write_root(self, config, inputs):
        attrs = self._file.attrs
        attrs["format"] = FORMAT
        attrs["format_version"] = FORMAT_VERSION
        attrs["cortexflow_version"] = __version__
        attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        attrs["config"] = _json_attr(config)
        attrs["inputs"] = _json_attr(
            {role: {"name": Path(p).name, "path": str(p), "sha256": sha256(p)} for role, p in inputs.items()}
        )
        attrs["run_key"] = self.key
        attrs["ready"] = False

    def write_surface(self, vertices, faces, unit="mm"):
        """``/surface/vertices`` (V, 3) float64 and ``/surface/faces`` (F, 3) int64, with ``unit``."""
        g = _group(self._file, "surface")
        g.attrs["unit"] = unit
        g.create_dataset("vertices", data=np.asarray(vertices, dtype=np.float64))
        g.create_dataset("faces", data=np.asarray(faces, dtype=np.int64))

    def write_sensors(self, names, positions, data=None, *, unit="V", position_unit="m", sfreq=None):
        """``/sensors/names``, ``/sensors/positions`` (C, 3) and ``/sensors/data`` (T, C)."""
        g = _group(self._file, "sensors")
        g.create_dataset("names", data=np.array([str(n) for n in names], dtype=h5py.string_dtype()))
        pos = g.create_dataset("positions", data=np.asarray(positions, dtype=np.float64))
        pos.attrs["unit"] = position_unit
        if data is not None:
            d = g.create_dataset("data", data=np.asarray(data, dtype=np.float64))
            d.attrs["unit"] = unit
            d.attrs["sampling_rate"] = float(sfreq) if sfreq is not None else np.nan

    def write_times(self, times):
        """``/times`` (T,) in seconds."""
        d = self._file.create_dataset("times", data=np.asarray(times, dtype=np.float64))
        d.attrs["unit"] = "s"

    def write_levelset(self, origin, spacing, shape, band_indices, values, *, unit="mm", **extra):
        """``/levelset/``: the grid, the band's flat indices and the level-set values at them.

        ``extra`` arrays (e.g. ``closest`` points, ``normals``) are stored beside them.
        """
        g = _group(self._file, "levelset")
        g.attrs["unit"] = unit
        g.create_dataset("origin", data=np.asarray(origin, dtype=np.float64))
        g.create_dataset("spacing", data=np.asarray(spacing, dtype=np.float64))
        g.create_dataset("shape", data=np.asarray(shape, dtype=np.int64))
        g.create_dataset("band_indices", data=np.asarray(band_indices, dtype=np.int64))
        g.create_dataset("values", data=np.asarray(values, dtype=np.float64))
        for name, value in extra.items():
            g.create_dataset(name, data=np.asarray(value))

    def create_map(self, name, n_frames, n_vertices, n_components=1, *, unit="", step="", parameters=None,
                   diagnostics=False, energy_samples=0):
        """Declare ``/maps/<name>/data`` (T, V, m), its ``done`` mask and, if asked, its diagnostics
        (``/diagnostics/<name>/``: per-frame scalars, and energy curves of ``energy_samples`` samples)."""
        g = _group(_group(self._file, "maps"), name)
        data = _preallocated(g, "data", (n_frames, n_vertices, n_components), np.float64)
        data.attrs["unit"] = unit
        _preallocated(g, "done", (n_frames,), np.uint8)
        g.attrs["unit"] = unit
        g.attrs["step"] = step
        g.attrs["parameters"] = _json_attr(parameters or {})
        if not diagnostics:
            return
        d = _group(_group(self._file, "diagnostics"), name)
        for column in ("energy_initial", "energy_final", "residual", "seconds", "steps"):
            _preallocated(d, column, (n_frames,), np.float64)
        if energy_samples:
            _preallocated(d, "energy", (n_frames, energy_samples), np.float64)
            _preallocated(d, "energy_time", (n_frames, energy_samples), np.float64)

    def set_warnings(self, warnings):
        """Store the run's warnings (list of str) in the root attribute ``warnings``."""
        self._file.attrs["warnings"] = _json_attr([str(w) for w in warnings])

    def mark_ready(self):
        """Declare the static content complete; frames may follow (and be resumed)."""
        self._file.attrs["ready"] = True
        self._file.flush()

    # -- frames -----------------------------------------------------------
    def done(self, name) -> np.ndarray:
        """Boolean mask (T,) of finished frames of map ``name``."""
        return self._file["maps"][name]["done"][...].astype(bool)

    def write_frame(self, name, index, values, diagnostics=None):
        """Write frame ``index`` of map ``name`` (V, m), then its diagnostics, then mark it done.

        ``diagnostics`` may hold ``energy_initial``, ``energy_final``, ``residual``,
        ``seconds``, ``steps`` (scalars) and ``energy`` / ``energy_time`` (curves,
        resampled to the declared number of samples).
        """
        g = self._file["maps"][name]
        data = g["data"]
        values = np.asarray(values, dtype=np.float64).reshape(data.shape[1:])
        data[index] = values
        if diagnostics:
            self._write_diagnostics(name, index, diagnostics)
        g["done"][index] = 1
        self._file.flush()

    def _write_diagnostics(self, name, index, diag):
        d = self._file["diagnostics"][name]
        for column, value in diag.items():
            if column in ("energy", "energy_time"):
                continue
            if column in d and value is not None:
                d[column][index] = float(value)
        if "energy" in d and diag.get("energy") is not None:
            k = d["energy"].shape[1]
            curve = np.asarray(diag["energy"], dtype=float)
            t = np.asarray(diag.get("energy_time", np.arange(curve.size)), dtype=float)
            if curve.size:
                grid = np.linspace(t[0], t[-1], k)
                d["energy"][index] = np.interp(grid, t, curve)
                d["energy_time"][index] = grid

    # -- publishing -------------------------------------------------------
    def finish(self) -> Path:
        """Repack into a compressed file chunked per frame and rename it into place.

        Raises ``RuntimeError`` if a declared map has frames that are not done.
        """
        for name in self._file.get("maps", {}):
            mask = self.done(name)
            if not mask.all():
                raise RuntimeError(f"{self.path}: map {name!r} has {int((~mask).sum())} unfinished frames")
        self._file.attrs["complete"] = True
        self._file.flush()
        tmp = _tmp_path(self.path)
        try:
            with h5py.File(tmp, "w", track_order=True) as out:
                _repack(self._file, out)
            self._file.close()
            os.replace(tmp, self.path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self.partial.unlink()
        return self.path

    def close(self):
        """Close without publishing (the partial file stays, to be resumed)."""
        if self._file.id.valid:
            self._file.close()

    def discard(self):
        """Close and delete everything this writer wrote."""
        self.close()
        self.partial.unlink(missing_ok=True)
        _tmp_path(self.path).unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        # an error inside the block removes the half-written file; Ctrl-C keeps it for resume
        if exc_type is not None and not issubclass(exc_type, KeyboardInterrupt):
            self.discard()
        else:
            self.close()
        return False


def _partial_key(path):
    """The run key of a usable partial file, or None if it is unreadable or was never made ready."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT or not bool(f.attrs.get("ready", False)):
                return None
            return str(f.attrs["run_key"])
    except (OSError, KeyError):
        return None


def _repack(src, dst):
    """Copy ``src`` into ``dst`` (in creation order); (T, V, m) map data chunked one frame per chunk, compressed."""
    for k, v in src.attrs.items():
        dst.attrs[k] = v
    for name, obj in src.items():
        if isinstance(obj, h5py.Group):
            _repack(obj, _group(dst, name))
            continue
        if obj.ndim == 3 and obj.parent.parent.name == "/maps":
            out = dst.create_dataset(name, shape=obj.shape, dtype=obj.dtype,
                                     chunks=(1,) + obj.shape[1:], **_COMPRESSION)
            for i in range(obj.shape[0]):  # one frame at a time: memory stays bounded
                out[i] = obj[i]
        elif obj.size >= 1024:
            out = dst.create_dataset(name, data=obj[...], **_COMPRESSION)
        else:
            out = dst.create_dataset(name, data=obj[...])
        for k, v in obj.attrs.items():
            out.attrs[k] = v


# -- reading ----------------------------------------------------------------
@dataclass
class MapData:
    """One map: ``data`` (T, V, m) with its unit and the step and parameters that made it."""

    name: str
    data: np.ndarray
    unit: str
    step: str
    parameters: dict
    done: np.ndarray
    diagnostics: dict = field(default_factory=dict)


@dataclass
class Result:
    """Everything in a cortexflow file, as numpy arrays.

    Attributes
    ----------
    path : Path
    format_version, cortexflow_version, created : str
    complete : bool
        False for a partial file of an interrupted run.
    config : dict
        The full configuration of the run.
    inputs : dict
        ``{role: {"name", "path", "sha256"}}``.
    warnings : list of str
    vertices, faces : ndarray or None
        The surface, in ``surface_unit``.
    sensors : dict or None
        ``names``, ``positions`` and, if stored, ``data`` (T, C), ``unit``, ``sampling_rate``.
    times : ndarray or None
        (T,) seconds.
    maps : dict of MapData
    levelset : dict of ndarray or None
    """

    path: Path
    format_version: str
    cortexflow_version: str
    created: str
    complete: bool
    config: dict
    inputs: dict
    warnings: list = field(default_factory=list)
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    surface_unit: str | None = None
    sensors: dict | None = None
    times: np.ndarray | None = None
    maps: dict = field(default_factory=dict)
    levelset: dict | None = None


def read(path, *, maps=None, frames=None) -> Result:
    """Read a cortexflow HDF5 file (complete or partial).

    Parameters
    ----------
    path : path-like
    maps : iterable of str, optional
        Names of the maps to load (default: all).
    frames : int, slice or increasing sequence of int, optional
        Frames of the map data and of ``/sensors/data`` to load (default: all);
        ``times``, ``done`` masks and diagnostics are always whole. For long
        recordings this keeps memory bounded, as does slicing ``/maps/<name>/data``
        with h5py.

    Raises
    ------
    FormatError
        The file is not HDF5, is not a cortexflow file, or has an unknown major version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise FormatError(f"{path}: not an HDF5 file ({err})") from None
    with f:
        attrs = f.attrs
        if attrs.get("format") != FORMAT:
            raise FormatError(f"{path}: not a cortexflow file (root attribute 'format' is "
                              f"{attrs.get('format')!r}, expected {FORMAT!r})")
        version = str(attrs.get("format_version", ""))
        if version.split(".")[0] != FORMAT_VERSION.split(".")[0]:
            raise FormatError(f"{path}: format_version {version!r} is not readable by this reader "
                              f"(knows {FORMAT_VERSION})")
        sel = slice(None) if frames is None else ([frames] if isinstance(frames, (int, np.integer)) else frames)
        res = Result(
            path=path,
            format_version=version,
            cortexflow_version=str(attrs.get("cortexflow_version", "")),
            created=str(attrs.get("created", "")),
            complete=bool(attrs.get("complete", False)),
            config=json.loads(attrs.get("config", "{}")),
            inputs=json.loads(attrs.get("inputs", "{}")),
            warnings=json.loads(attrs.get("warnings", "[]")),
        )
        if "surface" in f:
            res.vertices = f["surface/vertices"][...]
            res.faces = f["surface/faces"][...]
            res.surface_unit = str(f["surface"].attrs.get("unit", ""))
        if "sensors" in f:
            s = f["sensors"]
            res.sensors = {
                "names": [n.decode() if isinstance(n, bytes) else str(n) for n in s["names"][...]],
                "positions": s["positions"][...],
                "position_unit": str(s["positions"].attrs.get("unit", "")),
            }
            if "data" in s:
                res.sensors.update(data=s["data"][sel], unit=str(s["data"].attrs.get("unit", "")),
                                   sampling_rate=float(s["data"].attrs.get("sampling_rate", np.nan)))
        if "times" in f:
            res.times = f["times"][...]
        if "levelset" in f:
            res.levelset = {k: v[...] for k, v in f["levelset"].items()}
            res.levelset["unit"] = str(f["levelset"].attrs.get("unit", ""))
        wanted = None if maps is None else set(maps)
        for name, g in f.get("maps", {}).items():
            if wanted is not None and name not in wanted:
                continue
            diag = {}
            if "diagnostics" in f and name in f["diagnostics"]:
                diag = {k: v[...] for k, v in f["diagnostics"][name].items()}
            res.maps[name] = MapData(
                name=name,
                data=g["data"][sel],
                unit=str(g.attrs.get("unit", "")),
                step=str(g.attrs.get("step", "")),
                parameters=json.loads(g.attrs.get("parameters", "{}")),
                done=g["done"][...].astype(bool),
                diagnostics=diag,
            )
        if wanted is not None and wanted - set(res.maps):
            raise KeyError(f"{path}: no map named {sorted(wanted - set(res.maps))}; has {sorted(res.maps)}")
    return res


def frame_rms(path, name, block=64) -> np.ndarray:
    """Root-mean-square of every frame of map ``name`` (T,), read ``block`` frames at a time."""
    with h5py.File(path, "r") as f:
        data = f["maps"][name]["data"]
        out = np.empty(data.shape[0])
        for start in range(0, data.shape[0], block):
            chunk = data[start:start + block]
            out[start:start + len(chunk)] = np.sqrt(np.mean(chunk.reshape(len(chunk), -1) ** 2, axis=1))
    return out


def _shape(a):
    return " x ".join(str(n) for n in np.shape(a))


def describe(path) -> str:
    """What a cortexflow file holds, in words (what ``cortexflow inspect`` prints)."""
    res = read(path)
    lines = [f"{res.path}: cortexflow file, format {res.format_version}, written by cortexflow "
             f"{res.cortexflow_version} on {res.created} (UTC)"]
    if not res.complete:
        lines.append("  PARTIAL: an interrupted run; `cortexflow run` with the same configuration resumes it")
    for role, info in res.inputs.items():
        lines.append(f"  input {role}: {info['name']} (sha256 {info['sha256'][:16]}...)")
    if res.vertices is not None:
        lines.append(f"  surface: {len(res.vertices)} vertices, {len(res.faces)} triangles, in {res.surface_unit}")
    if res.sensors:
        s = res.sensors
        more = ", ..." if len(s["names"]) > 6 else ""
        text = f"  sensors: {len(s['names'])} channels ({', '.join(s['names'][:6])}{more})"
        if "data" in s:
            text += f", signals {_shape(s['data'])} (time x channels) in {s['unit']} at {s['sampling_rate']:g} Hz"
        lines.append(text)
    if res.times is not None and len(res.times):
        lines.append(f"  times: {len(res.times)} frames from {res.times[0]:.4g} s to {res.times[-1]:.4g} s")
    if res.levelset:
        ls = res.levelset
        grid = " x ".join(map(str, ls["shape"].tolist()))
        lines.append(f"  level set: {len(ls['band_indices'])} band points of a {grid} grid, "
                     f"spacing {ls['spacing'].tolist()} {ls['unit']}")
    for m in res.maps.values():
        done = int(m.done.sum())
        lines.append(f"  map {m.name!r}: {_shape(m.data)} (frames x vertices x channels)"
                     f"{' in ' + m.unit if m.unit else ''}, made by step {m.step!r}"
                     f"{'' if done == len(m.done) else f', {done} of {len(m.done)} frames done'}")
        if m.parameters:
            lines.append(f"    parameters: {json.dumps(m.parameters, sort_keys=True)}")
        d = m.diagnostics
        if d and "seconds" in d and np.any(m.done):
            ok = m.done
            lines.append(f"    diagnostics: energy {np.nanmean(d['energy_initial'][ok]):.4g} -> "
                         f"{np.nanmean(d['energy_final'][ok]):.4g} (mean over frames), "
                         f"{np.nanmean(d['steps'][ok]):.3g} steps and {np.nanmean(d['seconds'][ok]):.3g} s per frame")
    for w in res.warnings:
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
