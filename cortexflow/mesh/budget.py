"""How much memory a level-set run needs, estimated from the surface before anything is built.

A narrow band of half-width w grid spacings around a surface of area A holds about
A / h^2 x 2 w nodes at spacing h (a shell: docs/benchmarks-meshes.md finds 0.91-0.98 of
this on fsaverage5's folded pial surface, about 1.0 on a sphere). Per node, building the
band peaks at :data:`BUILD_BYTES_PER_NODE`; the finished band keeps
:data:`BAND_BYTES_PER_NODE`, and a flow adds :data:`FLOW_BYTES_PER_NODE_CHANNEL` for every
channel it runs at once (state and scratch arrays; ``benchmarks/bench_memory.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import required_half_width
from ..utils import logger
from ..utils.budget import available_memory, format_bytes
from .checks import check_units

__all__ = ["MemoryEstimate", "MemoryLimitError", "memory_estimate", "channels_that_fit", "surface_area",
           "BUILD_BYTES_PER_NODE",
           "BAND_BYTES_PER_NODE", "FLOW_BYTES_PER_NODE_CHANNEL", "SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL"]

#: peak bytes per band node while the level set is built: fsaverage5's pial surface from h = 1 mm to
#: 0.5 mm, (1886 - 674) MB of peak memory for (2,826,455 - 657,161) more nodes (docs/benchmarks-meshes.md)
BUILD_BYTES_PER_NODE = 560
#: bytes per node the finished band keeps (105 MB for 657,161 nodes, the same table)
BAND_BYTES_PER_NODE = 160
#: a flow's peak bytes per node and channel under the explicit schemes (benchmarks/bench_memory.py
#: measures 88-106 for heat and Beltrami: the fused kernels keep no (N, n, m) arrays)
FLOW_BYTES_PER_NODE_CHANNEL = 110
#: the same under the semi-implicit scheme (the face coefficients, the Krylov vectors and each channel's
#: multigrid hierarchy; bench_memory.py with TV: 429 for one channel, 374 for eight: the one-channel figure)
SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL = 500


class MemoryLimitError(ValueError):
    """A run would need more memory than allowed; the message gives the estimate and a spacing that fits."""


def surface_area(vertices, faces) -> float:
    """Total area of a triangle mesh, in its unit squared."""
    v, f = np.asarray(vertices, dtype=float), np.asarray(faces)
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


@dataclass(frozen=True)
class MemoryEstimate:
    """The estimated peak memory of a run: level set and flow (``channels`` at once) plus ``extra_bytes``
    (inputs held in memory)."""

    area: float
    spacing: float
    half_width: float
    channels: int
    extra_bytes: float
    unit: str
    bytes_per_channel: float = FLOW_BYTES_PER_NODE_CHANNEL

    @property
    def nodes(self) -> float:
        return self.area / self.spacing**2 * 2 * self.half_width

    def per_node(self) -> float:
        return max(BUILD_BYTES_PER_NODE, BAND_BYTES_PER_NODE + self.bytes_per_channel * self.channels)

    @property
    def bytes(self) -> float:
        return self.nodes * self.per_node() + self.extra_bytes

    def spacing_that_fits(self, limit) -> float | None:
        """The finest spacing whose estimate is within ``limit`` (None if the inputs alone exceed it)."""
        room = limit - self.extra_bytes
        if room <= 0:
            return None
        return float(self.spacing * np.sqrt(self.nodes * self.per_node() / room))

    def check(self, limit=None, *, name="mesh", vertices=None):
        """Raise :class:`MemoryLimitError` if the estimate exceeds ``limit`` bytes (None: the memory
        available now). ``vertices``: the mesh's, for a unit hint when its size is not anatomical."""
        explicit = limit is not None
        limit = available_memory() if limit is None else float(limit)
        need = self.bytes
        logger.debug("%s: about %.3g band nodes, %s of memory (limit %s)", name, self.nodes, format_bytes(need),
                     format_bytes(limit))
        if need <= limit:
            return
        fits = self.spacing_that_fits(limit)
        advice = (f"a spacing of {fits:.3g} {self.unit} or coarser fits" if fits is not None else
                  f"the inputs alone need {format_bytes(self.extra_bytes)}")
        hint = ""
        if vertices is not None:
            try:
                check_units(vertices, self.unit, name=name)
            except ValueError as err:
                hint = f" ({str(err).split(': ', 1)[-1]})"
        raise MemoryLimitError(
            f"{name}: at spacing {self.spacing:.3g} {self.unit} the level set would have about {self.nodes:.3g} band "
            f"nodes and the run would need about {format_bytes(need)} of memory ({self.channels} channel"
            f"{'s' if self.channels != 1 else ''} in the flow), more than the "
            f"{'limit of ' + format_bytes(limit) if explicit else format_bytes(limit) + ' available now'}; "
            f"{advice}, or raise the limit (--max-memory, [run] max_memory){hint}")


def memory_estimate(vertices, faces, spacing, *, unit="mm", channels=1, extra_bytes=0, half_width=None,
                    bytes_per_channel=FLOW_BYTES_PER_NODE_CHANNEL):
    """A :class:`MemoryEstimate` of a run on a mesh at ``spacing`` (nothing is built); ``bytes_per_channel``:
    the flow's bytes per node and channel (:data:`SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL` for that scheme)."""
    width = required_half_width(3, 2) if half_width is None else float(half_width)
    return MemoryEstimate(surface_area(vertices, faces), float(spacing), width, int(channels), float(extra_bytes),
                          unit, float(bytes_per_channel))


def channels_that_fit(band_nodes, n_channels, limit=None, *, extra_bytes=0,
                      bytes_per_channel=FLOW_BYTES_PER_NODE_CHANNEL) -> int:
    """How many of ``n_channels`` a flow on a built band of ``band_nodes`` nodes can run at once (one at
    the least): within ``limit`` bytes less the band and ``extra_bytes`` held, or (None) within the
    memory available now, which already leaves out what this process holds."""
    if limit is None:
        room = available_memory()
    else:
        room = float(limit) - extra_bytes - BAND_BYTES_PER_NODE * band_nodes
    return int(min(n_channels, max(1, room // (bytes_per_channel * band_nodes))))
