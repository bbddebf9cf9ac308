"""Maps of a cortexflow file in the formats of the tools labs use.

=========  ===================================================================  ==============================
format     files                                                                read by
=========  ===================================================================  ==============================
gifti      ``OUT.lh.func.gii``, ``OUT.rh.func.gii`` (one data array per frame)  nibabel, nilearn, Workbench,
                                                                                FreeSurfer
mgh        ``lh.OUT.mgh``, ``rh.OUT.mgh`` (``.mgz`` if ``out`` ends so)         FreeSurfer (freeview), nibabel
cifti      ``OUT.dtseries.nii`` (evenly spaced times) or ``OUT.dscalar.nii``    Connectome Workbench, nibabel
stc        ``OUT-lh.stc`` + ``OUT-rh.stc``, or ``OUT-stc.h5``                   MNE-Python
npy        ``OUT.npy`` (T, V, m) and ``OUT.json`` (unit, times, step)           NumPy
=========  ===================================================================  ==============================

Frames are read from the HDF5 file and written ``block`` at a time (GIFTI, MGH, CIFTI, ``.stc``
and NPY), so a long recording never sits whole in memory; MNE's ``-stc.h5`` writer takes the
whole map. Units, times, the step and its parameters go where the format has room (GIFTI and
CIFTI metadata, MGH's repetition time, the STC time axis, the NPY sidecar).
"""
from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import numpy as np

from ..utils import Registry
from .hdf5 import _open

__all__ = ["EXPORT_FORMATS", "export_map", "hemispheres", "to_source_estimate"]

_GIFTI_STRUCTURES = {"lh": "CortexLeft", "rh": "CortexRight"}
_CIFTI_STRUCTURES = {"lh": "CIFTI_STRUCTURE_CORTEX_LEFT", "rh": "CIFTI_STRUCTURE_CORTEX_RIGHT"}
_HEMI_NAMES = {"left": "lh", "lh": "lh", "right": "rh", "rh": "rh"}


def _hemi_of(name: str):
    """'lh' / 'rh' from a part or file name (left, lh.pial, fsaverage5:pial_right, ...), else None."""
    text = Path(str(name)).name.lower()
    for token in [text] + [t for sep in (".", "_", ":", "-", " ") for t in text.split(sep)]:
        if token in _HEMI_NAMES:
            return _HEMI_NAMES[token]
    return None


def hemispheres(path, hemi=None) -> list:
    """``[(hemi, vertex indices), ...]`` of a file's surface: its parts (two hemispheres), or the one
    surface, whose hemisphere comes from its name (``fsaverage5:pial_left``, ``lh.pial``) or ``hemi``.

    A hemisphere is ``'lh'``, ``'rh'`` or None (a part that names none).
    """
    with _open(path) as f:
        s = f["surface"]
        n = s["vertices"].shape[0]
        if "part" in s:
            names = json.loads(s.attrs.get("part_names", "[]"))
            part = s["part"][...]
            out = [(_hemi_of(name), np.flatnonzero(part == k)) for k, name in enumerate(names)]
        else:
            mesh = json.loads(f.attrs.get("config", "{}")).get("mesh", {}).get("path", "")
            out = [(_hemi_of(mesh) if isinstance(mesh, str) else None, np.arange(n))]
    if hemi is not None:
        if hemi not in ("lh", "rh") or len(out) != 1:
            raise ValueError(f"{path}: hemi must be 'lh' or 'rh' and is only for a surface of one part; "
                             f"this one has {len(out)}")
        out = [(hemi, out[0][1])]
    return out


def _tag(hemi, k, parts):
    """A part's tag in file names: its hemisphere, else its number when there are several parts."""
    return hemi or (f"part{k}" if len(parts) > 1 else None)


def _need_hemis(path, parts, fmt):
    if any(h is None for h, _ in parts) or len({h for h, _ in parts}) != len(parts):
        names = [h for h, _ in parts]
        raise ValueError(f"{path}: --format {fmt} needs the hemisphere of every part (left/right), got {names}; "
                         "for a surface of one part pass hemi='lh' or 'rh' (--hemi)")


