"""The cortexflow HDF5 format: a versioned, crash-safe writer and a small reader.

A run writes into a *partial* file ``OUT.h5.partial``. Its map datasets are allocated
in full before the first frame (chunked, uncompressed, storage allocated at creation),
so that writing frames never changes HDF5 metadata: a process killed at any instant
leaves every finished frame intact, and the per-map ``done`` mask, written and flushed
after the frames' data, says which ones they are. Maps are chunked in blocks of frames
and vertices (about 1 MiB each), so that reading one frame or one vertex's time course
each touch a small part of the file. When all frames are done the partial file is
renamed into place (or, if compression was asked for, repacked into ``OUT.h5.tmp``
first); only then does ``OUT.h5`` exist. The layout is documented in
``docs/hdf5-format.md``.
"""
from __future__ import annotations

import contextlib
import datetime
import errno
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .._version import __version__
from .safety import output_lock, storage_error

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
    "map_chunks",
]

FORMAT = "cortexflow"
FORMAT_VERSION = "1.1"
_COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
#: storage types of map data (``Writer(dtype=...)``, ``--dtype``)
DTYPES = ("float64", "float32")
_CHUNK_BYTES = 1 << 20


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


def map_chunks(n_frames: int, n_vertices: int, n_components: int, itemsize: int) -> tuple:
    """Chunk shape of a (T, V, m) map: up to 128 frames by as many vertices as make about 1 MiB.

    A frame then spans about V / k_V chunks and a vertex's time course T / k_T, so
    neither access pattern reads the whole map.
    """
    frames = max(1, min(int(n_frames), 128))
    per_chunk = max(256, _CHUNK_BYTES // (frames * n_components * itemsize))
    blocks = -(-int(n_vertices) // per_chunk)
    return frames, max(1, -(-int(n_vertices) // blocks)), int(n_components)


def _preallocated(group, name, shape, dtype, chunks=None):
    """A dataset with all its storage allocated now (writes then touch raw data only), chunked
    if ``chunks`` is given, never compressed. Its content is undefined until written."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    # no fill: creating a long recording's file costs nothing (sparse); the done mask says what is valid
    dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
    dcpl.set_obj_track_times(False)
    if chunks is not None:
        dcpl.set_chunk(tuple(int(c) for c in chunks))
    dtype = np.dtype(dtype)
    space = h5py.h5s.create_simple(tuple(int(s) for s in shape))
    dsid = h5py.h5d.create(group.id, name.encode(), h5py.h5t.py_create(dtype), space, dcpl=dcpl)
    return h5py.Dataset(dsid)


def _static(group, name, data):
    """A dataset written once before the first frame (compressed if large: it never changes afterwards)."""
    data = np.asarray(data)
    return group.create_dataset(name, data=data, **(_COMPRESSION if data.size >= 1024 else {}))


class Writer:
    """Write one cortexflow file, frame by frame (or block by block), resumably.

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
    dtype : {'float64', 'float32'}
        Storage type of map data.
    compress : bool
        gzip the map data when publishing (a repack of the whole file; EEG maps shrink
        little, see docs/hdf5-format.md). Default: stored as computed, published by a rename.

    Raises
    ------
    OutputBusyError
        Another run (process or thread) is writing ``path``: its lock is held.
    OutputExistsError
        ``path`` exists and ``overwrite`` is false, or it (or a partial file there) is not a
        cortexflow file, which is never replaced.
    PartialMismatchError
        A partial file with a different key exists and ``overwrite`` is false.
    StorageError
        The operating system refused a write (one line: the path and the cause).

    Notes
    -----
    The writer holds the output's lock (``OUT.h5.lock``) from its creation until it is
    published, closed or discarded. Use :attr:`resumed` to know whether the static content (surface, sensors,
    times, level set, map declarations) is already there; otherwise write it and
    call :meth:`mark_ready` before the first frame. :meth:`finish` publishes the
    file; :meth:`discard` removes everything written.
    """

    def __init__(self, path, *, key, config, inputs=None, overwrite=False, dtype="float64", compress=False):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.key = str(key)
        if dtype not in DTYPES:
            raise ValueError(f"{self.path}: dtype must be one of {', '.join(map(repr, DTYPES))}, got {dtype!r}")
        self.dtype = np.dtype(dtype)
        self.compress = bool(compress)
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"{self.path}: output directory {self.path.parent} does not exist")
        # held from here to the final rename: no other run writes this output or its partial file
        self._lock = output_lock(self.path).__enter__()
        try:
            for own in (self.partial, _tmp_path(self.path)):
                if own.is_symlink():  # writing through it would create or truncate a file elsewhere
                    raise OutputExistsError(f"{own}: is a symbolic link; cortexflow writes its own files only "
                                            f"(remove it to write {self.path.name})")
            drop_published_partial(self.path)
            self._target = _replaceable_target(self.path, overwrite)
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
                else:  # damaged, or set up only half-way, or overwrite asked: start afresh
                    self.partial.unlink()
            try:
                self._file = _unbuffered(self.partial, create=not self.resumed)
            except OSError as err:
                raise storage_error(self.partial, err) from None
            self.ready = self.resumed
            if not self.resumed:
                self._write_root(config, inputs or {})
        except BaseException:
            self._release()
            raise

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
        attrs["complete"] = False  # set true in place when publishing (no new metadata on a full disk)

    def write_surface(self, vertices, faces, unit="mm", parts=None):
        """``/surface/vertices`` (V, 3) float64 and ``/surface/faces`` (F, 3) int64, with ``unit``.

        ``parts``: ``(names, part_of)`` for a surface of several parts (e.g. two
        hemispheres): ``/surface/part`` (V,) gives each vertex's part, the group
        attribute ``part_names`` (JSON) their names.
        """
        g = _group(self._file, "surface")
        g.attrs["unit"] = unit
        _static(g, "vertices", np.asarray(vertices, dtype=np.float64))
        _static(g, "faces", np.asarray(faces, dtype=np.int64))
        if parts is not None:
            names, part_of = parts
            g.attrs["part_names"] = _json_attr([str(n) for n in names])
            _static(g, "part", np.asarray(part_of, dtype=np.int32))

    def write_sensors(self, names, positions, data=None, *, unit="V", position_unit="m", sfreq=None, extra=None,
                      attrs=None):
        """``/sensors/names``, ``/sensors/positions`` (C, 3) and ``/sensors/data`` (T, C); ``extra``: more
        per-sensor arrays in metres (the coregistration check's ``distance_to_surface``, ...); ``attrs``:
        attributes of the group (the check's thresholds, m)."""
        g = _group(self._file, "sensors")
        for key, value in (attrs or {}).items():
            g.attrs[key] = value
        g.create_dataset("names", data=np.array([str(n) for n in names], dtype=h5py.string_dtype()))
        pos = g.create_dataset("positions", data=np.asarray(positions, dtype=np.float64))
        pos.attrs["unit"] = position_unit
        if data is not None:
            d = _static(g, "data", np.asarray(data, dtype=np.float64))
            d.attrs["unit"] = unit
            d.attrs["sampling_rate"] = float(sfreq) if sfreq is not None else np.nan
        for key, value in (extra or {}).items():
            g.create_dataset(key, data=np.asarray(value, dtype=np.float64)).attrs["unit"] = "m"

    def write_times(self, times):
        """``/times`` (T,) in seconds."""
        d = _static(self._file, "times", np.asarray(times, dtype=np.float64))
        d.attrs["unit"] = "s"

    def write_levelset(self, origin, spacing, shape, band_indices, values, *, unit="mm", part=None, **extra):
        """The grid, the band's flat indices and the level-set values at them.

        One level set (one part): ``/levelset/``. With ``part`` (a surface of several
        parts, each on its own band): ``/levelsets/<part>/``. ``extra`` arrays (e.g.
        ``closest_face``, ``half_width``, the part's ``vertices``) are stored beside them.
        """
        g = _group(self._file, "levelset") if part is None else _group(_group(self._file, "levelsets"), str(part))
        g.attrs["unit"] = unit
        g.create_dataset("origin", data=np.asarray(origin, dtype=np.float64))
        g.create_dataset("spacing", data=np.asarray(spacing, dtype=np.float64))
        g.create_dataset("shape", data=np.asarray(shape, dtype=np.int64))
        _static(g, "band_indices", np.asarray(band_indices, dtype=np.int64))
        _static(g, "values", np.asarray(values, dtype=np.float64))
        for name, value in extra.items():
            _static(g, name, np.asarray(value))

    def create_map(self, name, n_frames, n_vertices, n_components=1, *, unit="", step="", parameters=None,
                   diagnostics=False, energy_samples=0, attrs=None):
        """Declare ``/maps/<name>/data`` (T, V, m), its ``done`` mask and, if asked, its diagnostics
        (``/diagnostics/<name>/``: per-frame scalars, and energy curves of ``energy_samples`` samples).
        ``attrs``: more attributes of the map's group (e.g. ``coupling``, ``rank``)."""
        g = _group(_group(self._file, "maps"), name)
        shape = (n_frames, n_vertices, n_components)
        data = _preallocated(g, "data", shape, self.dtype, map_chunks(*shape, self.dtype.itemsize))
        data.attrs["unit"] = unit
        _preallocated(g, "done", (n_frames,), np.uint8)
        g.attrs["unit"] = unit
        g.attrs["step"] = step
        g.attrs["parameters"] = _json_attr(parameters or {})
        for key, value in (attrs or {}).items():
            g.attrs[key] = value
        if not diagnostics:
            return
        d = _group(_group(self._file, "diagnostics"), name)
        for column in ("energy_initial", "energy_final", "residual", "seconds", "steps"):
            _preallocated(d, column, (n_frames,), np.float64)
        if energy_samples:
            _preallocated(d, "energy", (n_frames, energy_samples), np.float64)
            _preallocated(d, "energy_time", (n_frames, energy_samples), np.float64)

    def write_factors(self, name, spatial, temporal, singular_values=None):
        """``/maps/<name>/factors/``: the map as ``spatial (V, r) @ temporal (r, T)`` (one channel).

        Written before the frames (static content): a resumed run expands them again.
        ``singular_values`` (r,): the recording's, when ``temporal`` holds its right
        singular vectors (joint regularization in the sensor subspace).
        """
        g = _group(self._file["maps"][name], "factors")
        _static(g, "spatial", np.asarray(spatial, dtype=np.float64))
        _static(g, "temporal", np.asarray(temporal, dtype=np.float64))
        if singular_values is not None:
            _static(g, "singular_values", np.asarray(singular_values, dtype=np.float64))

    def write_diagnostics_array(self, name, key, values):
        """``/diagnostics/<name>/<key>``: an array written once (e.g. a joint run's energy curve)."""
        _static(_group(_group(self._file, "diagnostics"), name), key, np.asarray(values))

    def set_warnings(self, warnings):
        """Store the run's warnings (list of str) in the root attribute ``warnings``."""
        self._file.attrs["warnings"] = _json_attr([str(w) for w in warnings])

    def mark_ready(self):
        """Declare the static content complete; frames may follow (and be resumed)."""
        self._file.attrs["ready"] = True
        self._file.flush()
        self.ready = True

    def storage_needed(self) -> int:
        """Bytes the declared maps and diagnostics still need on disk (their storage is allocated but
        sparse: a block takes space when first written), plus a compressed copy's when publishing repacks."""
        total = 0

        def add(name, obj):
            nonlocal total
            if isinstance(obj, h5py.Dataset):
                total += obj.id.get_storage_size()
        self._file.visititems(add)
        held = os.stat(self.partial).st_blocks * 512
        return max(0, total - held) + (total if self.compress else 0)

    # -- frames -----------------------------------------------------------
    def done(self, name) -> np.ndarray:
        """Boolean mask (T,) of finished frames of map ``name``."""
        return self._file["maps"][name]["done"][...].astype(bool)

    def map_shape(self, name) -> tuple:
        """(T, V, m) of map ``name``."""
        return tuple(self._file["maps"][name]["data"].shape)

    def write_frames(self, name, start, values):
        """Write frames ``start, start + 1, ...`` of map ``name`` ((k, V, m) values), then mark them done."""
        g = self._file["maps"][name]
        data = g["data"]
        values = np.asarray(values).reshape((-1,) + data.shape[1:])
        data[start:start + len(values)] = values.astype(self.dtype, copy=False)
        g["done"][start:start + len(values)] = 1
        self._file.flush()

    def write_frame(self, name, index, values, diagnostics=None):
        """Write frame ``index`` of map ``name`` (V, m), then its diagnostics, then mark it done.

        ``diagnostics`` may hold ``energy_initial``, ``energy_final``, ``residual``,
        ``seconds``, ``steps`` (scalars) and ``energy`` / ``energy_time`` (curves,
        resampled to the declared number of samples).
        """
        g = self._file["maps"][name]
        data = g["data"]
        data[index] = np.asarray(values, dtype=np.float64).reshape(data.shape[1:]).astype(self.dtype, copy=False)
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
        """Publish the file: renamed into place (or, with ``compress``, repacked with gzip first).

        Raises ``RuntimeError`` if a declared map has frames that are not done.
        """
        for name in self._file.get("maps", {}):
            mask = self.done(name)
            if not mask.all():
                raise RuntimeError(f"{self.path}: map {name!r} has {int((~mask).sum())} unfinished frames")
        self._file.attrs["complete"] = True
        self._file.flush()
        self._file.close()
        if not self.compress:
            self._publish(self.partial)
        else:
            tmp = _tmp_path(self.path)
            try:
                with h5py.File(self.partial, "r") as src, _unbuffered(tmp, create=True) as out:
                    _repack(src, out)
                self._publish(tmp)
            except BaseException as err:
                tmp.unlink(missing_ok=True)
                if _os_errno(err) is not None:
                    raise storage_error(tmp, err) from None
                raise
            self.partial.unlink()
        self._release()
        return self.path

    def _publish(self, src):
        """Rename ``src`` to the output, never over a file that was not there (or not the same) at the start."""
        appeared = OutputExistsError(
            f"{self.path}: a file appeared there while this run was writing; it is not replaced. The finished "
            f"result is kept in {self.partial}: remove or move the file and run the same command again "
            f"(nothing is recomputed)")
        try:
            if self._target is None:
                try:  # a hard link never replaces: it fails if the target exists
                    os.link(src, self.path)
                except FileExistsError:
                    raise appeared from None
                except OSError as err:
                    if err.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK):
                        raise
                    if self.path.exists():  # no hard links on this file system: check, then rename
                        raise appeared from None
                    os.replace(src, self.path)
                else:
                    os.unlink(src)
                return
            try:
                now = os.stat(self.path, follow_symlinks=False)
            except FileNotFoundError:
                now = None
            if now is not None and not os.path.samestat(now, self._target):
                raise appeared
            os.replace(src, self.path)
        except FileExistsError:
            raise
        except OSError as err:
            raise storage_error(self.path, err) from None

    def close(self):
        """Close without publishing (the partial file stays, to be resumed)."""
        try:
            if self._file.id.valid:
                self._file.close()
        finally:
            self._release()

    def discard(self):
        """Close and delete everything this writer wrote (before letting another run have the output)."""
        try:
            if self._file.id.valid:
                self._file.close()
        except (OSError, RuntimeError):  # a file that cannot be closed cleanly is removed all the same
            pass
        self.partial.unlink(missing_ok=True)
        _tmp_path(self.path).unlink(missing_ok=True)
        self._release()

    def _release(self):
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        # Ctrl-C keeps the partial file for resume; so does a failure of the operating system (disk full,
        # size limit, ...) once the file is ready, since every frame marked done is intact: the same
        # command resumes once the cause is gone. So does a target that appeared meanwhile (the
        # finished result stays in the partial file). Any other error removes everything written.
        code = _os_errno(exc)
        if exc_type is None or issubclass(exc_type, (KeyboardInterrupt, OutputExistsError)):
            self.close()
            return False
        if code is not None and self.ready:
            try:
                if self._file.id.valid:
                    done = [self.done(name) for name in self._file.get("maps", {})]
                    self._file.close()
                    n_done, total = sum(int(d.sum()) for d in done), sum(len(d) for d in done)
                    note = f"{n_done} of {total} frames done"
                else:
                    n_done, note = 1, "every frame done"
            except (OSError, RuntimeError):
                n_done = 0
            if n_done:  # finished frames are worth keeping; a file set up but empty is not
                self._release()
                kept = f" ({self.partial.name} is kept: {note}, which the same command resumes)"
                raise storage_error(self.partial, exc, kept) from exc
        self.discard()
        if code is not None:
            raise storage_error(self.partial, exc) from exc
        return False


def drop_published_partial(path):
    """Remove ``path``'s partial name if it is the published file itself (a run killed between publishing,
    a hard link, and removing the partial name)."""
    partial = partial_path(path)
    if partial.is_file() and Path(path).is_file() and os.path.samefile(partial, path):
        partial.unlink()


def _unbuffered(path, create):
    """An HDF5 file opened for writing without a chunk cache or a sieve buffer: every write of data reaches
    the file at once, so a failure (disk full, size limit) is raised by that write and leaves nothing dirty
    for HDF5 to flush at close (a failing flush at close crashes the process)."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_EARLIEST, h5py.h5f.LIBVER_LATEST)
    mdc, slots, _, w0 = fapl.get_cache()
    fapl.set_cache(mdc, slots, 0, w0)
    fapl.set_sieve_buf_size(0)
    name = os.fsencode(path)
    if not create:
        return h5py.File(h5py.h5f.open(name, h5py.h5f.ACC_RDWR, fapl=fapl))
    fcpl = h5py.h5p.create(h5py.h5p.FILE_CREATE)
    order = h5py.h5p.CRT_ORDER_TRACKED | h5py.h5p.CRT_ORDER_INDEXED
    fcpl.set_link_creation_order(order)
    fcpl.set_attr_creation_order(order)
    fcpl.set_obj_track_times(False)
    return h5py.File(h5py.h5f.create(name, h5py.h5f.ACC_TRUNC, fcpl=fcpl, fapl=fapl))


def _os_errno(exc):
    """The system's errno behind an exception (h5py reports some write failures as RuntimeError with
    ``errno = N`` in the text), or None if it is no failure of the operating system."""
    if isinstance(exc, OSError) and not isinstance(exc, (FileExistsError, FileNotFoundError)):
        return exc.errno or _h5_errno(exc)
    if isinstance(exc, RuntimeError):
        return _h5_errno(exc)
    return None


def _h5_errno(exc):
    found = re.search(r"errno = (\d+)", str(exc))
    return int(found.group(1)) if found else None


def _is_cortexflow(path) -> bool:
    try:
        with h5py.File(path, "r", locking=False) as f:
            return f.attrs.get("format") == FORMAT
    except OSError:
        return False


def _replaceable_target(path, overwrite):
    """The ``os.stat`` of an output that may be replaced (None if there is none); refuses a file that is
    not a cortexflow file, always, and any file without ``overwrite``."""
    if not os.path.lexists(path):
        return None
    if not (path.is_file() and not path.is_symlink() and _is_cortexflow(path)):
        raise OutputExistsError(f"{path}: exists and is not a cortexflow file; cortexflow never replaces it, "
                                f"with or without --overwrite (move it away or choose another output)")
    if not overwrite:
        raise OutputExistsError(f"{path}: output exists; pass overwrite (--overwrite) to replace it")
    return os.stat(path, follow_symlinks=False)


def _partial_key(path):
    """The run key of a usable partial file, or None if it is damaged or was never made ready (resumable
    garbage: removed). A file that is not one of ours (another HDF5 file, not HDF5 at all) is refused."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            fmt, ready, key = f.attrs.get("format"), bool(f.attrs.get("ready", False)), f.attrs.get("run_key")
    except (OSError, KeyError, RuntimeError, ValueError):  # what h5py raises for a file cut short
        with open(path, "rb") as handle:
            head = handle.read(8)
        if head and head != _HDF5_SIGNATURE:
            raise _foreign_partial(path) from None
        return None
    if fmt is not None and fmt != FORMAT:
        raise _foreign_partial(path)
    return str(key) if fmt is not None and ready and key is not None else None


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _foreign_partial(path):
    return OutputExistsError(f"{path}: exists and is not a partial file of cortexflow; cortexflow never removes it "
                             f"(move it away to write {Path(path).name[:-len('.partial')]})")


def _repack(src, dst):
    """Copy ``src`` into ``dst`` (in creation order), map data gzip-compressed in the same chunks,
    a block of chunk rows at a time (memory stays bounded)."""
    for k, v in src.attrs.items():
        dst.attrs[k] = v
    for name, obj in src.items():
        if isinstance(obj, h5py.Group):
            _repack(obj, _group(dst, name))
            continue
        if obj.ndim == 3 and obj.parent.parent.name == "/maps":
            out = dst.create_dataset(name, shape=obj.shape, dtype=obj.dtype, chunks=obj.chunks, **_COMPRESSION)
            step = obj.chunks[0]
            for i in range(0, obj.shape[0], step):
                out[i:i + step] = obj[i:i + step]
        elif obj.size >= 1024:
            out = dst.create_dataset(name, data=obj[...], **_COMPRESSION)
        else:
            out = dst.create_dataset(name, data=obj[...])
        for k, v in obj.attrs.items():
            out.attrs[k] = v


# -- reading ----------------------------------------------------------------
@dataclass
class MapData:
    """One map: ``data`` (T, V, m) with its unit and the step and parameters that made it.

    ``factors``: ``{"spatial" (V, r), "temporal" (r, T)[, "singular_values" (r,)]}`` for maps
    stored in factor form too (EEG maps: the frames are ``spatial @ temporal``); else empty.
    ``attrs``: the map group's other attributes (``coupling``, ``rank``, ...).
    """

    name: str
    data: np.ndarray
    unit: str
    step: str
    parameters: dict
    done: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    factors: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)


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
    part_names : list of str
        Names of the surface's parts (empty for a surface of one part).
    part_of : ndarray or None
        (V,) part of every vertex.
    sensors : dict or None
        ``names``, ``positions`` and, if stored, ``data`` (T, C), ``unit``, ``sampling_rate``.
    times : ndarray or None
        (T,) seconds.
    maps : dict of MapData
    levelsets : dict of dict
        ``{part: arrays}`` (one entry, ``"surface"``, for a surface of one part).
    levelset : dict or None
        The level set of a surface of one part (``levelsets["surface"]``), else None.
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
    part_names: list = field(default_factory=list)
    part_of: np.ndarray | None = None
    sensors: dict | None = None
    times: np.ndarray | None = None
    maps: dict = field(default_factory=dict)
    levelsets: dict = field(default_factory=dict)

    @property
    def levelset(self):
        return self.levelsets.get("surface")


def _open(path) -> h5py.File:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r", locking=False)
    except OSError as err:
        raise FormatError(f"{path}: not an HDF5 file, or a damaged one ({str(err).splitlines()[0]})") from None
    try:
        attrs = f.attrs
        if attrs.get("format") != FORMAT:
            raise FormatError(f"{path}: not a cortexflow file (root attribute 'format' is "
                              f"{attrs.get('format')!r}, expected {FORMAT!r})")
        version = str(attrs.get("format_version", ""))
        if version.split(".")[0] != FORMAT_VERSION.split(".")[0]:
            raise FormatError(f"{path}: format_version {version!r} is not readable by this reader "
                              f"(knows {FORMAT_VERSION})")
        _refuse_other_files(f, path)
    except BaseException as err:
        f.close()
        if isinstance(err, (FormatError, KeyboardInterrupt)):
            raise
        raise _damaged(path, err) from None
    return f


def _refuse_other_files(f, path):
    """A cortexflow file is self-contained: external links, virtual datasets and external storage, which
    would make the reader open other files, are refused."""
    found = []  # (h5py turns an exception raised inside its visit into a SystemError: collect, then raise)

    def check(name, link):
        if isinstance(link, h5py.ExternalLink):
            found.append(f"/{name} is an external link (to {link.filename}:{link.path})")
        elif isinstance(link, h5py.HardLink):
            obj = f[name]
            if isinstance(obj, h5py.Dataset) and (obj.is_virtual or obj.external):
                found.append(f"/{name} keeps its data in other files (a virtual dataset or external storage)")
    f.visititems_links(check)
    if found:
        raise FormatError(f"{path}: {found[0]}; a cortexflow file is self-contained and the reader does not "
                          f"open other files")


def _damaged(path, err):
    first = str(err).splitlines()[0] if str(err) else ""
    return FormatError(f"{path}: damaged or incomplete cortexflow file ({type(err).__name__}"
                       f"{': ' + first if first else ''})")


@contextlib.contextmanager
def _reading(path):
    """The open file; any failure while reading it (a missing dataset, a damaged chunk, bad JSON, ...)
    becomes one :class:`FormatError` naming the file."""
    f = _open(path)
    try:
        yield f
    except (KeyError, ValueError, TypeError, OSError, IndexError, AttributeError, RuntimeError) as err:
        if isinstance(err, FormatError):
            raise
        raise _damaged(path, err) from None
    finally:
        f.close()


def _check_selection(sel, n, what, path):
    """Refuse frames or vertices outside the file's range (the caller's mistake, not damage)."""
    if sel is None or isinstance(sel, slice):
        return
    idx = np.atleast_1d(np.asarray(sel))
    if idx.size and (not np.issubdtype(idx.dtype, np.integer) or idx.min() < -n or idx.max() >= n):
        raise IndexError(f"{path}: {what} {np.asarray(sel).tolist()} outside the file's {n} {what}")


def _levelset_arrays(group):
    out = {k: v[...] for k, v in group.items()}
    out["unit"] = str(group.attrs.get("unit", ""))
    return out


def read(path, *, maps=None, frames=None, vertices=None) -> Result:
    """Read a cortexflow HDF5 file (complete or partial; format 1.x).

    Parameters
    ----------
    path : path-like
    maps : iterable of str, optional
        Names of the maps to load (default: all).
    frames : int, slice or increasing sequence of int, optional
        Frames of the map data and of ``/sensors/data`` to load (default: all);
        ``times``, ``done`` masks, diagnostics and factors are always whole. For long
        recordings this keeps memory bounded, as does slicing ``/maps/<name>/data``
        with h5py.
    vertices : int, slice or increasing sequence of int, optional
        Vertices of the map data to load (default: all): ``read(path, vertices=[v])``
        gives vertex v's time course, ``data`` (T, 1, m), reading only its chunks.

    Raises
    ------
    FormatError
        The file is not HDF5, is not a cortexflow file, has an unknown major version, is
        damaged (anything missing or unreadable), or links to other files.
    KeyError
        A map asked for is not in the file.
    IndexError
        Frames or vertices asked for are outside the file's.
    """
    path = Path(path)

    def selection(sel):
        return slice(None) if sel is None else ([sel] if isinstance(sel, (int, np.integer)) else sel)

    tsel, vsel = selection(frames), selection(vertices)
    with _reading(path) as f:
        for g in f.get("maps", {}).values():
            T, V = g["data"].shape[:2]
            break
        else:
            T = V = 0
    _check_selection(frames, T, "frames", path)
    _check_selection(vertices, V, "vertices", path)
    with _reading(path) as f:
        attrs = f.attrs
        res = Result(
            path=path,
            format_version=str(attrs.get("format_version", "")),
            cortexflow_version=str(attrs.get("cortexflow_version", "")),
            created=str(attrs.get("created", "")),
            complete=bool(attrs.get("complete", False)),
            config=json.loads(attrs.get("config", "{}")),
            inputs=json.loads(attrs.get("inputs", "{}")),
            warnings=json.loads(attrs.get("warnings", "[]")),
        )
        if "surface" in f:
            s = f["surface"]
            res.vertices = s["vertices"][...]
            res.faces = s["faces"][...]
            res.surface_unit = str(s.attrs.get("unit", ""))
            if "part" in s:
                res.part_names = json.loads(s.attrs.get("part_names", "[]"))
                res.part_of = s["part"][...]
        if "sensors" in f:
            s = f["sensors"]
            res.sensors = {
                "names": [n.decode() if isinstance(n, bytes) else str(n) for n in s["names"][...]],
                "positions": s["positions"][...],
                "position_unit": str(s["positions"].attrs.get("unit", "")),
            }
            for key in ("distance_to_surface", "distance_to_scalp"):
                if key in s:
                    res.sensors[key] = s[key][...]
            res.sensors.update({k: float(v) for k, v in s.attrs.items() if k.startswith("scalp_")})
            if "data" in s:
                res.sensors.update(data=s["data"][tsel], unit=str(s["data"].attrs.get("unit", "")),
                                   sampling_rate=float(s["data"].attrs.get("sampling_rate", np.nan)))
        if "times" in f:
            res.times = f["times"][...]
        if "levelset" in f:
            res.levelsets["surface"] = _levelset_arrays(f["levelset"])
        for part, g in f.get("levelsets", {}).items():
            res.levelsets[part] = _levelset_arrays(g)
        wanted = None if maps is None else set(maps)
        for name, g in f.get("maps", {}).items():
            if wanted is not None and name not in wanted:
                continue
            diag = {}
            if "diagnostics" in f and name in f["diagnostics"]:
                diag = {k: v[...] for k, v in f["diagnostics"][name].items()}
            data = g["data"][tsel]
            if vertices is not None:
                data = data[:, vsel] if isinstance(tsel, list) else g["data"][tsel, vsel]
            res.maps[name] = MapData(
                name=name,
                data=data,
                unit=str(g.attrs.get("unit", "")),
                step=str(g.attrs.get("step", "")),
                parameters=json.loads(g.attrs.get("parameters", "{}")),
                done=g["done"][...].astype(bool),
                diagnostics=diag,
                factors={k: v[...] for k, v in g["factors"].items()} if "factors" in g else {},
                attrs={k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()
                       if k not in ("unit", "step", "parameters")},
            )
    if wanted is not None and wanted - set(res.maps):
        raise KeyError(f"{path}: no map named {sorted(wanted - set(res.maps))}; has {sorted(res.maps)}")
    return res


def frame_rms(path, name, block=128) -> np.ndarray:
    """Root-mean-square of every frame of map ``name`` (T,), read ``block`` frames at a time."""
    with _reading(path) as f:
        if name not in f.get("maps", {}):
            raise FormatError(f"{path}: no map named {name!r}; has {sorted(f.get('maps', {}))}")
        data = f["maps"][name]["data"]
        out = np.empty(data.shape[0])
        for start in range(0, data.shape[0], block):
            chunk = data[start:start + block].astype(np.float64)
            out[start:start + len(chunk)] = np.sqrt(np.mean(chunk.reshape(len(chunk), -1) ** 2, axis=1))
    return out


def _shape(a):
    return " x ".join(str(n) for n in np.shape(a))


def describe(path) -> str:
    """What a cortexflow file holds, in words (what ``cortexflow inspect`` prints).

    Reads attributes, shapes and the small per-frame arrays only, never map data.
    """
    with _reading(path) as f:
        a = f.attrs
        lines = [f"{path}: cortexflow file, format {a.get('format_version', '')}, written by cortexflow "
                 f"{a.get('cortexflow_version', '')} on {a.get('created', '')} (UTC)"]
        if not bool(a.get("complete", False)):
            lines.append("  PARTIAL: an interrupted run; `cortexflow run` with the same configuration resumes it")
        for role, info in json.loads(a.get("inputs", "{}")).items():
            lines.append(f"  input {role}: {info['name']} (sha256 {info['sha256'][:16]}...)")
        if "surface" in f:
            s = f["surface"]
            parts = json.loads(s.attrs.get("part_names", "[]"))
            lines.append(f"  surface: {s['vertices'].shape[0]} vertices, {s['faces'].shape[0]} triangles, in "
                         f"{s.attrs.get('unit', '')}" + (f"; parts {', '.join(parts)}" if parts else ""))
        if "sensors" in f:
            s = f["sensors"]
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in s["names"][...]]
            more = ", ..." if len(names) > 6 else ""
            text = f"  sensors: {len(names)} channels ({', '.join(names[:6])}{more})"
            if "data" in s:
                d = s["data"]
                text += (f", signals {_shape(d)} (time x channels) in {d.attrs.get('unit', '')} at "
                         f"{float(d.attrs.get('sampling_rate', np.nan)):g} Hz")
            lines.append(text)
        if "times" in f and len(f["times"]):
            t = f["times"]
            lines.append(f"  times: {len(t)} frames from {t[0]:.4g} s to {t[-1]:.4g} s")
        groups = ([("", f["levelset"])] if "levelset" in f else []) + list(f.get("levelsets", {}).items())
        for part, g in groups:
            grid = " x ".join(map(str, g["shape"][...].tolist()))
            lines.append(f"  level set{' ' + part if part else ''}: {g['band_indices'].shape[0]} band points of a "
                         f"{grid} grid, spacing {g['spacing'][...].tolist()} {g.attrs.get('unit', '')}")
        for name, g in f.get("maps", {}).items():
            done = g["done"][...].astype(bool)
            unit = str(g.attrs.get("unit", ""))
            d = g["data"]
            extra = [f"{k} {g.attrs[k]}" for k in ("coupling", "rank") if k in g.attrs]
            lines.append(f"  map {name!r}: {_shape(d)} (frames x vertices x channels), {d.dtype}"
                         f"{' in ' + unit if unit else ''}, made by step {g.attrs.get('step', '')!r}"
                         f"{'' if done.all() else f', {int(done.sum())} of {len(done)} frames done'}"
                         + (f" ({', '.join(extra)})" if extra else ""))
            params = json.loads(g.attrs.get("parameters", "{}"))
            if params:
                lines.append(f"    parameters: {json.dumps(params, sort_keys=True)}")
            if g.attrs.get("description"):
                lines.append(f"    what it is: {g.attrs['description']}")
            if "diagnostics" in f and name in f["diagnostics"] and done.any():
                dg = f["diagnostics"][name]
                if "seconds" in dg:
                    lines.append(f"    diagnostics: energy {np.nanmean(dg['energy_initial'][...][done]):.4g} -> "
                                 f"{np.nanmean(dg['energy_final'][...][done]):.4g} (mean over frames), "
                                 f"{np.nanmean(dg['steps'][...][done]):.3g} steps and "
                                 f"{np.nanmean(dg['seconds'][...][done]):.3g} s per frame")
        for w in json.loads(a.get("warnings", "[]")):
            lines.append(f"  warning: {w}")
    return "\n".join(lines)
