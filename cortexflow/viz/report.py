"""A self-contained HTML report of one run, written next to its HDF5 file.

The page embeds its figures (PNG, base64) and an interactive view (plotly), so it can
be mailed or archived alone: inputs with their SHA-256, the full configuration,
warnings, what the maps are, the maps before and after regularization on lateral and
medial views of each hemisphere with the electrodes, their time course, the sensors'
coregistration table, energy curves and per-frame diagnostics.
"""
from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path

import h5py
import matplotlib.pyplot as plt
import numpy as np

from ..io import frame_rms, read
from ..utils import length_factor
from . import figures

__all__ = ["write_report", "report_path", "display_frame", "result_figures"]


def report_path(h5_path) -> Path:
    """``OUT.h5`` -> ``OUT.html``."""
    return Path(h5_path).with_suffix(".html")


def display_frame(h5_path) -> int:
    """The frame with the largest RMS (the most informative one to show) of the file's first map."""
    with h5py.File(h5_path, "r") as f:
        names = list(f.get("maps", {}))
    if not names:
        return 0
    rms = frame_rms(h5_path, names[0])
    return int(np.nanargmax(rms)) if np.any(np.isfinite(rms)) else 0


def _scalar(values):
    """(V, m) -> (V,): the single channel, or the vector norm."""
    return values[:, 0] if values.shape[1] == 1 else np.linalg.norm(values, axis=1)


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _table(rows, header=None) -> str:
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>")
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _fmt(x) -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.4g}"


def result_figures(h5_path) -> dict:
    """The figures of a file: ``"maps"`` (up to four maps at the most informative frame, lateral and
    medial views of each hemisphere, electrodes as dots, in the unit that suits them: µV for EEG in
    V), ``"time_course"`` (every map's RMS over the vertices along the frames, the frame shown
    marked) and ``"energy_<map>"`` (energy along the flow for up to six frames, with units).
    Only that one frame of the maps is read (the time course streams the file)."""
    t = display_frame(h5_path)
    res = read(h5_path, frames=[t])
    out = {}
    if res.maps and res.vertices is not None:
        first = next(iter(res.maps.values()))
        when = f", t = {res.times[t]:.4g} s" if res.times is not None and len(res.times) > t else ""
        vec = first.data.shape[2] > 1
        shown = {name: _scalar(m.data[0]) for name, m in list(res.maps.items())[:4]}
        factor, unit = figures.display_scale(first.unit, np.concatenate(list(shown.values())))
        sensors = None
        if res.sensors is not None and res.surface_unit:
            sensors = res.sensors["positions"] / length_factor(res.surface_unit)
        out["maps"] = figures.surface_maps_figure(res.vertices, res.faces,
                                                  {k: v * factor for k, v in shown.items()}, unit=unit,
                                                  cmap="viridis" if vec else "RdBu_r",
                                                  title=f"frame {t}{when}" + (" (vector norm)" if vec else ""),
                                                  part_of=res.part_of, part_names=res.part_names, sensors=sensors)
        n_frames = len(first.done)
        if n_frames > 1:
            curves = {name: frame_rms(h5_path, name) * factor for name in list(res.maps)[:4]}
            times = res.times if res.times is not None and len(res.times) == n_frames else None
            out["time_course"] = figures.time_course_figure(times, curves, unit=unit,
                                                            mark=None if times is None else times[t])
    for name, m in res.maps.items():
        d = m.diagnostics
        if "energy" in d and np.any(np.isfinite(d["energy"])):
            pick = np.unique(np.linspace(0, len(d["energy"]) - 1, min(6, len(d["energy"]))).astype(int))
            length = res.surface_unit or ""
            flow, p = m.parameters.get("flow"), m.parameters.get("p", 2.0)
            # EEG energies in µV to the energy's power of the data unit
            factor, unit = (1e6, "µV") if m.unit == "V" else (1.0, m.unit)
            scale = factor ** figures.energy_exponent(flow, p)
            out[f"energy_{name}"] = figures.energy_figure(
                d["energy_time"][pick], d["energy"][pick] * scale, labels=[f"frame {k}" for k in pick],
                title=f"Energy along the flow: {name}", unit=f"{length}²" if length else "",
                energy_unit=figures.energy_unit(flow, p, unit, length))
    return out


def _sensor_table(res) -> str:
    """Per sensor: distance to the surface and to the scalp (the coregistration check's), in mm."""
    s = res.sensors
    if not s or "distance_to_surface" not in s:
        return ""
    scalp = s.get("distance_to_scalp")
    # the check's thresholds, as the run stored them
    sensor_max, median_max = s.get("scalp_sensor_max", np.inf), s.get("scalp_median_max", np.inf)
    rows = []
    for k, name in enumerate(s["names"]):
        row = [name, f"{1e3 * s['distance_to_surface'][k]:.1f}"]
        if scalp is not None:
            far = scalp[k] > sensor_max
            row += [f"{1e3 * scalp[k]:.1f}", f"over {sensor_max * 1e3:.0f} mm off the scalp" if far else ""]
        rows.append(row)
    header = ("sensor", "to the surface (mm)") + (("to the scalp (mm)", "") if scalp is not None else ())
    text = "<p>Electrodes sit on the scalp: in the surface's frame they lie within a few mm of a head surface"
    text += (f" (median under {median_max * 1e3:.0f} mm in a right frame)" if np.isfinite(median_max) else "")
    text += " and 1-4 cm above the cortex.</p>"
    if scalp is not None:
        text += f"<p>Median distance to the scalp: {1e3 * np.median(scalp):.1f} mm.</p>"
    return "<h2>Sensors and coregistration</h2>" + text + _table(rows, header=header)


_CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;font-size:90%}
th{background:#f0f0f0}pre{background:#f7f7f7;padding:1em;overflow-x:auto;font-size:85%}
.warn{background:#fff3cd;border:1px solid #e0c060;padding:0.5em 1em}img{max-width:100%}"""


def write_report(h5_path, out=None, *, warnings=None, summary=None, title=None, viewer=True) -> Path:
    """Write the HTML report of a cortexflow file.

    Parameters
    ----------
    h5_path : path-like
        A complete cortexflow HDF5 file.
    out : path-like, optional
        Default: the HDF5 path with ``.html``.
    warnings : list of str, optional
        Shown in a highlighted box, after those stored in the file (root attribute ``warnings``).
    summary : dict, optional
        Extra ``{label: value}`` rows (e.g. errors against a ground truth).
    title : str, optional
    viewer : bool
        Embed the interactive view of the first map (plotly, its JavaScript included: the page
        stays self-contained, a few MB larger).

    Returns
    -------
    Path of the report.
    """
    res = read(h5_path, frames=[])  # metadata and diagnostics; the figures read their one frame
    out = report_path(h5_path) if out is None else Path(out)
    notes = list(res.warnings) + list(warnings or [])
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title or res.path.name)}"
             f"</title><style>{_CSS}</style></head><body>",
             f"<h1>{html.escape(title or 'cortexflow report')}: {html.escape(res.path.name)}</h1>"]
    parts.append(_table([("format version", res.format_version), ("cortexflow version", res.cortexflow_version),
                         ("created (UTC)", res.created), ("complete", res.complete)]))
    if summary:
        parts.append("<h2>Summary</h2>" + _table([(k, v if isinstance(v, str) else _fmt(v))
                                                  for k, v in summary.items()]))
    parts.append("<h2>Warnings</h2>")
    parts.append("".join(f"<p class='warn'>{html.escape(w)}</p>" for w in notes) if notes else "<p>None.</p>")
    parts.append("<h2>Inputs</h2>")
    parts.append(_table([(role, i["name"], i["sha256"]) for role, i in res.inputs.items()],
                        header=("role", "file", "SHA-256")) if res.inputs else "")
    builtin = [f"{section} {res.config[section][key]}" for section, key in
               (("mesh", "path"), ("values", "path"), ("sensors", "montage"))
               if section in res.config and not res.inputs.get(section)]
    if builtin:
        parts.append("<p>Built-in data (shipped with nilearn and MNE): " + html.escape("; ".join(builtin)) + "</p>")
    if res.vertices is not None:
        parts.append(f"<p>Surface: {len(res.vertices)} vertices, {len(res.faces)} faces, unit {res.surface_unit}."
                     + (f" Sensors: {len(res.sensors['names'])}." if res.sensors else "")
                     + (f" Level-set band: {len(res.levelset['band_indices'])} grid points at spacing "
                        f"{res.levelset['spacing'].tolist()} {res.levelset['unit']}." if res.levelset else "") + "</p>")
    parts.append("<h2>Maps</h2>")
    parts.append(_table([(m.name, "×".join(map(str, (len(m.done),) + m.data.shape[1:])), m.unit, m.step,
                          json.dumps(m.parameters))
                         for m in res.maps.values()], header=("map", "shape (T, V, m)", "unit", "step", "parameters")))
    meanings = {m.attrs["description"] for m in res.maps.values() if m.attrs.get("description")}
    parts.extend(f"<p><b>What the maps are.</b> {html.escape(text)}</p>" for text in sorted(meanings))
    figs = result_figures(h5_path)
    if "maps" in figs:
        parts.append("<h2>Before and after</h2>" + _img(figures.png_bytes(figs.pop("maps")), "maps"))
    if "time_course" in figs:
        parts.append("<h2>Time course</h2>" + _img(figures.png_bytes(figs.pop("time_course")), "time course"))
    if viewer and res.maps and res.vertices is not None:
        from .viewer import viewer_html

        parts.append("<h2>Interactive view</h2><p>Drag to turn, scroll to zoom, the slider picks the frame "
                     "(<code>cortexflow view</code> writes this view alone).</p>"
                     + viewer_html(h5_path, full_html=False))
    parts.append(_sensor_table(res))
    parts.append("<h2>Diagnostics</h2>")
    for name, m in res.maps.items():
        d = m.diagnostics
        if not d or "seconds" not in d:
            continue
        rows = [("frames", len(m.done)),
                ("energy, initial (mean over frames)", _fmt(float(np.nanmean(d["energy_initial"])))),
                ("energy, final (mean over frames)", _fmt(float(np.nanmean(d["energy_final"])))),
                ("constraint residual (max)", _fmt(float(np.nanmax(d["residual"]))
                                                   if np.any(np.isfinite(d["residual"])) else None)),
                ("time steps per frame (mean)", _fmt(float(np.nanmean(d["steps"])))),
                ("compute seconds (sum over frames)", _fmt(float(np.nansum(d["seconds"]))))]
        parts.append(f"<h3>{html.escape(name)}</h3>" + _table(rows))
        if f"energy_{name}" in figs:
            parts.append(_img(figures.png_bytes(figs.pop(f"energy_{name}")), f"energy {name}"))
    for fig in figs.values():  # figures of maps without a diagnostics table
        plt.close(fig)
    parts.append("<h2>Configuration</h2><pre>" + html.escape(json.dumps(res.config, indent=2, sort_keys=True))
                 + "</pre>")
    parts.append("</body></html>")
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("\n".join(parts), encoding="utf-8")
    os.replace(tmp, out)
    return out
