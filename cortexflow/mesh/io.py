"""Reading and writing triangle meshes and per-vertex data.

Meshes: PLY, OBJ, OFF and STL through pymeshlab (in a child process, :mod:`.meshlab`; STL
triangles are welded into a shared-vertex mesh), GIFTI (``.gii``, ``.gii.gz``) and FreeSurfer surfaces
(``lh.pial``, ``rh.white``, ...; recognised by their magic number) through
nibabel. Per-vertex data: NPY, CSV, GIFTI functional/shape files and FreeSurfer
morphometry files (``lh.thickness``, ``lh.sulc``, ``lh.curv``) and overlays (``.mgh``, ``.mgz``).

Units
-----
Mesh files do not store a length unit. Neuroimaging surfaces (GIFTI, FreeSurfer,
and most PLY/OBJ/STL exported from them) are in millimetres, so ``unit="mm"`` is
the default everywhere; pass ``unit="m"`` (or ``"cm"``, ``"um"``) when a file is in
another unit, or convert with :func:`convert_length`. GIFTI and FreeSurfer files
are checked for a plausible anatomical size in the declared unit (a hemisphere
stored in metres but read as millimetres is refused with a message that says
which ``unit`` to pass).
"""
from __future__ import annotations

import gzip
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..utils import logger
from . import meshlab
from ..utils.units import LENGTH_UNITS, convert_length, length_factor
from .checks import MeshError, check_units, unique_rows, validate_arrays

__all__ = ["Mesh", "read_mesh", "write_mesh", "read_vertex_values", "convert_length", "LENGTH_UNITS"]

_PYMESHLAB_SUFFIXES = (".ply", ".obj", ".off", ".stl")
_FS_TRIANGLE_MAGIC = b"\xff\xff\xfe"
_FS_CURV_MAGIC = b"\xff\xff\xff"


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh as read from a file.

    Attributes
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    unit : str
        Length unit of ``vertices`` (a key of :data:`LENGTH_UNITS`).
    source : str
        The file it was read from ('' if built in memory).
    part_names : tuple of str
        Names of the mesh's parts (e.g. ``("left", "right")`` for two hemispheres);
        empty: the parts are its connected components (see :func:`cortexflow.mesh.mesh_parts`).
    part_of : (V,) int array, optional
        The part of every vertex, with ``part_names``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    unit: str = "mm"
    source: str = ""
    part_names: tuple = ()
    part_of: np.ndarray | None = None


def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith((".gii", ".gii.gz")):
        return "gifti"
    if name.endswith(_PYMESHLAB_SUFFIXES):
        return "pymeshlab"
    if name.endswith(".npy"):
        return "npy"
    if name.endswith((".mgh", ".mgz")):
        return "mgh"
    if name.endswith((".csv", ".txt")):
        return "csv"
    with open(path, "rb") as fh:
        magic = fh.read(3)
    if magic == _FS_TRIANGLE_MAGIC:
        return "freesurfer"
    if magic == _FS_CURV_MAGIC:
        return "morph"
    return "unknown"


