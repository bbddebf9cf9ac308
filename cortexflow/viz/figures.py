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

__all__ = ["surface_maps_figure", "energy_figure", "time_course_figure", "display_scale", "energy_unit",
           "energy_exponent", "save", "png_bytes", "VIEWS"]

# (elevation, azimuth) of the camera; a left hemisphere is seen laterally from -x
VIEWS = {"lateral": (0.0, 180.0), "medial": (0.0, 0.0), "dorsal": (90.0, 270.0), "ventral": (-90.0, 90.0)}
_VOLT_PREFIXES = ((1.0, "V"), (1e-3, "mV"), (1e-6, "µV"), (1e-9, "nV"))


def display_scale(unit, values=None):
    """(factor, label) to show values stored in ``unit``: volts in the prefix that suits their size
    (EEG maps stored in V, 0.1-100 µV, are shown in µV), other units as they are."""
    if unit != "V" or values is None:
        return 1.0, unit
    finite = np.abs(np.asarray(values, dtype=float))
    finite = finite[np.isfinite(finite)]
    size = float(np.percentile(finite, 99)) if finite.size else 1.0
    for factor, label in _VOLT_PREFIXES:
        if size >= 0.1 * factor:  # 0.5 µV rather than 500 nV
            return 1.0 / factor, label
    return 1e9, "nV"


def energy_exponent(flow, p) -> float:
    """The power of the data unit in a flow's energy: p for the p-harmonic family (2: heat, isotropic;
    1: TV), 2 for Beltrami's excess area over beta^2."""
    if flow in ("beltrami", "heat", "isotropic"):
        return 2.0
    return 1.0 if flow == "tv" else float(p)


def energy_unit(flow, p, data_unit, length_unit) -> str:
    """The unit of a flow's energy: (data unit)^q (length unit)^(2 - q), q = :func:`energy_exponent`."""
    u, L = data_unit or "data unit", length_unit or "length unit"
    q = energy_exponent(flow, p)
    if q == 2.0:
        return f"{u}²"
    return f"{u}^{q:g} {L}^{2 - q:g}" if q != 1.0 else f"{u} {L}"


def _hemisphere_views(vertices, views, side=None):
    """Swap lateral and medial for a right hemisphere (``side``, or the centroid at x > 0)."""
    right = (side == "right") if side is not None else (
        np.mean(vertices[:, 0]) > 0 and np.min(vertices[:, 0]) > -0.1 * np.ptp(vertices[:, 0]))
    out = []
    for name in views:
        elev, azim = VIEWS[name]
        if right and name in ("lateral", "medial"):
            azim = (azim + 180.0) % 360.0
        out.append((name, elev, azim))
    return out


def _draw_surface(ax, vertices, faces, values, norm, cmap, elev, azim, sensors=None):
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
    if sensors is not None and len(sensors):
        # the electrodes on the camera's side of the surface, as black dots
        front = (sensors - vertices.mean(axis=0)) @ eye > 0
        ax.scatter(*sensors[front].T, s=6, c="k", depthshade=False)
    ax.set_box_aspect((1, 1, 1), zoom=1.6)
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()


def _hemispheres(vertices, faces, part_of, part_names):
    """[(name, side, vertices, faces)] of each part (one entry for a surface of one part)."""
    if part_of is None:
        return [("", None, vertices, faces)]
    out = []
    for k, name in enumerate(part_names):
        index = np.flatnonzero(part_of == k)
        local = np.full(len(vertices), -1, dtype=np.int64)
        local[index] = np.arange(len(index))
        keep = np.all(part_of[faces] == k, axis=1)
        side = {"left": "left", "lh": "left", "right": "right", "rh": "right"}.get(str(name).lower())
        out.append((str(name), side, vertices[index], local[faces[keep]]))
    return out


def surface_maps_figure(vertices, faces, maps, *, views=("lateral", "medial"), cmap="RdBu_r", symmetric=None,
                        unit="", title=None, part_of=None, part_names=(), sensors=None):
    """One row per map, one column per view of each part; all maps share one colour scale.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (F, 3) ndarray of int
    maps : dict of str -> (V,) ndarray
        E.g. ``{"before": u0, "after": u}``, in the unit shown (see :func:`display_scale`).
    views : sequence of {'lateral', 'medial', 'dorsal', 'ventral'}
    cmap : str
    symmetric : bool, optional
        Colour scale symmetric about zero (default: when the values change sign).
    unit : str
        Shown on the colour bar.
    title : str, optional
    part_of, part_names : optional
        A surface of several parts (two hemispheres): each part is drawn alone in every
        view, so that a hemisphere's medial side is its own (not the other's lateral side).
    sensors : (C, 3) ndarray, optional
        Electrode positions in the surface's unit, drawn as dots where they face the camera.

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
    part_of = None if part_of is None else np.asarray(part_of)
    columns = []  # (label, part vertex index or None, elev, azim, part vertices, part faces)
    for name, side, pv, pf in _hemispheres(vertices, faces, part_of, part_names):
        index = None if part_of is None else np.flatnonzero(part_of == list(part_names).index(name))
        for view, elev, azim in _hemisphere_views(pv, views, side):
            columns.append((f"{name} {view}".strip(), index, elev, azim, pv, pf))
    height = 2.6 * len(arrays) + 0.6
    fig = plt.figure(figsize=(3.0 * len(columns) + 0.9, height))
    for r, (name, values) in enumerate(arrays.items()):
        for c, (label, index, elev, azim, pv, pf) in enumerate(columns):
            ax = fig.add_subplot(len(arrays), len(columns), r * len(columns) + c + 1, projection="3d")
            _draw_surface(ax, pv, pf, values if index is None else values[index], norm, cmap, elev, azim, sensors)
            ax.set_title(f"{name} — {label}", fontsize=9)
    fig.subplots_adjust(left=0.0, right=0.86, bottom=0.02, top=1 - 0.55 / height, wspace=0.0, hspace=0.08)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, cax=fig.add_axes([0.89, 0.25, 0.02, 0.5]), label=unit)
    if title:
        fig.suptitle(title, y=1 - 0.1 / height, va="top")
    return fig


def time_course_figure(times, curves, *, unit="", mark=None, title="Root-mean-square over the vertices"):
    """Curves over time (e.g. each map's RMS over the vertices), with the frame shown in the maps marked.

    ``times`` (T,) in seconds (or frame numbers: pass ``times=None``); ``curves``: {label: (T,)}
    in ``unit``; ``mark``: the time to mark.
    """
    fig, ax = plt.subplots(figsize=(6.5, 3.0))
    for label, y in curves.items():
        y = np.asarray(y, dtype=float)
        x = np.arange(len(y)) if times is None else np.asarray(times, dtype=float)
        ax.plot(x, y, label=label, marker="." if len(y) <= 50 else None)
    if mark is not None:
        ax.axvline(mark, color="0.4", linestyle="--", linewidth=1, label="frame shown")
    ax.set_xlabel("frame" if times is None else "time (s)")
    ax.set_ylabel(f"RMS ({unit})" if unit else "RMS")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def energy_figure(energy_time, energy, *, labels=None, title="Energy along the flow", unit="", energy_unit=""):
    """Energy against flow time, one curve per frame (rows of the (K, S) arrays).

    ``unit``: of the flow time (e.g. mm²); ``energy_unit``: of the energy (see :func:`energy_unit`).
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
    ax.set_ylabel(f"energy ({energy_unit})" if energy_unit else "energy")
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
