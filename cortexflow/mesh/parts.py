"""Surfaces of several closed parts (two hemispheres, say), each on its own band.

A whole cortex is two closed surfaces that touch or even cross each other along the
medial wall: one band around both would mix the hemispheres wherever they come
closer than its reach. :func:`surface_level_set` builds one
:class:`~cortexflow.mesh.levelset.MeshLevelSet` per part instead; flows run on each
alone (:func:`cortexflow.mesh.regularize_vertices`), so nothing crosses between parts.
Contact or intersection *between* parts is therefore not an error; intersection
*within* a part still is (the inside/outside sign is undefined there).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .budget import FLOW_BYTES_PER_NODE_CHANNEL, memory_estimate
from .checks import MeshError, components
from .io import Mesh
from .levelset import MeshLevelSet, default_spacing, mesh_level_set, surface_gaps

__all__ = ["Part", "mesh_parts", "SurfaceLevelSet", "surface_level_set"]


@dataclass(frozen=True)
class Part:
    """One closed part of a mesh: its name, its vertices in the whole mesh, and itself as a mesh."""

    name: str
    vertices: np.ndarray
    mesh: Mesh


def mesh_parts(mesh: Mesh) -> list:
    """The parts of a mesh: those it names (``mesh.part_names``, ``mesh.part_of``), else its
    connected components ("surface" if there is one, "part 0", "part 1", ... otherwise).

    Raises
    ------
    MeshError
        Vertices no face uses, or a face whose corners lie in different parts.
    """
    name = mesh.source or "mesh"
    V = len(mesh.vertices)
    if mesh.part_of is not None:
        labels = np.asarray(mesh.part_of, dtype=np.int64)
        names = tuple(mesh.part_names)
        if labels.shape != (V,) or labels.min(initial=0) < 0 or labels.max(initial=0) >= len(names):
            raise MeshError(f"{name}: part_of must give each of the {V} vertices a part in 0..{len(names) - 1}")
    else:
        labels = components(mesh.faces, V)
        if np.any(labels < 0):
            raise MeshError(f"{name}: {int(np.sum(labels < 0))} vertices belong to no face; remove them "
                            "(cortexflow.mesh.repair_mesh) and map the values to the remaining vertices")
        count = int(labels.max()) + 1
        names = ("surface",) if count == 1 else tuple(f"part {k}" for k in range(count))
    corner = labels[mesh.faces]
    mixed = np.flatnonzero(np.any(corner != corner[:, :1], axis=1))
    if len(mixed):
        raise MeshError(f"{name}: {len(mixed)} faces join vertices of different parts (first: face {mixed[0]})")
    parts = []
    for k, part_name in enumerate(names):
        index = np.flatnonzero(labels == k)
        if not len(index):
            raise MeshError(f"{name}: part {part_name!r} has no vertices")
        local = np.full(V, -1, dtype=np.int64)
        local[index] = np.arange(len(index))
        faces = local[mesh.faces[corner[:, 0] == k]]
        source = f"{name} [{part_name}]" if len(names) > 1 else name
        parts.append(Part(part_name, index, Mesh(mesh.vertices[index], faces, mesh.unit, source)))
    return parts


@dataclass
class SurfaceLevelSet:
    """The level sets of the closed parts of a surface, one band each.

    Attributes
    ----------
    parts : tuple of Part
    levelsets : tuple of MeshLevelSet
        One per part, on the part's own vertices.
    vertices, faces : arrays
        The whole surface.
    unit : str
    spacing : float
        The grid spacing shared by the parts.
    """

    parts: tuple
    levelsets: tuple
    vertices: np.ndarray
    faces: np.ndarray
    unit: str
    spacing: float

    @property
    def names(self) -> tuple:
        return tuple(p.name for p in self.parts)

    @property
    def band_size(self) -> int:
        return sum(len(ls.band) for ls in self.levelsets)

    @property
    def half_width(self) -> float:
        """Band half-width in spacings (the same for every part)."""
        return self.levelsets[0].half_width

    @property
    def n_polyhedral(self) -> int:
        return sum(ls.n_polyhedral for ls in self.levelsets)

    def with_mask(self, mask) -> "SurfaceLevelSet":
        """Every part's level set split by the whole surface's vertex mask (V,) (see
        :meth:`MeshLevelSet.with_mask`); a part the mask leaves out entirely keeps its values."""
        from dataclasses import replace

        from .masks import as_mask

        mask = as_mask(mask, len(self.vertices), "mask")
        levelsets = tuple(ls.with_mask(mask[p.vertices]) if mask[p.vertices].any() else _frozen(ls)
                          for p, ls in zip(self.parts, self.levelsets))
        return replace(self, levelsets=levelsets)

    def fold_summary(self) -> dict:
        """The parts' fold reports together: vertex fractions over all vertices, node fractions over all nodes."""
        sums = [ls.folds.summary() for ls in self.levelsets]
        nv = np.array([len(ls.vertices) for ls in self.levelsets], dtype=float)
        nb = np.array([len(ls.band) for ls in self.levelsets], dtype=float)
        out = {"spacing": self.spacing, "reach": sums[0]["reach"]}
        for key, weight in (("fraction_vertices_bands_touch", nv), ("fraction_vertices_unresolved", nv),
                            ("fraction_band_nodes_at_contact", nb)):
            out[key] = float(np.dot([s[key] for s in sums], weight) / weight.sum())
        return out

    def to_arrays(self) -> dict:
        """Everything that defines it, as a flat dict of arrays (see :meth:`from_arrays`)."""
        out = {"names": np.array(self.names), "vertices": self.vertices, "faces": self.faces,
               "unit": np.str_(self.unit), "spacing": np.float64(self.spacing)}
        for k, (part, ls) in enumerate(zip(self.parts, self.levelsets)):
            out[f"part{k}.index"] = part.vertices
            out.update({f"part{k}.{key}": value for key, value in ls.to_arrays().items()})
        return out

    @classmethod
    def from_arrays(cls, arrays) -> "SurfaceLevelSet":
        names = [str(n) for n in np.asarray(arrays["names"])]
        unit = str(arrays["unit"])
        parts, levelsets = [], []
        for k, part_name in enumerate(names):
            prefix = f"part{k}."
            ls = MeshLevelSet.from_arrays({key[len(prefix):]: arrays[key] for key in arrays if key.startswith(prefix)})
            index = np.asarray(arrays[f"{prefix}index"])
            parts.append(Part(part_name, index, Mesh(ls.vertices, ls.faces, unit, part_name)))
            levelsets.append(ls)
        return cls(tuple(parts), tuple(levelsets), np.asarray(arrays["vertices"]), np.asarray(arrays["faces"]), unit,
                   float(arrays["spacing"]))