def read_mesh(path, unit: str = "mm", check_size: bool | None = None) -> Mesh:
    """Read a triangle mesh.

    Parameters
    ----------
    path : str or Path
        A ``.ply``, ``.obj``, ``.off``, ``.stl``, ``.gii``, ``.gii.gz`` file or a
        FreeSurfer surface (``lh.pial``, ...).
    unit : str
        Length unit of the file's coordinates (default millimetres).
    check_size : bool, optional
        Refuse coordinates whose extent is implausible for an anatomical surface in
        ``unit`` (between 1 cm and 1 m across). Default: on for GIFTI and
        FreeSurfer files; generic mesh formats get a logged warning with the unit
        that would make them anatomical.

    Returns
    -------
    Mesh

    Raises
    ------
    MeshError
        Unknown format, unreadable file, no triangles, or implausible size.
    """
    length_factor(unit, f"{path}: unit")
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such mesh file")
    kind = _kind(path)
    try:
        if kind == "gifti":
            vertices, faces = _read_gifti_surface(path)
        elif kind == "freesurfer":
            import nibabel.freesurfer as fs

            vertices, faces = fs.read_geometry(str(path))
        elif kind == "pymeshlab":
            vertices, faces = _read_pymeshlab(path)
        else:
            raise MeshError(f"{path}: unknown mesh format; expected .ply, .obj, .off, .stl, .gii, .gii.gz "
                            f"or a FreeSurfer surface (lh.pial, rh.white, ...)")
    except MeshError:
        raise
    except Exception as exc:  # parsers raise anything from struct.error to RuntimeError
        raise MeshError(f"{path}: could not be read as a {kind} mesh ({exc})") from exc
    vertices, faces = validate_arrays(vertices, faces, str(path))
    if kind == "pymeshlab" and path.name.lower().endswith(".stl"):
        vertices, faces = _weld(vertices, faces)
    if check_size is None:
        check_size = kind in ("gifti", "freesurfer")
    if check_size:
        check_units(vertices, unit, name=str(path))
    else:  # generic formats hold anything, but a cortex in metres read as mm deserves a word
        try:
            check_units(vertices, unit, name=str(path))
        except MeshError as err:
            logger.warning("%s (fine for a surface that is not anatomical)", err)
    return Mesh(vertices, faces, unit, str(path))


def _read_gifti_surface(path):
    img = _load_gifti(path)
    points = img.get_arrays_from_intent("NIFTI_INTENT_POINTSET")
    tris = img.get_arrays_from_intent("NIFTI_INTENT_TRIANGLE")
    if len(points) != 1 or len(tris) != 1:
        raise MeshError(f"{path}: a GIFTI surface needs one NIFTI_INTENT_POINTSET and one NIFTI_INTENT_TRIANGLE "
                        f"array, found {len(points)} and {len(tris)} (is this a functional file? read it with "
                        f"read_vertex_values)")
    return points[0].data, tris[0].data


def _load_gifti(path):
    import nibabel as nib

    if path.name.lower().endswith(".gz"):
        with gzip.open(path, "rb") as fh:
            return nib.gifti.GiftiImage.from_bytes(fh.read())
    return nib.load(str(path))


def _read_pymeshlab(path):
    vertices, faces = meshlab.read(path)
    if len(faces) and faces.shape[1] != 3:
        raise MeshError(f"{path}: faces: only triangle meshes are supported")
    return vertices, faces


def _weld(vertices, faces):
    """Merge vertices with identical coordinates (STL stores every triangle's corners separately)."""
    unique, _, inverse, _ = unique_rows(vertices)
    return unique, inverse[faces]


