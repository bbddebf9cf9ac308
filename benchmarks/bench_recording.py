"""Whole EEG recordings on the whole cortex: seconds per stage, frames per second, peak memory.

A 64-channel recording (biosemi64 names on MNE's fsaverage_1005 montage, synthetic EEG from
three dipoles in MNE's four-shell sphere head, 0.25 uV noise) of ``--frames`` frames, both
fsaverage5 hemispheres (each on its own band) at ``--spacing`` (default: the surface's own,
0.75 mm), through the whole pipeline (simulate, interpolate, level sets, flow, write):

- ``heat``: the heat flow (t = 100 mm^2) as an operator on the 64 sensor columns (with
  ``--rank-tolerance``: on the signals' subspace, r columns);
- ``joint``: the joint Beltrami flow (beta 1e6, t = 100 mm^2) in the signals' subspace;
- ``frame``: the same Beltrami flow frame by frame on ``--frame-count`` frames, for the ratio
  of seconds per frame.

Each case runs in a fresh process (its own peak memory: ru_maxrss); the table and one JSON
line per case go to stdout. Machines here are shared: the load average and the thread count
are printed with every timing; compare the ratios of one run.

    python benchmarks/bench_recording.py                       # all cases, 15,000 frames
    python benchmarks/bench_recording.py --cases heat --frames 2000 --spacing 1.0
    python benchmarks/bench_recording.py --cases heat --heat-scheme chebyshev   # exp(t A), one step
    python benchmarks/bench_recording.py --cases joint --rank-tolerance 0.2     # above the noise floor
    python benchmarks/bench_recording.py --cases heat --rank-tolerance 0.2      # heat on the same subspace
    python benchmarks/bench_recording.py --cases heat --rank-tolerance 0.2 --max-stages 20 --dtype float32
    python benchmarks/bench_recording.py --cases heat --max-stages 20 --dtype float32 --max-memory 8GB  # 64 columns
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = ("heat", "joint", "frame")


def _config(case, out, frames, spacing, frame_count, heat_scheme=None, rank_tolerance=0.0, dtype="float64",
            max_stages=None, max_memory=None):
    cfg = {"run": {"output": str(out), "report": False, "figures": False, "cache": False, "dtype": dtype,
                   **({"max_memory": max_memory} if max_memory else {})},
           "mesh": {"path": "fsaverage5:pial"},
           "sensors": {"montage": "fsaverage_1005", "channels": "biosemi64"},
           "synthetic": {"dipoles": 3, "frames": frames if case != "frame" else frame_count, "sfreq": 250.0,
                         "noise": 0.25, "model": "mne-sphere", "seed": 1},
           "regularize": {"flow": "heat", "time": 100.0} if case == "heat" else
           {"flow": "beltrami", "beta": 1e6, "time": 100.0, "coupling": "joint" if case == "joint" else "frame"}}
    if spacing:
        cfg["levelset"] = {"spacing": spacing}
    if case == "heat" and heat_scheme:
        cfg["regularize"]["scheme"] = heat_scheme
    if case in ("heat", "joint") and rank_tolerance:
        cfg["regularize"]["rank_tolerance"] = rank_tolerance
    if case == "heat" and max_stages:
        cfg["regularize"]["max_stages"] = max_stages
    return cfg


def run_case(case, frames, spacing, frame_count, heat_scheme=None, rank_tolerance=0.0, dtype="float64",
             max_stages=None, max_memory=None) -> dict:
    """One case in this process: the pipeline's stage times, rank, band size, peak memory."""
    import numba

    from cortexflow.pipeline import run_pipeline, validate_config

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{case}.h5"
        start = time.perf_counter()
        cfg = _config(case, out, frames, spacing, frame_count, heat_scheme, rank_tolerance, dtype, max_stages,
                      max_memory)
        res = run_pipeline(validate_config(cfg, source=case))
        seconds = time.perf_counter() - start
        size = out.stat().st_size
        import h5py

        with h5py.File(out) as f:
            band = sum(int(g["band_indices"].shape[0]) for g in f["levelsets"].values())
            spacing_used = float(next(iter(f["levelsets"].values()))["spacing"][0])
    n = res.frames
    flow_seconds = res.seconds.get("flow", 0.0) + (res.seconds.get("write", 0.0) if case == "frame" else 0.0)
    return {"case": case, "frames": n, "seconds": round(seconds, 2),
            "stages": {k: round(v, 2) for k, v in res.seconds.items()}, "rank": res.rank,
            "seconds_per_frame": round(flow_seconds / n, 5), "frames_per_second": round(n / seconds, 1),
            "band_nodes": band, "spacing_mm": spacing_used, "file_mb": round(size / 1e6, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0),
            "threads": numba.get_num_threads(), "load": round(os.getloadavg()[0], 2)}


def _table(rows):
    lines = [f"{'case':6} {'frames':>7} {'rank':>5} {'total s':>8} {'flow s':>8} {'s/frame':>9} {'frames/s':>9} "
             f"{'band':>9} {'peak MB':>8} {'load':>5}  stages"]
    for r in rows:
        flow = r["stages"].get("flow", r["stages"].get("write", 0.0))
        lines.append(f"{r['case']:6} {r['frames']:7d} {str(r['rank'] or '-'):>5} {r['seconds']:8.1f} {flow:8.1f} "
                     f"{r['seconds_per_frame']:9.4f} {r['frames_per_second']:9.1f} {r['band_nodes']:9d} "
                     f"{r['peak_rss_mb']:8.0f} {r['load']:5.2f}  "
                     + ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items()))
    per = {r["case"]: r["seconds_per_frame"] for r in rows}
    if "joint" in per and "frame" in per and per["joint"] > 0:
        lines.append(f"seconds per frame, frame by frame / joint: {per['frame'] / per['joint']:.0f}x")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--frames", type=int, default=15000, help="frames of the recording (default 15,000)")
    parser.add_argument("--spacing", type=float, default=None, help="grid spacing, mm (default: the surface's)")
    parser.add_argument("--frame-count", type=int, default=3, help="frames of the frame-by-frame case")
    parser.add_argument("--heat-scheme", choices=["rkl2", "chebyshev"], default=None,
                        help="integrator of the heat case (default: the flow's, rkl2)")
    parser.add_argument("--rank-tolerance", type=float, default=0.0,
                        help="the heat and joint cases' rank tolerance (default 0: every singular value above "
                             "rounding; heat then runs as the 64-column operator)")
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64", help="storage of the maps")
    parser.add_argument("--max-stages", type=int, default=None,
                        help="the heat case's most RKL2 stages per step (default 12: regularize.max_stages)")
    parser.add_argument("--max-memory", default=None,
                        help="run.max_memory, e.g. 8GB (the 64-column heat operator then runs its columns in "
                             "groups that fit)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # a single case in this process (the workers)
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(run_case(args.one, args.frames, args.spacing, args.frame_count, args.heat_scheme,
                                  args.rank_tolerance, args.dtype, args.max_stages, args.max_memory)))
        return 0
    rows = []
    for case in args.cases:
        cmd = [sys.executable, __file__, "--one", case, "--frames", str(args.frames), "--frame-count",
               str(args.frame_count), "--rank-tolerance", str(args.rank_tolerance), "--dtype", args.dtype] \
            + (["--spacing", str(args.spacing)] if args.spacing else []) \
            + (["--heat-scheme", args.heat_scheme] if args.heat_scheme else []) \
            + (["--max-stages", str(args.max_stages)] if args.max_stages else []) \
            + (["--max-memory", args.max_memory] if args.max_memory else [])
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            sys.stderr.write(done.stderr)
            return done.returncode
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    print(_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
