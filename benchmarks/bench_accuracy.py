"""Accuracy on fsaverage5 (nilearn, offline) against the converged intrinsic reference of the polyhedron.

    python benchmarks/bench_accuracy.py                                   # heat, 4 surfaces, h = 0.75 mm
    python benchmarks/bench_accuracy.py --surfaces pial_left --spacing 1.0 0.75 0.5
    python benchmarks/bench_accuracy.py --flows beltrami tv --surfaces pial_left
    python benchmarks/bench_accuracy.py --normal-subdivisions 0           # the projection's earlier normal field
    python benchmarks/bench_accuracy.py --projection polyhedral           # libigl's closest points, no tilt
    python benchmarks/bench_accuracy.py --surfaces pial_right --allow-self-intersections   # 4 faces intersect
    python benchmarks/bench_accuracy.py --reference-surface butterfly     # the smooth surface through the vertices
    python benchmarks/bench_accuracy.py --reference-surface butterfly --input-refine 1   # its finer facets as input

Fields (range about 3): ``space``, products of cosines of wavelength 45-60 mm in the
coordinates of space (nearly equal on the two banks of a sulcus); ``sphere`` and
``sphere-long``, the same products in the coordinates of fsaverage5's spherical
registration (radius 100 mm; wavelengths 45-60 mm and 90-120 mm there), which differ
across the banks. Reference: the same flow by linear finite elements on the polyhedron
subdivided ``--refine`` times (``data_synth.mesh_flows``), from the same piecewise-linear
initial function; the coarser subdivisions are reported against it (refine 0 is what a
cotangent Laplacian on the input mesh gives, and refine - 1 vs refine shows how converged
the reference is). ``--reference-surface butterfly`` solves instead on the smooth butterfly
surface through the same vertices (same connectivity and parameters), to tell the error of the
facets' sharp edges from the flow's; ``--input-refine k`` builds the band from that surface's
k-th butterfly refinement (4^k times the faces, milder angles between them), with the same
piecewise-linear fields, compared at the input's vertices.

Every case runs the user's path, ``mesh.regularize_vertices`` (the band result sampled at the
vertices). Error: relative L2 norm over the vertices of u - u_ref, divided by that of the
reference's change u_ref - u0. Per case also, relative to the same change: the error of the
other way back (``error_change_route``: the input plus the band's change sampled, under which a
zero-time flow is the identity); the sampling (the reference put on the band at its closest
points and sampled back at the vertices: the transfer's error alone) and the same for the
reference's change (``transfer_change``); the band error (E u at the closest points of the
nodes within one spacing of the surface against the reference there, over the reference's
change there), which is the flow's error before any transfer back; the round trip (mesh ->
band -> mesh of u0 itself, no flow); the error's distribution over the distance to the opposite
bank (``by_gap``: per bin of the nearer of the two normal rays' gaps, the fraction of the
vertices and their share of the squared error) and over the tilt of the smooth projection's
normals from the facets (``by_tilt``: per bin of the largest angle between a vertex's normal and
its faces' normals); and, for heat, the leak across sulci
(``data_synth.surfaces.sulcal_probe``: the largest value on the opposite banks above the
reference's). Every reference and every band case runs in a fresh process (peak memory is its
own); a table, then one JSON line per case.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import pickle
import resource
import time

import numpy as np

SURFACES = ("pial_left", "white_left", "pial_right", "white_right")
FIELDS = ("space", "sphere", "sphere-long")
FLOW_TIME = {"heat": 4.0, "beltrami": 4.0, "tv": 4.0}
BELTRAMI_BETA = 5.0   # mm per data unit: beta |grad u| about 1 for these fields
TV_EPSILON = 0.05     # data units per mm, below most of the fields' gradients


def _surface(name):
    from nilearn.datasets import load_fsaverage

    kind, hemi = name.split("_")
    fs = load_fsaverage()
    mesh = fs["white_matter" if kind == "white" else kind].parts[hemi]
    sphere = fs["sphere"].parts[hemi]
    return (np.asarray(mesh.coordinates, dtype=float), np.asarray(mesh.faces, dtype=np.int64),
            np.asarray(sphere.coordinates, dtype=float))


def _cosines(x, scale):
    c = x.mean(0)
    return (np.cos(2 * np.pi * (x[:, 0] - c[0]) / (50 * scale)) * np.sin(2 * np.pi * (x[:, 1] - c[1]) / (60 * scale))
            + 0.5 * np.cos(2 * np.pi * (x[:, 2] - c[2]) / (45 * scale)))


def _fields(v, sphere):
    return np.stack([_cosines(v, 1.0), _cosines(sphere, 1.0), _cosines(sphere, 2.0)], axis=1)


def _flow_parameters(flow):
    return {"beta": BELTRAMI_BETA} if flow == "beltrami" else ({"epsilon": TV_EPSILON} if flow == "tv" else {})


def _reference(surface, flow, refine, steps, reference_surface="polyhedron"):
    """Reference solutions: vertex values at every refine level up to ``refine``, the full solution at ``refine``."""
    from data_synth.mesh_flows import mesh_flow_reference
    from data_synth.surfaces import sulcal_probe
    from cortexflow.mesh import fold_report

    v, f, sphere = _surface(surface)
    u0 = _fields(v, sphere)
    if flow == "heat":
        # the leak probe's bumps ride along as a fourth channel (the gaps do not depend on the spacing)
        bumps, _, _ = sulcal_probe(v, f, fold_report(v, f, 1.0, 1.0).gap_outside)
        u0 = np.column_stack([u0, bumps])
    start = time.perf_counter()
    levels, seconds = {}, {}
    for r in range(refine + 1):
        t0 = time.perf_counter()
        sol = mesh_flow_reference(v, f, u0, flow, FLOW_TIME[flow], refine=r, steps=steps, surface=reference_surface,
                                  **_flow_parameters(flow))
        seconds[r] = round(time.perf_counter() - t0, 1)
        levels[r] = sol.at_vertices(len(v))
    return {"levels": levels, "solution": sol, "seconds": seconds, "total_seconds": time.perf_counter() - start,
            "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _cached_reference(cache, ctx, surface, flow, refine, steps, reference_surface="polyhedron"):
    """:func:`_reference` in a fresh process, or from ``cache`` if it was computed before with the same inputs."""
    path = None
    if cache:
        os.makedirs(cache, exist_ok=True)
        params = "_".join(f"{k}{v}" for k, v in _flow_parameters(flow).items())
        on = "" if reference_surface == "polyhedron" else f"_{reference_surface}"
        path = os.path.join(cache, f"{surface}{on}_{flow}{params}_t{FLOW_TIME[flow]}_refine{refine}_steps{steps}.pkl")
        if os.path.exists(path):
            with open(path, "rb") as fh:
                return pickle.load(fh)
    with ctx.Pool(1) as pool:
        reference = pool.apply(_reference, (surface, flow, refine, steps, reference_surface))
    if path:
        with open(path + ".part", "wb") as fh:
            pickle.dump(reference, fh)
        os.replace(path + ".part", path)
    return reference


def _rel(out, ref, u0):
    return float(np.linalg.norm(out - ref) / np.linalg.norm(ref - u0))


GAP_BINS = (0.0, 2.0, 5.0, 10.0, np.inf)  # mm, distance to the opposite bank (the nearer of the two rays)


TILT_BINS = (0.0, 15.0, 25.0, 40.0, 180.0)  # degrees, the largest angle between a vertex normal and its faces'


def _binned(err, key, bins):
    """Per bin of ``key``: the fraction of the vertices and their share of the squared error."""
    total = float(err @ err)
    out = {}
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (key >= lo) & (key < hi)
        out[f"{lo:g}-{hi:g}"] = [round(float(sel.mean()), 3), round(float(err[sel] @ err[sel]) / total, 3)]
    return out


def _vertex_tilt(v, f):
    """Per vertex, the largest angle (degrees) between its normal and the normals of its faces: how far
    the smooth projection's interpolated normals lean from the facets there (half a dihedral angle, about)."""
    import igl

    from cortexflow.mesh.levelset import vertex_normals

    vn = vertex_normals(v, f)
    fn = np.asarray(igl.per_face_normals(v, f, np.array([0.0, 0.0, 1.0])))
    tilt = np.zeros(len(v))
    for corner in range(3):
        angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", vn[f[:, corner]], fn), -1.0, 1.0)))
        np.maximum.at(tilt, f[:, corner], angle)
    return tilt


