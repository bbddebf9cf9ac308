"""An interactive, self-contained HTML view of a map (plotly, WebGL; its JavaScript embedded: works offline).

Every part of the surface (both hemispheres) is a mesh coloured by the map, electrodes are dots,
a slider (and a play button) steps through the frames, the colour bar is in the map's unit (µV
for EEG stored in volts), and a panel below shows the map's RMS over the vertices along the
frames with the current frame marked. :func:`write_viewer` (``cortexflow view``) writes the page;
the report embeds the same view.
"""
from __future__ import annotations

import html
import os
from pathlib import Path

import h5py
import numpy as np

from ..io import frame_rms, read
from ..utils import length_factor
from .figures import display_scale

__all__ = ["viewer_figure", "viewer_html", "write_viewer", "viewer_path"]


def viewer_path(h5_path, name) -> Path:
    """``OUT.h5`` -> ``OUT_<map>_view.html``."""
    h5_path = Path(h5_path)
    return h5_path.with_name(f"{h5_path.stem}_{name}_view.html")


def _pick_frames(n_frames, frames, max_frames):
    if frames is not None:
        return np.arange(n_frames)[frames] if isinstance(frames, slice) else np.atleast_1d(frames).astype(int)
    return np.unique(np.linspace(0, n_frames - 1, min(n_frames, max_frames)).round().astype(int))