def _frozen(ls):
    """A part entirely outside a mask: every vertex labelled 0, so its values are kept."""
    from dataclasses import replace

    return replace(ls, vertex_labels=np.zeros(len(ls.vertices), dtype=np.int32),
                   node_labels=np.zeros(len(ls.band), dtype=np.int32))


def surface_level_set(mesh: Mesh, spacing: float | None = None, *, max_memory=None, channels: int = 1,
                      extra_bytes: float = 0, bytes_per_channel: float = FLOW_BYTES_PER_NODE_CHANNEL,
                      **options) -> SurfaceLevelSet:
    """One narrow-band level set per closed part of ``mesh`` (see :func:`mesh_parts`).

    Parameters
    ----------
    mesh : Mesh
    spacing : float, optional
        Grid spacing in mesh units, shared by the parts; default: the finest of the
        parts' :func:`~cortexflow.mesh.default_spacing` (what resolves the tightest folds).
    max_memory : float, optional
        Refuse (:class:`~cortexflow.mesh.budget.MemoryLimitError`, before anything is built) if
        the estimated memory of the level set and of a flow of ``channels`` channels, plus
        ``extra_bytes``, exceeds this many bytes; default: the memory available now.
    channels : int
    extra_bytes : float
    bytes_per_channel : float
        The flow's bytes per node and channel (default: the explicit schemes').
    **options
        Passed on to :func:`~cortexflow.mesh.mesh_level_set` for every part.

    Raises
    ------
    MeshError
        A part that is open, non-manifold or intersects itself, or whose repair would
        change its vertices (per-vertex data would no longer match).
    """
    def budget(h):
        estimate = memory_estimate(mesh.vertices, mesh.faces, h, unit=mesh.unit, channels=channels,
                                   extra_bytes=extra_bytes, half_width=options.get("half_width"),
                                   bytes_per_channel=bytes_per_channel)
        estimate.check(max_memory, name=mesh.source or "mesh", vertices=mesh.vertices)

    if spacing is not None:
        budget(spacing)
    parts = mesh_parts(mesh)
    # The parts are built side by side in threads: the build is numpy and scipy work that releases the GIL
    # for most of its time (the level sets stage of benchmarks/bench_recording.py), with the same arrays as
    # one after the other; a part's error is raised as it would be alone.
    with ThreadPoolExecutor(max_workers=min(len(parts), os.cpu_count() or 1)) as pool:
        gaps = list(pool.map(lambda p: surface_gaps(p.mesh.vertices, p.mesh.faces), parts))
        if spacing is None:
            spacing = min(default_spacing(p.mesh.vertices, p.mesh.faces, g) for p, g in zip(parts, gaps))
            budget(spacing)

        def build(part, part_gaps):
            ls = mesh_level_set(part.mesh.vertices, part.mesh.faces, spacing, unit=mesh.unit,
                                name=part.mesh.source, gaps=part_gaps, **options)
            if len(ls.vertices) != len(part.vertices):
                raise MeshError(f"{part.mesh.source}: repairing the mesh changed its vertex count "
                                f"({len(part.vertices)} -> {len(ls.vertices)}): duplicate or unreferenced vertices; "
                                f"repair it first (cortexflow.mesh.repair_mesh) and map the values to the repaired "
                                f"vertices")
            return ls

        levelsets = list(pool.map(build, parts, gaps))
    return SurfaceLevelSet(tuple(parts), tuple(levelsets), np.asarray(mesh.vertices, dtype=float),
                           np.asarray(mesh.faces, dtype=np.int64), mesh.unit, float(spacing))