def write_mesh(path, vertices, faces) -> None:
    """Write a triangle mesh; the format follows the suffix (as in :func:`read_mesh`).

    A name without a known suffix is written as a FreeSurfer surface. The file is
    written to a temporary name and renamed, so a failure leaves nothing behind.
    """
    path = Path(path)
    vertices, faces = validate_arrays(vertices, faces, str(path))
    name = path.name.lower()
    suffix = "".join(path.suffixes[-2:]) if name.endswith(".gii.gz") else path.suffix
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=path.parent if str(path.parent) else ".")
    os.close(fd)
    try:
        if name.endswith((".gii", ".gii.gz")):
            _write_gifti_surface(tmp, vertices, faces, gz=name.endswith(".gz"))
        elif name.endswith(_PYMESHLAB_SUFFIXES):
            meshlab.write(tmp, vertices, faces)
        else:
            import nibabel.freesurfer as fs

            fs.write_geometry(tmp, vertices, faces.astype(np.int32))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _write_gifti_surface(target, vertices, faces, gz):
    import nibabel as nib

    img = nib.gifti.GiftiImage(darrays=[
        nib.gifti.GiftiDataArray(vertices.astype(np.float32), intent="NIFTI_INTENT_POINTSET", datatype="float32"),
        nib.gifti.GiftiDataArray(faces.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE", datatype="int32")])
    data = img.to_bytes()
    with (gzip.open(target, "wb") if gz else open(target, "wb")) as fh:
        fh.write(data)


def read_vertex_values(path, n_vertices: int | None = None) -> np.ndarray:
    """Read per-vertex data: a (V,), (V, m) or (T, V, m) array (GIFTI time series give (T, V)).

    Parameters
    ----------
    path : str or Path
        ``.npy``, ``.csv`` / ``.txt`` (comma or whitespace separated, one row per
        vertex; a non-numeric header line is skipped), ``.gii`` / ``.gii.gz``
        functional or shape file (one data array per time point), a FreeSurfer
        morphometry file (``lh.thickness``, ``lh.sulc``, ...) or overlay (``.mgh``,
        ``.mgz``: (V, 1, 1, T) gives (T, V)).
    n_vertices : int, optional
        The mesh's vertex count; if given, some axis of the data must match it.

    Raises
    ------
    MeshError
        Unknown format, non-numeric or non-finite data, or no axis of length
        ``n_vertices``.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such data file")
    kind = _kind(path)
    try:
        if kind == "npy":
            values = np.load(path, allow_pickle=False)
        elif kind == "csv":
            values = _read_csv(path)
        elif kind == "gifti":
            img = _load_gifti(path)
            arrays = [d.data for d in img.darrays if d.intent not in (1008, 1009)]  # skip pointset / triangles
            if not arrays:
                raise MeshError(f"{path}: no data arrays (this looks like a GIFTI surface, not a data file)")
            values = arrays[0] if len(arrays) == 1 else np.stack(arrays)
        elif kind == "morph":
            import nibabel.freesurfer as fs

            values = fs.read_morph_data(str(path))
        elif kind == "mgh":  # a FreeSurfer overlay: (V, 1, 1[, T]), frames last
            import nibabel as nib

            data = np.asarray(nib.load(str(path)).dataobj)
            if data.ndim < 3 or any(n != 1 for n in data.shape[1:3]):
                raise MeshError(f"{path}: not a surface overlay: shape {data.shape}, expected (V, 1, 1) or "
                                "(V, 1, 1, T)")
            values = data[:, 0, 0].T if data.ndim == 4 and data.shape[3] > 1 else data.reshape(-1)
        else:
            raise MeshError(f"{path}: unknown data format; expected .npy, .csv, .gii, .gii.gz, .mgh, .mgz or a "
                            f"FreeSurfer morphometry file (lh.thickness, lh.sulc, ...)")
    except MeshError:
        raise
    except Exception as exc:
        raise MeshError(f"{path}: could not be read as {kind} vertex data ({exc})") from exc
    values = np.asarray(values)
    if np.iscomplexobj(values):
        raise MeshError(f"{path}: values: complex numbers (dtype {values.dtype}); regularize the real and imaginary "
                        f"parts (or the magnitude) as separate maps")
    if not np.issubdtype(values.dtype, np.number) or values.ndim not in (1, 2, 3):
        raise MeshError(f"{path}: values: expected a numeric (V,), (V, m) or (T, V, m) array, "
                        f"got dtype {values.dtype} shape {values.shape}")
    values = values.astype(float)
    if not np.all(np.isfinite(values)):
        raise MeshError(f"{path}: values: {int(np.sum(~np.isfinite(values)))} entries are NaN or infinite")
    if n_vertices is not None and n_vertices not in values.shape:
        raise MeshError(f"{path}: values: shape {values.shape} has no axis of length {n_vertices} "
                        f"(the mesh's vertex count)")
    return values


def _read_csv(path):
    with open(path) as fh:
        first = fh.readline()
    delimiter = "," if "," in first else None
    try:
        np.array(first.replace(",", " ").split(), dtype=float)
        skip = 0
    except ValueError:
        skip = 1
    return np.loadtxt(path, delimiter=delimiter, skiprows=skip, ndmin=1)
