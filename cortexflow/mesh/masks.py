"""Regions of a surface that the flows run on: masks from labels, annotations or arrays.

A mask (a boolean per vertex) splits a level set into two sheets that never exchange values:
:meth:`MeshLevelSet.with_mask` labels every band node by the vertex of its closest face nearest
to its closest point (label 1 inside the mask, 0 outside; the banded manifold's ``labels``),
band values come from the vertices of the node's own label only, the stencils and the
closest-point extension never mix nodes of different labels (faces between them are cut,
gradients there are one-sided, and the extension treats the other label as another sheet),
and sampling back at the vertices reads nodes of the vertex's own label. The flow then cannot
carry anything into or out of the mask, and :func:`cortexflow.mesh.regularize_vertices` gives
the vertices outside it their input values.

Readers: :func:`read_mask` takes a FreeSurfer ``.label``, a FreeSurfer annotation (``.annot``)
or a GIFTI label file (``.label.gii``), optionally with the names of the regions to keep
(``lh.aparc.annot:precentral,postcentral``), or a per-vertex array (``.npy``, ``.csv``,
``.txt``, ``.mgh``/``.mgz``, a GIFTI shape file): nonzero is inside.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .checks import MeshError

__all__ = ["read_mask", "as_mask", "node_labels", "NON_CORTEX_NAMES"]

#: region names that are not cortex in FreeSurfer's and the Destrieux atlas's annotations: an
#: annotation given without region names keeps every labelled vertex but these
NON_CORTEX_NAMES = ("unknown", "???", "medial_wall", "corpuscallosum")


def as_mask(values, n_vertices: int, name: str = "mask") -> np.ndarray:
    """A (V,) boolean array from a boolean or 0/1 (or any numeric: nonzero is inside) per-vertex array."""
    arr = np.asarray(values)
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.shape != (int(n_vertices),):
        raise MeshError(f"{name}: expected one value per vertex ({n_vertices},), got shape {arr.shape}")
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number) or not np.all(np.isfinite(arr)):
            raise MeshError(f"{name}: expected booleans or finite numbers (nonzero: inside), got dtype {arr.dtype}")
        arr = arr != 0
    if not arr.any():
        raise MeshError(f"{name}: the mask selects no vertex")
    return arr


def _split_names(source):
    """``path[:name,name]`` -> (path, names or None); a colon inside the path stays there."""
    text = str(source)
    head, sep, tail = text.rpartition(":")
    if sep and head and Path(head).suffix.lower() in (".annot", ".gii") and not Path(text).exists():
        return head, [n.strip() for n in tail.split(",") if n.strip()]
    return text, None


def _select(label_of_vertex, table, names, where):
    """Vertices whose label's name is in ``names`` (case-insensitive), or, without names, every labelled
    vertex outside :data:`NON_CORTEX_NAMES`. ``table``: {label value: name}."""
    lookup = {str(n).lower(): k for k, n in table.items()}
    if names is None:
        keep = [k for k, n in table.items() if str(n).lower() not in NON_CORTEX_NAMES]
    else:
        missing = [n for n in names if n.lower() not in lookup]
        if missing:
            raise MeshError(f"{where}: no region named {missing}; it has {sorted(map(str, table.values()))}")
        keep = [lookup[n.lower()] for n in names]
    return np.isin(label_of_vertex, keep)


def read_mask(source, n_vertices: int) -> np.ndarray:
    """A (V,) boolean mask from a file or an array.

    Parameters
    ----------
    source : path-like or array
        A FreeSurfer ``.label`` (its vertices are inside), an annotation ``.annot`` or a
        GIFTI label file ``.label.gii`` (the regions named after a colon, e.g.
        ``lh.aparc.annot:precentral,postcentral``; without names every labelled vertex but
        those of :data:`NON_CORTEX_NAMES`), or per-vertex values: an array, ``.npy``,
        ``.csv``/``.txt``, ``.mgh``/``.mgz``, a GIFTI shape or functional file (nonzero: inside).
    n_vertices : int
        The surface's vertex count (a ``.label`` of a larger surface is refused).

    Raises
    ------
    MeshError
        Unknown format, a label outside the surface, unknown region names, an empty mask.
    """
    if not isinstance(source, (str, Path)):
        return as_mask(source, n_vertices)
    text, names = _split_names(source)
    path = Path(text)
    if not path.is_file():
        raise MeshError(f"{path}: no such mask file")
    lower = path.name.lower()
    try:
        import nibabel as nib
        import nibabel.freesurfer as fs

        if lower.endswith(".label") and not lower.endswith(".label.gii"):
            index = np.asarray(fs.read_label(str(path)), dtype=np.int64)
            if index.size and (index.min() < 0 or index.max() >= n_vertices):
                raise MeshError(f"{path}: label vertices up to {index.max()} do not fit a surface of {n_vertices} "
                                "vertices (a label of another surface or hemisphere?)")
            mask = np.zeros(n_vertices, dtype=bool)
            mask[index] = True
            return as_mask(mask, n_vertices, str(path))
        if lower.endswith(".annot"):
            labels, ctab, region_names = fs.read_annot(str(path))
            table = {k: (n.decode() if isinstance(n, bytes) else str(n)) for k, n in enumerate(region_names)}
            return as_mask(_select(labels, table, names, str(path)), n_vertices, str(path))
        if lower.endswith((".gii", ".gii.gz")):
            from .io import _load_gifti

            img = _load_gifti(path)
            if img.labeltable is not None and img.labeltable.labels and (names is not None or
                                                                          img.darrays[0].intent == 1002):
                table = {lab.key: lab.label for lab in img.labeltable.labels}
                return as_mask(_select(np.asarray(img.darrays[0].data), table, names, str(path)), n_vertices,
                               str(path))
            if names is not None:
                raise MeshError(f"{path}: region names need a GIFTI label file (NIFTI_INTENT_LABEL with a label table)")
        if lower.endswith(".npy"):
            return as_mask(np.load(path, allow_pickle=False), n_vertices, str(path))
        if lower.endswith((".mgh", ".mgz")):
            return as_mask(np.asarray(nib.load(str(path)).dataobj).reshape(-1), n_vertices, str(path))
    except MeshError:
        raise
    except Exception as exc:  # nibabel raises anything from struct.error to ValueError
        raise MeshError(f"{path}: could not be read as a mask ({exc})") from exc
    from .io import read_vertex_values

    return as_mask(read_vertex_values(path, n_vertices), n_vertices, str(path))


def node_labels(faces, closest_face, barycentric, vertex_labels) -> np.ndarray:
    """Each band node takes the label of the corner of its closest face nearest to its closest point
    (the largest barycentric coordinate)."""
    corners = faces[closest_face]
    pick = np.argmax(barycentric, axis=1)
    return np.asarray(vertex_labels)[corners[np.arange(len(corners)), pick]].astype(np.int32)