class _Source:
    """One map of a cortexflow file, its metadata, and its frames block by block."""

    def __init__(self, path, name, frames, block):
        self.path = Path(path)
        self.file = _open(path)
        maps = self.file.get("maps", {})
        if name is None:
            if len(maps) == 0:
                raise ValueError(f"{path}: no maps")
            name = "regularized" if "regularized" in maps else next(iter(maps))
        if name not in maps:
            raise KeyError(f"{path}: no map named {name!r}; has {sorted(maps)}")
        g = maps[name]
        self.name, self.data = name, g["data"]
        T, self.n_vertices, self.m = self.data.shape
        done = g["done"][...].astype(bool)
        if not done.all():
            raise ValueError(f"{path}: map {name!r} has {int((~done).sum())} unfinished frames (a partial file)")
        self.frames = np.arange(T) if frames is None else _frames(frames, T, path)
        all_times = self.file["times"][...] if "times" in self.file else None
        self.times = None if all_times is None else all_times[self.frames]
        self.meta = {"map": name, "unit": str(g.attrs.get("unit", "")), "step": str(g.attrs.get("step", "")),
                     "parameters": json.loads(g.attrs.get("parameters", "{}")),
                     "description": str(g.attrs.get("description", "")), "source": self.path.name}
        self.block = int(block)

    def blocks(self, vertices=None):
        """(first position, (k, V', m) float32 block) over the chosen frames (and vertices)."""
        for start in range(0, len(self.frames), self.block):
            idx = self.frames[start:start + self.block]
            contiguous = idx[-1] - idx[0] == len(idx) - 1
            chunk = self.data[idx[0]:idx[-1] + 1] if contiguous else self.data[idx.tolist()]
            if vertices is not None:
                chunk = chunk[:, vertices]
            yield start, np.asarray(chunk, dtype=np.float32)

    def vertex_blocks(self, vertices):
        """(k, V', m) float32 blocks of all chosen frames for consecutive runs of ``vertices`` (increasing),
        of about 16 MiB."""
        size = max(1, (1 << 22) // max(1, len(self.frames) * self.m))
        contiguous = self.frames[-1] - self.frames[0] == len(self.frames) - 1
        rows = slice(self.frames[0], self.frames[-1] + 1) if contiguous else self.frames.tolist()
        for start in range(0, len(vertices), size):
            v = vertices[start:start + size]
            cols = slice(v[0], v[-1] + 1) if v[-1] - v[0] == len(v) - 1 else v.tolist()
            yield np.asarray(self.data[rows, cols], dtype=np.float32)

    def step(self):
        """The frames' time step if the times are evenly spaced (else None)."""
        if self.times is None or len(self.times) < 2:
            return None
        d = np.diff(self.times)
        return float(d[0]) if np.allclose(d, d[0], rtol=1e-6, atol=0) and d[0] > 0 else None

    def scalar(self, fmt):
        if self.m != 1:
            raise ValueError(f"{self.path}: map {self.name!r} has {self.m} values per vertex; --format {fmt} "
                             "holds one per vertex (use gifti or npy for vector maps)")

    def close(self):
        self.file.close()


def _frames(frames, T, path):
    idx = np.arange(T)[frames] if isinstance(frames, slice) else np.atleast_1d(np.asarray(frames, dtype=np.int64))
    if idx.size == 0 or idx.min() < -T or idx.max() >= T:
        raise ValueError(f"{path}: frames must select at least one of the {T} frames (0..{T - 1}), got {frames!r}")
    idx = np.where(idx < 0, idx + T, idx)
    if np.any(np.diff(idx) <= 0):
        raise ValueError(f"{path}: frames must be increasing, got {idx.tolist()}")
    return idx


def _stem(out, source, suffixes):
    """Output stem: ``out`` without any of ``suffixes``, or ``<file stem>_<map>`` beside the file."""
    if out is None:
        return source.path.with_name(f"{source.path.stem}_{source.name}"), None
    out = Path(out)
    for suffix in suffixes:
        if out.name.endswith(suffix):
            return out.with_name(out.name[: -len(suffix)]), suffix
    return out, None


def _replace(tmp, target):
    os.replace(tmp, target)
    return Path(target)


# -- GIFTI ------------------------------------------------------------------
def _gifti(src: _Source, out, parts):
    import nibabel as nib

    stem, _ = _stem(out, src, (".func.gii", ".gii"))
    written = []
    for k, (hemi, verts) in enumerate(parts):
        tag = _tag(hemi, k, parts)
        target = Path(f"{stem}.{tag}.func.gii" if tag else f"{stem}.func.gii")
        meta = {"Name": src.name, "cortexflow_unit": src.meta["unit"], "cortexflow_step": src.meta["step"],
                "cortexflow_parameters": json.dumps(src.meta["parameters"], sort_keys=True),
                "cortexflow_description": src.meta["description"], "cortexflow_source": src.meta["source"]}
        if hemi:
            meta["AnatomicalStructurePrimary"] = _GIFTI_STRUCTURES[hemi]
        if src.times is not None:
            meta["TimeStep"] = f"{1000 * src.step():g}" if src.step() else ""
        head = nib.gifti.GiftiImage(meta=nib.gifti.GiftiMetaData(meta)).to_xml().decode()
        head, tail = head.rsplit("</GIFTI>", 1)
        head = head.replace('NumberOfDataArrays="0"', f'NumberOfDataArrays="{len(src.frames)}"')
        intent = "NIFTI_INTENT_TIME_SERIES" if src.times is not None else "NIFTI_INTENT_NONE"
        tmp = target.with_name(target.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(head)
            for start, chunk in src.blocks(verts):
                for k, frame in enumerate(chunk):
                    t = start + k
                    dmeta = {"Name": f"{src.name} frame {int(src.frames[t])}"
                                     + (f" t={src.times[t]:.6g} s" if src.times is not None else "")}
                    if src.times is not None:
                        dmeta["time_s"] = f"{src.times[t]:.9g}"
                    array = frame[:, 0] if src.m == 1 else frame
                    da = nib.gifti.GiftiDataArray(array, intent=intent if src.m == 1 else "NIFTI_INTENT_VECTOR",
                                                  datatype="NIFTI_TYPE_FLOAT32", encoding="GIFTI_ENCODING_B64GZ",
                                                  meta=nib.gifti.GiftiMetaData(dmeta))
                    # one data array's XML, as nibabel writes it (public API: an image of one array)
                    xml = nib.gifti.GiftiImage(darrays=[da]).to_xml().decode()
                    fh.write(xml[xml.index("<DataArray"): xml.rindex("</DataArray>") + len("</DataArray>")])
            fh.write("</GIFTI>" + tail)
        written.append(_replace(tmp, target))
    return written


# -- FreeSurfer MGH ------------------------------------------------------------
def _mgh(src: _Source, out, parts):
    from nibabel.freesurfer.mghformat import MGHHeader

    src.scalar("mgh")
    stem, suffix = _stem(out, src, (".mgz", ".mgh"))
    suffix = suffix or ".mgh"
    written = []
    for k, (hemi, verts) in enumerate(parts):
        tag = _tag(hemi, k, parts)
        name = f"{tag}.{stem.name}{suffix}" if tag else f"{stem.name}{suffix}"
        target = stem.with_name(name)
        hdr = MGHHeader()
        hdr.set_data_dtype(np.float32)
        hdr.set_data_shape((len(verts), 1, 1, len(src.frames)))
        step = src.step()
        if step:
            hdr["tr"] = 1000.0 * step  # ms, FreeSurfer's convention
        tmp = target.with_name(target.name + ".tmp")
        opener = gzip.open if suffix == ".mgz" else open
        with opener(tmp, "wb") as fh:
            hdr.writehdr_to(fh)
            fh.write(b"\0" * (hdr.get_data_offset() - fh.tell()))  # the header block is padded
            # (V, 1, 1, T) in Fortran order: every frame's values are contiguous
            for _, chunk in src.blocks(verts):
                fh.write(chunk[:, :, 0].astype(">f4").tobytes())
            hdr.writeftr_to(fh)
        written.append(_replace(tmp, target))
    return written


# -- CIFTI-2 ----------------------------------------------------------------
def _cifti(src: _Source, out, parts):
    import nibabel as nib
    from nibabel import cifti2

    src.scalar("cifti")
    _need_hemis(src.path, parts, "cifti")
    step = src.step()
    series = src.times is not None and (step is not None or len(src.frames) == 1)
    stem, _ = _stem(out, src, (".dtseries.nii", ".dscalar.nii", ".nii"))
    target = Path(f"{stem}.{'dtseries' if series else 'dscalar'}.nii")
    models = None
    for hemi, verts in parts:
        axis = cifti2.BrainModelAxis.from_surface(np.arange(len(verts)), len(verts), _CIFTI_STRUCTURES[hemi])
        models = axis if models is None else models + axis
    if series:
        row = cifti2.SeriesAxis(float(src.times[0]), step or 1.0, len(src.frames), unit="SECOND")
    else:
        labels = [f"{src.name} frame {int(t)}" + (f" t={src.times[k]:.6g} s" if src.times is not None else "")
                  for k, t in enumerate(src.frames)]
        row = cifti2.ScalarAxis(labels)
    header = cifti2.Cifti2Header.from_axes((row, models))
    header.matrix.metadata = cifti2.Cifti2MetaData(
        {"cortexflow_map": src.name, "cortexflow_unit": src.meta["unit"], "cortexflow_step": src.meta["step"],
         "cortexflow_parameters": json.dumps(src.meta["parameters"], sort_keys=True),
         "cortexflow_description": src.meta["description"], "cortexflow_source": src.meta["source"]})
    T, G = len(src.frames), sum(len(v) for _, v in parts)
    tmp = target.with_name(target.name + ".tmp.nii")
    # nibabel writes the header and a zero-stride placeholder (no memory); the data follow
    img = cifti2.Cifti2Image(np.broadcast_to(np.float32(0), (T, G)), header)
    img.nifti_header.set_data_dtype(np.float32)
    img.to_filename(tmp)
    offset = int(nib.load(tmp).dataobj.offset)
    # on disk (T, G) is in Fortran order: each vertex's time course is contiguous, so the file is
    # written in order by blocks of vertices (all chosen frames of each)
    with open(tmp, "r+b") as fh:
        fh.seek(offset)
        for _, verts in parts:
            for block in src.vertex_blocks(verts):
                fh.write(np.ascontiguousarray(block[:, :, 0].T, dtype="<f4").tobytes())
    return [_replace(tmp, target)]


# -- MNE source estimates ------------------------------------------------------
def _stc_timing(src: _Source):
    if src.times is None:
        return 0.0, 1.0  # frames without a time axis: one "second" per frame
    return float(src.times[0]), src.step() or 1.0


def to_source_estimate(path, name=None, *, frames=None, hemi=None, subject="fsaverage"):
    """An ``mne.SourceEstimate`` of a map (both hemispheres' vertices; the whole map in memory).

    The values are the map's own (e.g. volts for EEG maps carried onto the cortex: scalp
    potentials, not source amplitudes); MNE's class is the carrier its tools plot and read.
    """
    import mne

    src = _Source(path, name, frames, block=1 << 30)
    try:
        src.scalar("stc")
        parts = hemispheres(path, hemi)
        _need_hemis(path, parts, "stc")
        by = dict(parts)
        lh, rh = by.get("lh", np.zeros(0, np.int64)), by.get("rh", np.zeros(0, np.int64))
        data = np.concatenate([chunk for _, chunk in src.blocks(np.concatenate([lh, rh]))])[:, :, 0].T
        tmin, tstep = _stc_timing(src)
        return mne.SourceEstimate(data.astype(np.float64), [np.arange(len(lh)), np.arange(len(rh))], tmin, tstep,
                                  subject=subject)
    finally:
        src.close()


def _stc(src: _Source, out, parts):
    src.scalar("stc")
    _need_hemis(src.path, parts, "stc")
    stem, suffix = _stem(out, src, ("-stc.h5", "-lh.stc", "-rh.stc", ".stc"))
    if suffix == "-stc.h5":  # MNE's own writer (h5io): the whole map at once
        stc = to_source_estimate(src.path, src.name, frames=src.frames, hemi=None if len(parts) > 1 else parts[0][0])
        target = Path(f"{stem}-stc.h5")
        stc.save(target, ftype="h5", overwrite=True, verbose="error")
        return [target]
    tmin, tstep = _stc_timing(src)
    written = []
    by = dict(parts)
    for hemi in ("lh", "rh"):  # both files, as MNE writes them (a hemisphere not there has no vertices)
        verts = by.get(hemi, np.zeros(0, dtype=np.int64))
        target = Path(f"{stem}-{hemi}.stc")
        tmp = target.with_name(target.name + ".tmp")
        # MNE's .stc layout (mne.source_estimate._write_stc): big-endian tmin and tstep in ms, the
        # vertices, the frame count, then the data frame by frame
        with open(tmp, "wb") as fh:
            fh.write(np.array([1000 * tmin, 1000 * tstep], dtype=">f4").tobytes())
            fh.write(np.array([len(verts)], dtype=">u4").tobytes())
            fh.write(np.arange(len(verts), dtype=">u4").tobytes())
            fh.write(np.array([len(src.frames)], dtype=">u4").tobytes())
            for _, chunk in src.blocks(verts):
                fh.write(chunk[:, :, 0].astype(">f4").tobytes())
        written.append(_replace(tmp, target))
    return written


# -- NumPy ------------------------------------------------------------------
def _npy(src: _Source, out, parts):
    stem, _ = _stem(out, src, (".npy",))
    target = Path(f"{stem}.npy")
    tmp = target.with_name(target.name + ".tmp.npy")
    with open(tmp, "wb") as fh:
        np.lib.format.write_array_header_2_0(fh, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (len(src.frames), src.n_vertices, src.m)})
        for _, chunk in src.blocks():  # C order: frame after frame
            fh.write(chunk.astype("<f4").tobytes())
    side = {**src.meta, "shape": "(T, V, m)", "frames": src.frames.tolist(),
            "times": None if src.times is None else src.times.tolist(),
            "hemispheres": [{"hemi": h, "first": int(v[0]), "count": int(len(v))} for h, v in parts]}
    Path(f"{stem}.json").write_text(json.dumps(side, indent=1, sort_keys=True), encoding="utf-8")
    return [_replace(tmp, target), Path(f"{stem}.json")]


#: the export formats (``export_map(format=...)``, ``cortexflow export --format``)
EXPORT_FORMATS = Registry("format", [
    ("gifti", _gifti, "GIFTI functional files, one per hemisphere (nilearn, Workbench, FreeSurfer)"),
    ("mgh", _mgh, "FreeSurfer overlays lh./rh.NAME.mgh (or .mgz), one per hemisphere (freeview)"),
    ("cifti", _cifti, "CIFTI-2 dense series or scalars with CORTEX_LEFT/CORTEX_RIGHT (Connectome Workbench)"),
    ("stc", _stc, "MNE SourceEstimate files NAME-lh.stc + NAME-rh.stc, or NAME-stc.h5 (MNE-Python)"),
    ("npy", _npy, "a NumPy (T, V, m) array and a JSON sidecar with unit, times and step"),
])


def export_map(path, name=None, format="gifti", out=None, *, frames=None, hemi=None, block=128) -> list:
    """Write one map of a cortexflow file in another tool's format.

    Parameters
    ----------
    path : path-like
        A complete cortexflow HDF5 file.
    name : str, optional
        The map (default ``regularized`` if present, else the first map).
    format : str
        One of :data:`EXPORT_FORMATS` (``gifti``, ``mgh``, ``cifti``, ``stc``, ``npy``).
    out : path-like, optional
        Output stem (suffixes of the format are recognised: ``x.mgz`` writes compressed
        overlays, ``x-stc.h5`` MNE's HDF5). Default: ``<file stem>_<map>`` beside the file.
    frames : int, slice or increasing sequence of int, optional
        Frames to export (default: all).
    hemi : {'lh', 'rh'}, optional
        The hemisphere of a surface of one part whose name does not say it.
    block : int
        Frames read and written at a time.

    Returns
    -------
    list of Path
        The files written (each published by a rename once complete).
    """
    writer = EXPORT_FORMATS.get(format, "export_map").target
    src = _Source(path, name, frames, block)
    try:
        return writer(src, out, hemispheres(path, hemi))
    finally:
        src.close()