def viewer_figure(h5_path, name=None, *, frames=None, max_frames=30):
    """The plotly figure of map ``name`` (default ``regularized``, else the first map).

    ``frames``: the frames to step through (default: up to ``max_frames`` evenly spaced);
    only they are read.
    """
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    with h5py.File(h5_path, "r") as f:
        names = list(f.get("maps", {}))
    if not names:
        raise ValueError(f"{h5_path}: no maps to view")
    name = name or ("regularized" if "regularized" in names else names[0])
    if name not in names:
        raise KeyError(f"{h5_path}: no map named {name!r}; has {sorted(names)}")
    meta = read(h5_path, maps=[name], frames=[])
    n_frames = len(meta.maps[name].done)
    chosen = _pick_frames(n_frames, frames, max_frames)
    if chosen.size == 0 or chosen.min() < 0 or chosen.max() >= n_frames or np.any(np.diff(chosen) <= 0):
        raise ValueError(f"{h5_path}: frames must be increasing frames of 0..{n_frames - 1}, got {chosen.tolist()}")
    res = read(h5_path, maps=[name], frames=chosen.tolist())
    m = res.maps[name]
    values = m.data[..., 0] if m.data.shape[2] == 1 else np.linalg.norm(m.data, axis=2)  # (k, V)
    factor, unit = display_scale(m.unit, values)
    values = (values * factor).astype(np.float32)
    lo, hi = np.percentile(values, [1, 99])
    symmetric = lo < 0 < hi
    if symmetric:
        lo, hi = -max(-lo, hi), max(-lo, hi)
    times = res.times if res.times is not None and len(res.times) == n_frames else None

    def label(k):
        return f"t = {times[k]:.4g} s" if times is not None else f"frame {k}"

    V, F = res.vertices, res.faces
    part_of = res.part_of if res.part_of is not None else np.zeros(len(V), dtype=int)
    part_names = res.part_names or ["surface"]
    fig = make_subplots(rows=2, cols=1, row_heights=[0.78, 0.22], vertical_spacing=0.04,
                        specs=[[{"type": "scene"}], [{"type": "xy"}]])
    meshes = []
    for k, part in enumerate(part_names):
        index = np.flatnonzero(part_of == k)
        local = np.full(len(V), -1, dtype=np.int64)
        local[index] = np.arange(len(index))
        pf = local[F[np.all(part_of[F] == k, axis=1)]]
        meshes.append(index)
        fig.add_trace(go.Mesh3d(x=V[index, 0], y=V[index, 1], z=V[index, 2], i=pf[:, 0], j=pf[:, 1], k=pf[:, 2],
                                intensity=values[0, index], coloraxis="coloraxis", name=str(part),
                                flatshading=False, lighting={"ambient": 0.55, "diffuse": 0.6, "specular": 0.05},
                                hovertemplate=f"{part}<br>%{{intensity:.3g}} {unit}<extra></extra>"), row=1, col=1)
    if res.sensors is not None and res.surface_unit:
        p = res.sensors["positions"] / length_factor(res.surface_unit)
        fig.add_trace(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name="electrodes",
                                   text=res.sensors["names"], hovertemplate="%{text}<extra></extra>",
                                   marker={"size": 3, "color": "black"}), row=1, col=1)
    rms = frame_rms(h5_path, name) * factor
    x_all = times if times is not None else np.arange(n_frames)
    fig.add_trace(go.Scatter(x=x_all, y=rms, mode="lines", name="RMS over the vertices", line={"color": "#444"}),
                  row=2, col=1)
    marker = len(fig.data)
    x_chosen = x_all[chosen]
    fig.add_trace(go.Scatter(x=[x_chosen[0]], y=[rms[chosen[0]]], mode="markers", name="frame shown",
                             marker={"size": 10, "color": "crimson"}), row=2, col=1)
    fig.frames = [go.Frame(name=str(j), traces=list(range(len(meshes))) + [marker],
                           data=[go.Mesh3d(intensity=values[j, index]) for index in meshes]
                           + [go.Scatter(x=[x_chosen[j]], y=[rms[t]])])
                  for j, t in enumerate(chosen)]
    steps = [{"label": label(t), "method": "animate",
              "args": [[str(j)], {"mode": "immediate", "frame": {"duration": 0, "redraw": True},
                                  "transition": {"duration": 0}}]} for j, t in enumerate(chosen)]
    fig.update_layout(
        title=f"{name} ({unit})",
        title_font_size=12, height=860, margin={"l": 10, "r": 10, "t": 60, "b": 110},
        coloraxis={"colorscale": "RdBu_r" if symmetric else "Viridis", "cmin": float(lo), "cmax": float(hi),
                   "colorbar": {"title": {"text": unit}, "len": 0.7, "y": 0.62}},
        scene={"aspectmode": "data", "xaxis": {"visible": False}, "yaxis": {"visible": False},
               "zaxis": {"visible": False}, "camera": {"eye": {"x": 0.0, "y": -1.6, "z": 0.9}}},
        xaxis={"title": "time (s)" if times is not None else "frame"}, yaxis={"title": f"RMS ({unit})"},
        sliders=[{"active": 0, "steps": steps, "currentvalue": {"prefix": "frame shown: "}, "x": 0.08, "len": 0.92,
                  "y": -0.04, "yanchor": "top"}] if len(chosen) > 1 else [],
        updatemenus=[{"type": "buttons", "showactive": False, "x": 0.0, "y": -0.06, "yanchor": "top",
                      "buttons": [{"label": "play", "method": "animate",
                                   "args": [None, {"frame": {"duration": 300, "redraw": True},
                                                   "fromcurrent": True}]}]}] if len(chosen) > 1 else [],
        legend={"x": 0.8, "y": 0.99}, meta={"description": str(m.attrs.get("description", ""))})
    return fig


def viewer_html(h5_path, name=None, *, frames=None, max_frames=30, full_html=True) -> str:
    """The view as HTML with plotly's JavaScript inside (no network needed to open it)."""
    fig = viewer_figure(h5_path, name, frames=frames, max_frames=max_frames)
    text = fig.to_html(include_plotlyjs=True, full_html=full_html, auto_play=False,
                       config={"displaylogo": False, "responsive": True})
    description = fig.layout.meta.get("description") if fig.layout.meta else None
    if full_html and description:  # what the map is, above the view (the report says it itself)
        text = text.replace("<body>", f"<body><p style='font-family:sans-serif;max-width:70em'>"
                                      f"{html.escape(description)}</p>", 1)
    return text


def write_viewer(h5_path, name=None, out=None, *, frames=None, max_frames=60) -> Path:
    """Write the self-contained page (default ``OUT_<map>_view.html`` beside the file); returns its path."""
    with h5py.File(h5_path, "r") as f:
        names = list(f.get("maps", {}))
    chosen = name or ("regularized" if "regularized" in names else (names[0] if names else ""))
    out = viewer_path(h5_path, chosen) if out is None else Path(out)
    text = viewer_html(h5_path, name, frames=frames, max_frames=max_frames)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    return out
