"""The demo: synthetic EEG from known sources, carried onto a real cortex and regularized.

``cortexflow demo`` (or :func:`run_demo`) runs, offline:

1. nilearn's fsaverage5 pial surface (left hemisphere, shipped with nilearn, mm);
2. MNE's ``fsaverage_1005`` montage restricted to the 64 channels of ``biosemi64``
   (same frame as fsaverage5, metres);
3. synthetic EEG from three current dipoles on the cortex (MNE's four-shell sphere head,
   0.25 µV sensor noise; :func:`data_synth.eeg.simulate_eeg`), whose exact potential
   at every cortex vertex (radially projected onto the head sphere) is the ground truth;
4. spherical-spline interpolation onto the cortex vertices;
5. Beltrami regularization of every frame on the cortex's narrow-band level set;
6. ``demo.h5``, PNG figures, the HTML report ``demo.html`` and a printed summary
   of the errors against the ground truth, before and after regularization.

The same run is a pipeline file, written beside the outputs as ``demo.toml``:
``cortexflow run cortexflow-demo/demo.toml`` reproduces it.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..io import OutputExistsError, read
from ..pipeline import run_pipeline, validate_config
from ..pipeline.steps import render

__all__ = ["DEMO_CONFIG", "run_demo", "errors_against_truth"]

DEMO_CONFIG = {
    # serial: the frames share one level set whose set-up costs more than a frame (a process pool
    # would repeat it in every worker)
    "run": {"output": "demo.h5", "backend": "serial", "report": False, "figures": False},
    "mesh": {"path": "fsaverage5:pial_left"},
    "levelset": {"spacing": 2.0},
    "sensors": {"montage": "fsaverage_1005", "channels": "biosemi64"},
    "synthetic": {"dipoles": 3, "frames": 8, "sfreq": 250.0, "noise": 0.25, "model": "mne-sphere", "seed": 1},
    "interpolate": {"method": "spline"},
    # EEG is in volts and the cortex in mm, so beta is in mm/V: 1e6 makes gradients of 1 uV/mm count
    "regularize": {"flow": "beltrami", "beta": 1e6, "time": 100.0},
}


def errors_against_truth(estimate, truth):
    """Relative L2 error over all frames and vertices, and the mean per-frame correlation."""
    estimate = np.asarray(estimate, dtype=float).reshape(len(estimate), -1)
    truth = np.asarray(truth, dtype=float).reshape(len(truth), -1)
    rel = float(np.linalg.norm(estimate - truth) / np.linalg.norm(truth))
    corr = float(np.mean([np.corrcoef(e, t)[0, 1] for e, t in zip(estimate, truth)]))
    return rel, corr


def _toml(config) -> str:
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    return "\n".join(f"[{section}]\n" + "\n".join(f"{k} = {value(v)}" for k, v in table.items()) + "\n"
                     for section, table in config.items())


def run_demo(out_dir="cortexflow-demo", *, overwrite=False, quiet=False) -> dict:
    """Run the demo into ``out_dir`` and print its summary.

    Returns
    -------
    dict
        ``output``, ``report``, ``figures``, ``seconds`` and the errors
        (``interpolated_rel_error``, ``regularized_rel_error``, and correlations).

    Raises
    ------
    OutputExistsError
        ``out_dir/demo.h5`` exists and ``overwrite`` is false.
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    target = out_dir / "demo.h5"
    if target.exists() and not overwrite:
        raise OutputExistsError(f"{target}: the demo's output exists; pass --overwrite to run it again")
    out_dir.mkdir(parents=True, exist_ok=True)
    raw = {s: dict(t) for s, t in DEMO_CONFIG.items()}
    # the file for `cortexflow run`, which writes the report and figures itself
    (out_dir / "demo.toml").write_text(_toml({**raw, "run": {**raw["run"], "report": True, "figures": True}}),
                                       encoding="utf-8")
    raw["run"]["output"] = str(target.absolute())
    raw["run"]["overwrite"] = bool(overwrite)
    result = run_pipeline(validate_config(raw, source="demo"), quiet=quiet, source="demo")
    res = read(result.output)
    truth = res.maps["truth"].data
    interp_rel, interp_corr = errors_against_truth(res.maps["interpolated"].data, truth)
    reg_rel, reg_corr = errors_against_truth(res.maps["regularized"].data, truth)
    summary = {
        "surface": f"fsaverage5 pial, left hemisphere ({len(res.vertices)} vertices)",
        "sensors": f"{len(res.sensors['names'])} channels (biosemi64 names on fsaverage_1005)",
        "frames": f"{truth.shape[0]} at {res.sensors['sampling_rate']:g} Hz",
        "level-set band": f"{len(res.levelset['band_indices'])} points at {res.levelset['spacing'][0]:g} mm",
        "relative L2 error, interpolated vs truth": interp_rel,
        "relative L2 error, regularized vs truth": reg_rel,
        "mean correlation, interpolated vs truth": interp_corr,
        "mean correlation, regularized vs truth": reg_corr,
    }
    # the 2 mm grid is coarse on purpose (the demo runs in seconds): what the fold check says of it is
    # explained in the summary, not raised at the user; any other warning is reported as one
    coarse = [w for w in result.warnings if "opposite bank" in w]
    if coarse:
        summary["grid, coarse on purpose"] = (f"{res.levelset['spacing'][0]:g} mm so that the demo runs in seconds; "
                                              f"at that spacing {'; '.join(coarse)} (expected: the default spacing "
                                              "for this surface, 0.75 mm, resolves more, at a higher cost)")
    made = render(result.output, summary=summary, warnings=None, title="cortexflow demo")
    seconds = time.perf_counter() - start
    summary["wall time (s)"] = seconds
    if not quiet:
        print("cortexflow demo: synthetic EEG (3 dipoles) -> fsaverage5 cortex -> Beltrami regularization")
        for k, v in summary.items():
            print(f"  {k}: {v if isinstance(v, str) else f'{v:.4g}'}")
        for w in result.warnings:
            if w not in coarse:
                print(f"  warning: {w}")
        print(f"  wrote {result.output}")
        print(f"  report {made['report']}")
        for f in made["figures"]:
            print(f"  figure {f}")
    return {"output": result.output, "report": made["report"], "figures": made["figures"], "seconds": seconds,
            "interpolated_rel_error": interp_rel, "regularized_rel_error": reg_rel,
            "interpolated_correlation": interp_corr, "regularized_correlation": reg_corr}
