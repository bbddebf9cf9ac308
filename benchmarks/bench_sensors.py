"""Speed of sensor-to-surface interpolation: 64 channels x 10,000 frames onto fsaverage5.

For each method: time to build the (V x C) operator and to apply it to every frame with
:func:`cortexflow.sensors.apply_operator` (float64, output preallocated once and reused).
The baseline, measured in the same run, is the naive use of spherical splines: solve the
spline system for each frame, then evaluate the spline at every vertex (kernel matrix
precomputed, so the baseline is not handicapped by recomputing Legendre series).

    python benchmarks/bench_sensors.py [--frames 10000] [--methods spline nearest ...]

Prints a table and one JSON line per method.  Target: spline build + apply < 10 s on
2 cores.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from cortexflow.sensors import METHODS, apply_operator, fit_sphere, interpolation_operator, spline_g
from data_synth.eeg import fsaverage5_cortex, fsaverage_montage


def naive_per_frame(montage, vertices_m, data, out):
    """Per-frame solve of the spline system (regularization 1e-5, m=4, 50 terms)."""
    center = fit_sphere(montage.positions)[0]
    e_s = montage.positions - center
    e_s /= np.linalg.norm(e_s, axis=1, keepdims=True)
    e_v = vertices_m - center
    e_v /= np.linalg.norm(e_v, axis=1, keepdims=True)
    n = len(e_s)
    G = spline_g(e_s @ e_s.T)
    G.flat[:: n + 1] += 1e-5
    A = np.block([[G, np.ones((n, 1))], [np.ones((1, n)), np.zeros((1, 1))]])
    K = np.c_[spline_g(e_v @ e_s.T), np.ones(len(e_v))]
    rhs = np.zeros(n + 1)
    for t in range(data.shape[1]):
        rhs[:n] = data[:, t]
        out[:, t] = K @ np.linalg.solve(A, rhs)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--no-baseline", action="store_true")
    args = parser.parse_args(argv)

    montage = fsaverage_montage()
    V, F = fsaverage5_cortex("pial")
    rng = np.random.default_rng(0)
    data = 1e-5 * rng.standard_normal((len(montage), args.frames))
    out = np.empty((len(V), args.frames))
    out.fill(0.0)  # touch the pages once so that no method pays for first-touch faults
    print(f"{len(montage)} channels x {args.frames} frames onto {len(V)} vertices (fsaverage5 pial); "
          f"{os.cpu_count()} CPUs; output {out.nbytes / 1e9:.2f} GB float64")

    results = []
    reference = None
    if not args.no_baseline:
        t0 = time.perf_counter()
        naive_per_frame(montage, V * 1e-3, data, out)
        baseline = time.perf_counter() - t0
        reference = out[:, :50].copy()
        results.append({"method": "baseline: per-frame spline solve", "build_s": 0.0, "apply_s": baseline,
                        "total_s": baseline})
    for method in args.methods:
        t0 = time.perf_counter()
        op = interpolation_operator(montage, V, F, method)
        t1 = time.perf_counter()
        apply_operator(op, data, out=out)
        t2 = time.perf_counter()
        row = {"method": method, "build_s": t1 - t0, "apply_s": t2 - t1, "total_s": t2 - t0}
        if method == "spline" and reference is not None:
            row["max_abs_diff_vs_baseline_V"] = float(np.abs(out[:, :50] - reference).max())
        results.append(row)

    base = results[0]["total_s"] if reference is not None else None
    print(f"{'method':<34}{'build s':>9}{'apply s':>9}{'total s':>9}{'vs baseline':>13}")
    for row in results:
        ratio = base / row["total_s"] if base else float("nan")
        row.update(n_channels=len(montage), n_frames=args.frames, n_vertices=len(V),
                   speedup_vs_baseline=round(ratio, 2) if base else None)
        print(f"{row['method']:<34}{row['build_s']:>9.3f}{row['apply_s']:>9.3f}{row['total_s']:>9.3f}"
              f"{ratio:>12.1f}x")
    for row in results:
        print(json.dumps({"bench": "sensors", **{k: (float(f"{v:.4g}") if isinstance(v, float) else v)
                                                  for k, v in row.items()}}))


if __name__ == "__main__":
    main()
