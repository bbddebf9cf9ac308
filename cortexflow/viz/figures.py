"""Figures of surface maps and flow diagnostics (matplotlib, Agg backend: no display needed).

Every function takes plain arrays and writes a PNG; :func:`png_bytes` gives the
same figure as bytes for embedding in a report.
"""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

__all__ = ["surface_maps_figure", "energy_figure", "save", "png_bytes", "VIEWS"]

# (elevation, azimuth) of the camera; a left hemisphere is seen laterally from -x
VIEWS = {"lateral": (0.0, 180.0), "medial": (0.0, 0.0), "dorsal": (90.0, 270.0), "ventral": (-90.0, 90.0)}


def _hemisphere_views(vertices, views):
    """Swap lateral and medial for a right hemisphere (centroid at x > 0)."""
    right = np.mean(vertices[:, 0]) > 0 and np.min(vertices[:, 0]) > -0.1 * np.ptp(vertices[:, 0])
    out = []
    for name in views:
        elev, azim = VIEWS[name]
        if right and name in ("lateral", "medial"):
            azim = (azim + 180.0) % 360.0
        out.append((name, elev, azim))
    return out


def _draw_surface(ax, vertices, faces, values, norm, cmap, elev, azim):
    tri = vertices[faces]
    face_values = np.asarray(values, dtype=float)[faces].mean(axis=1)
    colors = plt.get_cmap(cmap)(norm(face_values))
    # simple Lambert shading toward the camera so that folds stay visible
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    e, a = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    shade = 0.45 + 0.55 * np.abs(normals @ eye)
    colors[:, :3] *= shade[:, None]
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolors=colors, linewidths=0.1))
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    mid, half = (lo + hi) / 2, np.max(hi - lo) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.6)
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()


def surface_maps_figure(vertices, faces, maps, *, views=("lateral", "medial"), cmap="RdBu_r", symmetric=None,
                        unit="", title=None):
    """One row per map, one column per view; all maps share one colour scale.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (F, 3) ndarray of int
    maps : dict of str -> (V,) ndarray
        E.g. ``{"before": u0, "after": u}``.
    views : sequence of {'lateral', 'medial', 'dorsal', 'ventral'}
    cmap : str
    symmetric : bool, optional
        Colour scale symmetric about zero (default: when the values change sign).
    unit : str
        Shown on the colour bar.
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    arrays = {k: np.asarray(v, dtype=float).reshape(-1) for k, v in maps.items()}
    for name, values in arrays.items():
        if values.size != len(vertices):
            raise ValueError(f"surface_maps_figure: map {name!r} has {values.size} values, expected one per "
                             f"vertex ({len(vertices)})")
    stacked = np.concatenate(list(arrays.values()))
    finite = stacked[np.isfinite(stacked)]
    lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    if symmetric is None:
        symmetric = lo < 0 < hi
    if symmetric:
        lo, hi = -max(abs(lo), abs(hi)), max(abs(lo), abs(hi))
    if hi <= lo:
        hi = lo + 1.0
    norm = Normalize(lo, hi)
    cams = _hemisphere_views(vertices, views)
    fig = plt.figure(figsize=(3.0 * len(cams) + 0.9, 2.6 * len(arrays) + 0.3))
    for r, (name, values) in enumerate(arrays.items()):
        for c, (view, elev, azim) in enumerate(cams):
            ax = fig.add_subplot(len(arrays), len(cams), r * len(cams) + c + 1, projection="3d")
            _draw_surface(ax, vertices, faces, values, norm, cmap, elev, azim)
            ax.set_title(f"{name} — {view}", fontsize=9)
    fig.subplots_adjust(left=0.0, right=0.86, bottom=0.02, top=0.92, wspace=0.0, hspace=0.08)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, cax=fig.add_axes([0.89, 0.25, 0.02, 0.5]), label=unit)
    if title:
        fig.suptitle(title)
    return fig


def energy_figure(energy_time, energy, *, labels=None, title="Energy along the flow", unit=""):
    """Energy against flow time, one curve per frame (rows of the (K, S) arrays).

    Curves that are all NaN (frames without a history) are skipped.
    """
    energy_time = np.atleast_2d(np.asarray(energy_time, dtype=float))
    energy = np.atleast_2d(np.asarray(energy, dtype=float))
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for k in range(energy.shape[0]):
        if np.all(np.isnan(energy[k])):
            continue
        ax.plot(energy_time[k], energy[k], label=None if labels is None else labels[k])
    ax.set_xlabel(f"flow time{f' ({unit})' if unit else ''}")
    ax.set_ylabel("energy")
    ax.set_title(title)
    if labels is not None and len(labels) <= 10:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def save(fig, path, dpi=110) -> Path:
    """Write a figure as PNG and close it."""
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def png_bytes(fig, dpi=90) -> bytes:
    """A figure as PNG bytes (the figure is closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()
