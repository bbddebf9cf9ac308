"""Level sets of fsaverage5's left pial surface (nilearn, offline): band size, memory, time,
and the heat flow against libigl's cotangent-Laplacian reference.

    python benchmarks/bench_levelset.py                       # level set at h = 0.5 mm
    python benchmarks/bench_levelset.py --spacing 1.0 0.5     # several spacings
    python benchmarks/bench_levelset.py --accuracy            # + heat flow at t = 4 mm^2 vs reference
    python benchmarks/bench_levelset.py --accuracy --tag-by face --projection polyhedral   # variants
    python benchmarks/bench_levelset.py --accuracy --tag-min-dot 0.5   # a stricter sheet separation

Every case runs in a fresh process so that its peak memory is its own. Prints a
table, then one JSON object per case.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import time

import numpy as np

from cortexflow.core import TAG_MIN_DOT


def _fsaverage5_pial():
    from nilearn.datasets import load_fsaverage

    mesh = load_fsaverage()["pial"].parts["left"]
    return np.asarray(mesh.coordinates, dtype=float), np.asarray(mesh.faces, dtype=np.int64)


def _smooth_field(v):
    c = v.mean(0)
    return (np.cos(2 * np.pi * (v[:, 0] - c[0]) / 50) * np.sin(2 * np.pi * (v[:, 1] - c[1]) / 60)
            + 0.5 * np.cos(2 * np.pi * (v[:, 2] - c[2]) / 45))


def _case(spacing, accuracy, projection, tag_by, tag_min_dot):
    from cortexflow.mesh import mesh_level_set

    import igl

    v, f = _fsaverage5_pial()
    fn = igl.per_face_normals(v, f, np.array([0.0, 0.0, 1.0]))
    tt = np.asarray(igl.triangle_triangle_adjacency(f)[0])
    creases = float(np.mean(np.einsum("ij,ikj->ik", fn, fn[tt]) < 0.5))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    start = time.perf_counter()
    ls = mesh_level_set(v, f, spacing, projection=projection, tag_by=tag_by, tag_min_dot=tag_min_dot,
                        name="fsaverage5 lh.pial")
    seconds = time.perf_counter() - start
    bm = ls.manifold
    arrays = [bm.band.flat, bm.band.index, bm.band.neighbors, bm.closest, bm.normals, bm.tags, ls.distance,
              ls.closest_face, ls.barycentric]
    row = {"case": "fsaverage5 lh.pial", "spacing_mm": spacing, "projection": projection, "tag_by": tag_by,
           "tag_min_dot": tag_min_dot,
           "band_nodes": len(bm),
           "half_width_h": ls.half_width, "seconds_level_set": round(seconds, 2),
           "band_arrays_MB": round(sum(a.nbytes for a in arrays) / 2**20, 1),
           "peak_rss_MB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           "peak_rss_increase_MB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0, 1),
           "n_polyhedral": ls.n_polyhedral, "fraction_face_pairs_over_60deg": round(creases, 4), **{k: round(x, 4) for k, x in ls.folds.summary().items()}}
    if accuracy:
        row.update(_accuracy(ls, v, f))
    return row


def _accuracy(ls, v, f, t=4.0):
    from cortexflow import Heat, regularize
    from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band
    from data_synth.surfaces import mesh_heat_reference, sulcal_probe

    u0 = _smooth_field(v)
    start = time.perf_counter()
    out = band_to_vertices(ls, regularize(ls.manifold, vertex_to_band(ls, u0), Heat(), t).u)[:, 0]
    seconds = time.perf_counter() - start
    row = {"time_mm2": t, "seconds_flow": round(seconds, 2)}
    refs = {refine: mesh_heat_reference(v, f, u0, t, refine=refine) for refine in (0, 1, 2)}
    for refine, ref in refs.items():
        row[f"rel_L2_change_vs_cotan_refine{refine}"] = round(
            float(np.linalg.norm(out - ref) / np.linalg.norm(ref - u0)), 4)
    # how far the mesh reference itself is from convergence on the same polyhedron
    for a, b in ((0, 2), (1, 2)):
        row[f"cotan_refine{a}_vs_refine{b}"] = round(
            float(np.linalg.norm(refs[a] - refs[b]) / np.linalg.norm(refs[b] - u0)), 4)
    # leak: bumps on one bank of narrow sulci, values on the opposite banks
    bumps, opposite, seeds = sulcal_probe(v, f, ls.folds.gap_outside)
    out = band_to_vertices(ls, regularize(ls.manifold, vertex_to_band(ls, bumps), Heat(), t).u)[:, 0]
    ref = mesh_heat_reference(v, f, bumps, t, refine=2)
    row.update({"leak_seeds": len(seeds), "leak_opposite_vertices": int(opposite.sum()),
                "leak_max_band": round(float(out[opposite].max()), 4),
                "leak_max_reference": round(float(ref[opposite].max()), 4),
                "leak_excess_over_reference": round(float(np.max(out[opposite] - ref[opposite])), 4)})
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacing", type=float, nargs="+", default=[0.5])
    parser.add_argument("--projection", default="smooth", choices=["smooth", "polyhedral"])
    parser.add_argument("--tag-by", default="normal", choices=["normal", "face"])
    parser.add_argument("--tag-min-dot", type=float, default=TAG_MIN_DOT,
                        help=f"threshold on the tags' dot product (default {TAG_MIN_DOT})")
    parser.add_argument("--accuracy", action="store_true")
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    rows = []
    for h in args.spacing:
        with ctx.Pool(1) as pool:
            rows.append(pool.apply(_case, (h, args.accuracy, args.projection, args.tag_by, args.tag_min_dot)))
    cols = ["spacing_mm", "band_nodes", "seconds_level_set", "band_arrays_MB", "peak_rss_MB",
            "fraction_vertices_bands_touch", "fraction_vertices_unresolved", "fraction_band_nodes_at_contact"]
    if args.accuracy:
        cols += ["seconds_flow", "rel_L2_change_vs_cotan_refine0", "rel_L2_change_vs_cotan_refine2",
                 "cotan_refine0_vs_refine2", "leak_excess_over_reference"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols))
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
