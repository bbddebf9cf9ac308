"""The demo: synthetic EEG from known sources, carried onto a whole cortex and regularized.

``cortexflow demo`` (or :func:`run_demo`) runs, offline:

1. nilearn's fsaverage5 pial surfaces, both hemispheres, each on its own band (mm);
2. MNE's ``fsaverage_1005`` montage restricted to the 64 channels of ``biosemi64``
   (same frame as fsaverage5, metres);
3. one second of synthetic EEG at 250 Hz from three current dipoles on the cortex (MNE's
   four-shell sphere head, 0.25 µV sensor noise; :func:`cortexflow.synthetic.simulate_eeg`),
   whose exact potential at every cortex vertex (radially projected onto the head sphere) is
   the ground truth;
4. spherical-spline interpolation onto the cortex vertices;
5. the joint Beltrami flow of all frames at once, in the signals' sensor subspace (one metric
   for the whole second: edges that stay where they are over time), and, for comparison, the
   frame-by-frame Beltrami flow of a few of the same frames;
6. ``demo.h5``, PNG figures, the HTML report ``demo.html`` and a printed summary: the rank kept,
   frames per second, and the errors against the ground truth before and after, joint and
   frame by frame.

The joint run is a pipeline file, written beside the outputs as ``demo.toml``:
``cortexflow run cortexflow-demo/demo.toml`` reproduces it.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..io import OutputExistsError, read
from ..pipeline import Regularizer, run_pipeline, validate_config
from ..pipeline.steps import render

__all__ = ["DEMO_CONFIG", "run_demo", "errors_against_truth", "FRAME_BY_FRAME"]

DEMO_CONFIG = {
    "run": {"output": "demo.h5", "report": False, "figures": False},
    "mesh": {"path": "fsaverage5:pial"},
    # 90.9% of the vertices resolved (the opposite bank of a fold at least 4 spacings away)
    "levelset": {"spacing": 0.9},
    "sensors": {"montage": "fsaverage_1005", "channels": "biosemi64"},
    "synthetic": {"dipoles": 3, "frames": 250, "sfreq": 250.0, "noise": 0.25, "model": "mne-sphere", "seed": 1},
    "interpolate": {"method": "spline"},
    # EEG is in volts and the cortex in mm, so beta is in mm/V: 1e6 makes gradients of 1 uV/mm count
    "regularize": {"flow": "beltrami", "beta": 1e6, "time": 25.0, "coupling": "joint", "rank_tolerance": 0.2},
}

#: frames also regularized one by one (the strongest frames of the ground truth)
FRAME_BY_FRAME = 1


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
        ``output``, ``report``, ``figures``, ``seconds``, ``rank``, ``frames_per_second`` (None when
        the joint flow came from the cache of an earlier run, ``--overwrite`` into the same directory) and the
        errors (``interpolated_rel_error``, ``regularized_rel_error``, their correlations, and
        on the frames also regularized one by one, ``frame_rel_error`` against
        ``joint_rel_error_same_frames``).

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
    joint = res.maps["regularized"].data
    interp = res.maps["interpolated"].data
    interp_rel, interp_corr = errors_against_truth(interp, truth)
    reg_rel, reg_corr = errors_against_truth(joint, truth)
    # the same flow frame by frame, each frame its own metric, on the frames of strongest signal
    picked = np.sort(np.argsort(-np.linalg.norm(truth[:, :, 0], axis=1))[:FRAME_BY_FRAME])
    reg = raw["regularize"]
    step = Regularizer(result.levelset, reg["flow"], time=reg["time"], beta=reg["beta"])
    t_frame = time.perf_counter()
    per_frame = np.stack([step(interp[i])[0] for i in picked])
    seconds_per_frame = (time.perf_counter() - t_frame) / len(picked)
    frame_rel, _ = errors_against_truth(per_frame, truth[picked])
    joint_rel, _ = errors_against_truth(joint[picked], truth[picked])
    joint_seconds = result.seconds.get("flow", 0.0)
    n = truth.shape[0]
    summary = {
        "surface": f"fsaverage5 pial, both hemispheres ({len(res.vertices)} vertices, each hemisphere on its "
                   f"own band)",
        "sensors": f"{len(res.sensors['names'])} channels (biosemi64 names on fsaverage_1005)",
        "frames": f"{n} at {res.sensors['sampling_rate']:g} Hz ({n / res.sensors['sampling_rate']:g} s)",
        "level-set bands": f"{sum(len(g['band_indices']) for g in res.levelsets.values())} points at "
                           f"{next(iter(res.levelsets.values()))['spacing'][0]:g} mm",
        "joint flow": f"rank {result.rank} (the signals' subspace), " + (
            "from the cache of an earlier run (nothing timed: remove the output directory to time it)"
            if "recording" in result.cached else
            f"{joint_seconds:.1f} s for all {n} frames: {n / max(joint_seconds, 1e-9):.1f} frames per second"),
        "frame-by-frame flow": f"{seconds_per_frame:.1f} s per frame ({FRAME_BY_FRAME} frames: {picked.tolist()})",
        "relative L2 error, interpolated vs truth": interp_rel,
        "relative L2 error, joint Beltrami vs truth": reg_rel,
        "mean correlation, interpolated vs truth": interp_corr,
        "mean correlation, joint Beltrami vs truth": reg_corr,
        f"relative L2 error on frames {picked.tolist()}, joint vs truth": joint_rel,
        f"relative L2 error on frames {picked.tolist()}, frame by frame vs truth": frame_rel,
    }
    # the grid is coarser than the surface's default on purpose (the demo runs in a minute or two): what the
    # fold check says of it is explained in the summary, not raised at the user; other warnings are reported
    coarse = [w for w in result.warnings if "opposite bank" in w]
    if coarse:
        spacing = next(iter(res.levelsets.values()))["spacing"][0]
        summary["grid, coarser than the default on purpose"] = (
            f"{spacing:g} mm so that the demo runs in a minute or two; at that spacing {'; '.join(coarse)} "
            "(expected: the default spacing for this surface, 0.75 mm, resolves more, at a higher cost)")
    made = render(result.output, summary=summary, warnings=None, title="cortexflow demo")
    seconds = time.perf_counter() - start
    summary["wall time (s)"] = seconds
    if not quiet:
        print("cortexflow demo: synthetic EEG (3 dipoles) -> fsaverage5 cortex (both hemispheres) -> "
              "joint Beltrami regularization")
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
            "rank": result.rank,
            "frames_per_second": None if "recording" in result.cached else n / max(joint_seconds, 1e-9),
            "interpolated_rel_error": interp_rel, "regularized_rel_error": reg_rel,
            "interpolated_correlation": interp_corr, "regularized_correlation": reg_corr,
            "frame_rel_error": frame_rel, "joint_rel_error_same_frames": joint_rel,
            "seconds_per_frame_frame_by_frame": seconds_per_frame}
