"""Per-frame Beltrami of scalar frames: one frame per kernel pass against B frames per pass.

Every frame keeps its own metric (``Beltrami(beta, group=1)`` on B channels), so the batched
run gives the frames' results exactly; what batching saves is reading the geometry
(neighbours, stencil starts and weights, normals, links) once for all B frames, and the
per-pass overheads.

    python benchmarks/bench_frames.py                          # fsaverage5 left pial, 0.75 mm, 8 frames
    python benchmarks/bench_frames.py --frames 4 8 16          # several batch sizes
    python benchmarks/bench_frames.py --sphere 0.05            # unit-sphere band instead (exploration)

Frames are smooth random fields on the vertices (sums of cosines with random wave vectors),
moved to the band by the mesh transfer. Seconds are the flows' stepping time (set-up and JIT
compilation excluded), best of ``--repeats``; prints a table, then one JSON object per line.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _fsaverage5_band(spacing):
    from nilearn.datasets import load_fsaverage

    from cortexflow.mesh import mesh_level_set
    from cortexflow.mesh.transfer import vertex_to_band

    mesh = load_fsaverage()["pial"].parts["left"]
    v = np.asarray(mesh.coordinates, dtype=float)
    f = np.asarray(mesh.faces, dtype=np.int64)
    ls = mesh_level_set(v, f, spacing, name="fsaverage5 lh.pial")
    return ls.manifold, v, lambda values: vertex_to_band(ls, values), f"fsaverage5 lh.pial, h = {spacing} mm"


def _sphere_band(h):
    import cortexflow as cf

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), h, [-1] * 3, [1] * 3)
    return bm, None, None, f"unit sphere, h = {h}"


def _frames(bm, vertices, to_band, count, scale, seed=0):
    rng = np.random.default_rng(seed)
    points = bm.closest if vertices is None else vertices
    centre = points.mean(0)
    waves = rng.standard_normal((count, 4, 3)) / scale
    phases = rng.uniform(0, 2 * np.pi, (count, 4))
    values = np.stack([np.sum(np.cos((points - centre) @ waves[b].T + phases[b]), axis=1) for b in range(count)], 1)
    return bm.extend(values if to_band is None else to_band(values))


def run(bm, frames, beta, t, repeats):
    import numba

    import cortexflow as cf

    B = frames.shape[1]
    cf.regularize(bm, frames[:, :1], cf.Beltrami(beta), t, record_energy=False)  # compile, stable-step cache
    cf.regularize(bm, frames, cf.Beltrami(beta, group=1), t, record_energy=False)
    single_best, batched_best, single, batched = np.inf, np.inf, None, None
    for _ in range(repeats):
        runs = [cf.regularize(bm, frames[:, b], cf.Beltrami(beta), t, record_energy=False) for b in range(B)]
        seconds = sum(r.seconds for r in runs)
        if seconds < single_best:
            single_best, single = seconds, np.concatenate([r.u for r in runs], axis=1)
        res = cf.regularize(bm, frames, cf.Beltrami(beta, group=1), t, record_energy=False)
        if res.seconds < batched_best:
            batched_best, batched = res.seconds, res.u
    return {"band_nodes": len(bm), "frames": B, "beta": beta, "time": t, "steps": res.steps, "stages": res.stages,
            "seconds_per_frame_one_at_a_time": single_best / B, "seconds_per_frame_batched": batched_best / B,
            "speedup": single_best / batched_best, "max_abs_difference": float(np.max(np.abs(single - batched))),
            "threads": numba.get_num_threads(), "load_average": round(os.getloadavg()[0], 2)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacing", type=float, default=0.75, help="fsaverage5 grid spacing in mm (default 0.75)")
    parser.add_argument("--sphere", type=float, default=None, metavar="H", help="use the unit sphere band at spacing H")
    parser.add_argument("--frames", type=int, nargs="+", default=[8], help="frames per pass (default 8)")
    parser.add_argument("--beta", type=float, default=1.0, help="Beltrami beta (default 1)")
    parser.add_argument("--time", type=float, default=None,
                        help="flow time (default 1 mm^2 on fsaverage5, 0.01 on the sphere)")
    parser.add_argument("--repeats", type=int, default=2, help="best of this many runs (default 2)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.sphere is not None:
        bm, vertices, to_band, label = _sphere_band(args.sphere)
        scale, t = 0.5, 0.01 if args.time is None else args.time
    else:
        bm, vertices, to_band, label = _fsaverage5_band(args.spacing)
        scale, t = 15.0, 1.0 if args.time is None else args.time
    print(f"{label}: {len(bm)} band nodes ({time.perf_counter() - start:.1f} s to build)", flush=True)
    rows = []
    for count in args.frames:
        row = {"case": label, **run(bm, _frames(bm, vertices, to_band, count, scale), args.beta, t, args.repeats)}
        rows.append(row)
        print(f"B = {count:3d}: {row['seconds_per_frame_one_at_a_time']:8.3f} s/frame one at a time, "
              f"{row['seconds_per_frame_batched']:8.3f} s/frame batched, speedup {row['speedup']:5.2f}x "
              f"({row['steps']} steps x {row['stages']} stages; max |difference| {row['max_abs_difference']:.1e}; "
              f"{row['threads']} threads, load {row['load_average']})", flush=True)
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