def _case(surface, spacing, flow, reference, level_set_options, input_refine=0, max_stages=12):
    from cortexflow import Beltrami, Heat, TotalVariation
    from cortexflow.mesh import fold_report, mesh_level_set, regularize_vertices
    from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band
    from data_synth.mesh_flows import butterfly_subdivision, subdivided_values
    from data_synth.surfaces import sulcal_probe

    v, f, sphere = _surface(surface)
    u0 = _fields(v, sphere)
    n = len(v)
    # the mesh the band is built from: the input (no refinement: the identity), or its butterfly refinement
    # (the reference's surface, finer facets), carrying the same piecewise-linear functions; results are
    # compared at the input's vertices, which come first
    sub = butterfly_subdivision(v, f, input_refine)
    mesh_v, mesh_f = sub.vertices, sub.faces
    t0 = time.perf_counter()
    ls = mesh_level_set(mesh_v, mesh_f, spacing, name=f"fsaverage5 {surface}", **level_set_options)
    seconds_ls = time.perf_counter() - t0
    flow_obj = {"heat": Heat(), "beltrami": Beltrami(BELTRAMI_BETA), "tv": TotalVariation(TV_EPSILON)}[flow]
    sol, levels = reference["solution"], reference["levels"]
    top = max(levels)
    m = u0.shape[1]
    ref = levels[top][:, :m]
    t0 = time.perf_counter()
    # the user's path (mesh.regularize_vertices); nonlinear flows act on each field alone: one frame per field
    u_mesh = subdivided_values(sub, f, u0)
    frames = u_mesh[None] if flow == "heat" else u_mesh.T[:, :, None]
    out, runs = regularize_vertices(ls, frames, flow_obj, FLOW_TIME[flow], max_stages=max_stages)
    out = (out[0] if flow == "heat" else out[:, :, 0].T)[:n]
    seconds_flow = time.perf_counter() - t0
    ub = runs[0].u  # (N, m): the fields' columns in order either way
    b0 = vertex_to_band(ls, u_mesh)
    back = band_to_vertices(ls, b0)[:n]
    near = np.abs(ls.distance) <= ls.spacing
    cp_face, cp_bary = sub.to_parents(ls.closest_face, ls.barycentric)
    ref_band = sol.at(cp_face[near], cp_bary[near])[:, :m]
    eu = ls.manifold.extend(ub)[near]
    limited = runs[0].limited
    # the other way back: the input plus the band's change sampled (a zero-time flow is then the identity)
    out_change = u0 + band_to_vertices(ls, ub - b0, limited)[:n]
    # the reference put on the band at its closest points and sampled back, as the field and as its change
    ref_cp = sol.at(cp_face, cp_bary)[:, :m]
    sampled = band_to_vertices(ls, ref_cp, limited)[:n]
    transferred = u0 + band_to_vertices(ls, ref_cp - b0, limited)[:n]
    gap = np.minimum(ls.folds.gap_outside, ls.folds.gap_inside)[:n]
    tilt = _vertex_tilt(mesh_v, mesh_f)[:n]
    row = {"surface": surface, "spacing_mm": spacing, "flow": flow, "time_mm2": FLOW_TIME[flow],
           **_flow_parameters(flow), "band_nodes": len(ls.band), "normal_subdivisions": ls.normal_subdivisions,
           "projection": level_set_options.get("projection", "smooth"), "input_refine": input_refine,
           "max_stages": max_stages, "mesh_vertices": len(mesh_v),
           "n_polyhedral": ls.n_polyhedral, "reference_refine": top,
           "seconds_level_set": round(seconds_ls, 1), "seconds_flow": round(seconds_flow, 1),
           "steps": [r.steps for r in runs], "stages": [r.stages for r in runs], "limited": limited,
           "peak_rss_MB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           "threads": os.environ.get("NUMBA_NUM_THREADS", str(os.cpu_count())), "load_average": os.getloadavg()[0]}
    for j, name in enumerate(FIELDS):
        r, a = ref[:, j], u0[:, j]
        change = float(np.linalg.norm(r - a))
        row[name] = {
            "error": round(_rel(out[:, j], r, a), 4),
            "error_change_route": round(_rel(out_change[:, j], r, a), 4),
            "sampling": round(float(np.linalg.norm(sampled[:, j] - r)) / change, 4),
            "transfer_change": round(float(np.linalg.norm(transferred[:, j] - r)) / change, 4),
            "round_trip": round(float(np.linalg.norm(back[:, j] - a)) / change, 4),
            "band": round(float(np.linalg.norm(eu[:, j] - ref_band[:, j])
                                / np.linalg.norm(ref_band[:, j] - b0[near, j])), 4),
            "amplitude": round(float((out[:, j] - a) @ (r - a) / ((r - a) @ (r - a))), 4),
            "by_gap": _binned(out[:, j] - r, gap, GAP_BINS),
            "by_tilt": _binned(out[:, j] - r, tilt, TILT_BINS),
            **{f"mesh_refine{k}": round(_rel(levels[k][:, j], r, a), 4) for k in range(top)}}
    if flow == "heat":
        # the reference's probe: the input mesh's gaps, as in _reference
        bumps, opposite, seeds = sulcal_probe(v, f, fold_report(v, f, 1.0, 1.0).gap_outside)
        leak = regularize_vertices(ls, subdivided_values(sub, f, bumps[:, None])[None], Heat(),
                                   FLOW_TIME[flow])[0][0, :n, 0]
        leak_ref = levels[top][:, m]
        row.update({"leak_seeds": len(seeds), "leak_max_band": round(float(leak[opposite].max()), 4),
                    "leak_max_reference": round(float(leak_ref[opposite].max()), 4),
                    "leak_excess": round(float(np.max(leak[opposite] - leak_ref[opposite])), 4)})
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--surfaces", nargs="+", default=list(SURFACES), choices=SURFACES)
    parser.add_argument("--spacing", type=float, nargs="+", default=[0.75])
    parser.add_argument("--flows", nargs="+", default=["heat"], choices=sorted(FLOW_TIME))
    parser.add_argument("--refine", type=int, default=None,
                        help="subdivisions of the reference (default 3 for heat, 2 for beltrami and tv)")
    parser.add_argument("--steps", type=int, default=80, help="Crank-Nicolson steps of the reference")
    parser.add_argument("--normal-subdivisions", type=int, default=None,
                        help="passed to mesh_level_set (default: its own choice)")
    parser.add_argument("--projection", choices=["smooth", "polyhedral"], default="smooth",
                        help="passed to mesh_level_set")
    parser.add_argument("--allow-self-intersections", action="store_true",
                        help="build level sets of meshes with intersecting faces (fsaverage5's right pial has 4)")
    parser.add_argument("--reference-surface", choices=["polyhedron", "butterfly"], default="polyhedron",
                        help="the polyhedron itself (default) or the smooth butterfly surface through its vertices")
    parser.add_argument("--input-refine", type=int, default=0,
                        help="build the band from the mesh refined this many times by butterfly subdivision "
                             "(use with --reference-surface butterfly: the same surface with finer facets)")
    parser.add_argument("--max-stages", type=int, default=12,
                        help="cortexflow's RKL2 stages per step (fewer: shorter steps; semi-implicit steps too)")
    parser.add_argument("--cache", default=None,
                        help="directory where references are kept between runs (computed if missing)")
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    options = {"projection": args.projection, "allow_self_intersections": args.allow_self_intersections}
    if args.normal_subdivisions is not None:
        options["normal_subdivisions"] = args.normal_subdivisions
    rows = []
    for surface in args.surfaces:
        for flow in args.flows:
            refine = args.refine if args.refine is not None else (3 if flow == "heat" else 2)
            reference = _cached_reference(args.cache, ctx, surface, flow, refine, args.steps, args.reference_surface)
            print(f"# reference {surface} {flow}: refine 0..{refine} in {reference['seconds']} s, "
                  f"peak RSS {reference['peak_rss_MB']:.0f} MB", flush=True)
            for h in args.spacing:
                with ctx.Pool(1) as pool:
                    row = pool.apply(_case, (surface, h, flow, reference, options, args.input_refine,
                                             args.max_stages))
                row["seconds_reference"] = reference["seconds"]
                row["reference_surface"] = args.reference_surface
                rows.append(row)
                print(json.dumps(row), flush=True)
    cols = ["error", "error_change_route", "sampling", "transfer_change", "band", "round_trip", "amplitude",
            "mesh_refine0", "mesh_refine1"]
    print("surface | h (mm) | flow | field | " + " | ".join(cols) + " | reference refine-1 vs refine | "
          "leak excess | level set (s) | flow (s)")
    for r in rows:
        top = r["reference_refine"]
        for name in FIELDS:
            d = r[name]
            print(" | ".join([r["surface"], str(r["spacing_mm"]), r["flow"], name]
                             + [str(d.get(c, "")) for c in cols]
                             + [str(d.get(f"mesh_refine{top - 1}", "")), str(r.get("leak_excess", "")),
                                str(r["seconds_level_set"]), str(r["seconds_flow"])]))


if __name__ == "__main__":
    main()
