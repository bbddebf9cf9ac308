"""The stiff flows: semi-implicit TV and p-harmonic against Beltrami, the explicit scheme and a flat-grid TV solver.

    python benchmarks/bench_stiff.py --case cortex [--spacing 0.75] [--time 4] [--preconditioner jacobi multigrid]
        [--implicit-reference | --no-reference] [--flows beltrami tv-1e-2 tv-1e-3 p-1.5] [--repeats 1] [--profile]
        [--hemisphere left] [--steps N] [--preconditioner-extension multilinear cubic]
    python benchmarks/bench_stiff.py --case sphere
    python benchmarks/bench_stiff.py --case tolerance [--tolerances 1e-1 1e-2 1e-3 1e-4 1e-5] [--spacing 1.5]
    python benchmarks/bench_stiff.py --case linear [--spacing 0.75] [--time 100] [--channels 4] [--max-stages 20 30]
    python benchmarks/bench_stiff.py --case range [--spacing 1.5] [--time 4]

cortex
    FreeSurfer thickness on fsaverage5's left (--hemisphere right: right) pial surface (nilearn,
    offline), its medial wall included; the right one has 4 intersecting faces, with which its
    level set is built (``allow_self_intersections``). In one run: Beltrami (beta 1, default
    scheme), TV (epsilon 1e-2 and 1e-3) and p = 1.5 (epsilon 1e-2) with their default scheme
    (semi-implicit, compact stencil), each
    against a converged reference of the same flow: fine explicit RKL2 steps (4 stages per
    step, at least 8 times the run's steps), or, with --implicit-reference, semi-implicit steps
    eight times shorter with a 1e-8 solver tolerance (for epsilon 1e-3 at fine spacings, where
    the explicit run takes hours), or none with --no-reference (timings and iterations alone: at the
    default spacing both references take hours). --preconditioner: the solves', for the semi-implicit
    runs and their references (default multigrid; several: every semi-implicit flow runs with each).
    --flows: a subset of the four (the ratios to Beltrami need Beltrami's run); --repeats: repeated
    runs after the first (their median is "repeated"; all are in the JSON), for comparing two
    states of the package run alternately (``PYTHONPATH`` of a worktree) on a noisy machine;
    --profile: the first repeated run of each flow under cProfile, its 15 costliest functions
    (their own time) printed after the flow's row; --steps: the semi-implicit runs take that many
    equal steps instead of their default (the time error against the step count, with a
    reference of 8 times the steps); --preconditioner-extension: the multigrid preconditioner's
    extension, the band's multilinear one (the default) or the cubic E itself (what a domain
    without a multilinear extension uses): each semi-implicit flow with each, in the same process,
    the repeated runs alternating between them.
    Accuracy: relative L2 at the vertices of (result - reference) over the change (reference -
    input). Range: the output's minimum and maximum against the input's, and the vertex that
    moved most below the input's minimum.
sphere
    Unit sphere, h = 0.05, a noisy cap indicator (sigma 0.2), TV (epsilon 1e-2) for t = 0.02:
    semi-implicit and explicit RKL2 against a fine explicit reference; scikit-image's
    ``denoise_tv_chambolle`` on a flat 2-D grid of the same node count (weight 0.1, its
    default stopping rule) as a cost-per-node anchor.

tolerance
    TV (epsilon 1e-2) with step-size control (``regularize(tolerance=...)``: semi-implicit steps
    chosen by their distance from the extrapolation of the last three states) at each tolerance,
    next to the default fixed steps, on the sphere case's noisy cap (t = 0.02; at 4,000 points) and
    on the cortex case's thickness (left pial, --spacing, default 1.5 mm; t = 4 mm^2; at the
    vertices), each against a fine explicit run of the same flow (RKL2, 4 stages per step): accepted
    steps, rejected attempts, solves and operator products, seconds, the largest error relative to
    the reference's largest value (the norm of the estimates) and the relative L2 error over the
    change; the sum of the accepted steps' estimates; whether the energy decreased at every step and
    the output stayed in the input's range. Last, per domain, the same estimate under RKL2's bound per
    unit time (the loosest tolerance; where it stops, if it cannot be met) and, on the cortex,
    Beltrami (beta 1) with its default steps against its own fine explicit run (8 times the steps):
    the seconds of every TV row over Beltrami's.

linear
    Heat for a long time (default t = 100 mm^2, a recording's) of a few channels (plane waves
    of 50 mm in the spherical registration's coordinates) on the same level set: the Chebyshev
    polynomial of exp(t A), the default RKL2 steps (12 stages), RKL2 with ``--max-stages``
    stages (fewer, longer steps) and RKL2 with 4 times the default's steps (the reference):
    operator evaluations and seconds, and the error at the vertices relative to the change
    (L2 of result - reference over reference - input). First, the spectrum of the heat flow's
    closest-point operator on the unit sphere at h = 0.25 (dense, 2,301 nodes): its extent,
    the largest imaginary part, and the power-iteration estimate of its radius.

range
    The thickness case of the cortex with every scalar flow (heat, isotropic, p = 1.5, TV on
    the compact and on the projected stencil, Beltrami beta 10) with and without the limiter:
    the output's range at the vertices against the input's, the limiter's largest clip, and
    the vertex that fell furthest below the input's minimum.

Seconds are wall time of ``regularize`` (the stable-step estimate included, JIT compilation
excluded by a warm-up run); the cortex case also times a second, identical run, whose estimate
is remembered for the domain, as for the later frames of a recording. Prints a table and JSON
lines; the load average is in every row.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import time

import numpy as np

import cortexflow as cf
from cortexflow.flows.semi_implicit import DEFAULT_PRECONDITIONER, PRECONDITIONERS


def _load():
    return round(os.getloadavg()[0], 2)


def _krylov(res):
    """Krylov iterations of a semi-implicit run (GMRES's with multigrid, BiCGStab's with Jacobi; 0 for the
    other schemes)."""
    return int(np.sum(res.diagnostics.get("iterations", 0)))


def _products(res):
    """Operator products of a semi-implicit run's solves (0 for the other schemes)."""
    return int(np.sum(res.diagnostics.get("products", 0)))


def _solves(res):
    """Linear solves of a semi-implicit run, retaken steps included (0 for the other schemes)."""
    return len(res.diagnostics.get("iterations", ()))


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    value = fn(*args, **kwargs)
    return time.perf_counter() - start, value


def _warm_up():
    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.2, [-1] * 3, [1] * 3)
    u0 = bm.extend_function(lambda x: (x[:, 2] > 0).astype(float))
    for flow in (cf.Beltrami(1.0), cf.TotalVariation(), cf.PHarmonic(1.5)):
        cf.regularize(bm, u0, flow, 0.01)
        cf.regularize(bm, u0, flow, 0.001, scheme="rkl2", max_stages=4)


#: the cortex case's flows, by their command-line names
CORTEX_FLOWS = {"beltrami": ("beltrami beta=1", lambda: cf.Beltrami(1.0)),
                "tv-1e-2": ("tv eps=1e-2", lambda: cf.TotalVariation(1e-2)),
                "tv-1e-3": ("tv eps=1e-3", lambda: cf.TotalVariation(1e-3)),
                "p-1.5": ("p=1.5 eps=1e-2", lambda: cf.PHarmonic(1.5, 1e-2))}


def cortex(spacing=0.75, time_=4.0, implicit_reference=False, preconditioners=(DEFAULT_PRECONDITIONER,),
           reference=True, flows=tuple(CORTEX_FLOWS), repeats=1, profile=False, hemisphere="left", steps=None,
           extensions=("multilinear",)):
    ls, thickness, u0 = _thickness(hemisphere, spacing)
    bm = ls.manifold
    _warm_up()
    rows = []
    cases = [(CORTEX_FLOWS[name][0], CORTEX_FLOWS[name][1]()) for name in CORTEX_FLOWS if name in flows]
    groups = []
    for label, flow in cases:
        semi = flow.for_domain(bm).default_scheme == "semi-implicit"  # the stencil is chosen per domain
        groups += ([(label, flow, pc, list(extensions)) for pc in preconditioners] if semi
                   else [(label, flow, None, [None])])
    for label, flow, preconditioner, variants in groups:
        semi = preconditioner is not None
        pre = {"preconditioner": preconditioner} if semi else {}
        run_kw = dict(pre, dt=time_ / steps) if semi and steps else pre
        first = {}
        for extension in variants:
            _use_extension(bm, extension)
            first[extension] = _timed(cf.regularize, bm, u0, flow, time_, record_energy=True, **run_kw)
        # again, with the stable-step estimate remembered for the domain (a recording's later frames); the
        # variants alternately, so that the machine's drift falls on each alike
        profiler = cProfile.Profile() if profile else None
        repeated = {extension: [] for extension in variants}
        for i in range(repeats):
            for extension in variants:
                _use_extension(bm, extension)
                profiling = profiler is not None and i == 0 and extension == variants[0]
                if profiling:
                    profiler.enable()
                repeated[extension].append(_timed(cf.regularize, bm, u0, flow, time_, record_energy=True,
                                                  **run_kw)[0])
                if profiling:
                    profiler.disable()
        for extension in variants:
            _use_extension(bm, extension)
            seconds, res = first[extension]
            repeats_seconds = repeated[extension]
            rows.append(_cortex_row(ls, bm, u0, thickness, flow, label, time_, res, seconds, repeats_seconds,
                                    preconditioner, extension, reference, implicit_reference, pre, hemisphere,
                                    spacing))
            print(_row(rows[-1]), flush=True)
        if profiler is not None:
            pstats.Stats(profiler).sort_stats("tottime").print_stats(15)
    if "beltrami" in flows:
        for r in rows:
            r["ratio_to_beltrami"] = r["seconds"] / rows[0]["seconds"]
            r["repeat_ratio_to_beltrami"] = r["repeat_seconds"] / rows[0]["repeat_seconds"]
    return rows


def _use_extension(bm, extension):
    """The multigrid preconditioner's extension: the band's multilinear one, or ("cubic") E itself, as the
    Domain's default gives a domain without one."""
    if extension == "cubic":
        bm.extend_multilinear = bm.extend
    else:
        bm.__dict__.pop("extend_multilinear", None)


def _cortex_row(ls, bm, u0, thickness, flow, label, time_, res, seconds, repeats_seconds, preconditioner, extension,
                reference, implicit_reference, pre, hemisphere, spacing):
    """A cortex run's row: its reference run (if any) and the error against it, range and energy."""
    from cortexflow.mesh.transfer import band_to_vertices

    semi = preconditioner is not None
    out = band_to_vertices(ls, res.u, bounded=res.limited)[:, 0]
    if not reference:
        ref_kw, ref_label = None, None
    elif implicit_reference and res.scheme == "semi-implicit":
        ref_kw = dict(min_steps=8 * res.steps, solver_tol=1e-8, **pre)
        ref_label = f"semi-implicit x{8 * res.steps}"
    else:
        ref_kw = dict(scheme="rkl2", max_stages=4, min_steps=8 * res.steps)
        ref_label = "rkl2 4 stages"
    ref_seconds, ref, error = None, None, None
    if ref_kw is not None:
        ref_seconds, ref = _timed(cf.regularize, bm, u0, flow, time_, record_energy=False, **ref_kw)
        ref_out = band_to_vertices(ls, ref.u, bounded=ref.limited)[:, 0]
        error = _errors(out, ref_out, thickness)["error_vs_reference"]
    worst = int(np.argmin(out))
    return {
        "case": "cortex", "hemisphere": hemisphere, "flow": label, "spacing": spacing, "time": time_,
        "band_points": len(bm),
        "scheme": res.scheme, "preconditioner": preconditioner if semi else None,
        "preconditioner_extension": extension, "steps": res.steps,
        "stages": res.stages, "krylov_iterations": _krylov(res), "products": _products(res),
        "solves": _solves(res), "seconds": seconds,
        "repeat_seconds": float(np.median(repeats_seconds)), "repeats_seconds": repeats_seconds,
        "euler_steps": res.diagnostics.get("euler_steps", np.zeros(0)).tolist(),
        "error_vs_reference": error, "reference": ref_label,
        "reference_steps": None if ref is None else ref.steps, "reference_seconds": ref_seconds,
        "energy_monotone": bool(np.all(np.diff(res.energies) <= 0)),
        "input_range": [float(thickness.min()), float(thickness.max())],
        "output_range": [float(out.min()), float(out.max())], "largest_clip": res.largest_clip,
        "worst_vertex": [float(thickness[worst]), float(out[worst])], "load": _load()}


def _noisy_cap(h, sigma):
    """The unit sphere's band at spacing h, a cap indicator with white noise of sigma on it, 4,000 points on
    the sphere, and the random generator (after the noise); the kernels warmed up."""
    from data_synth.surfaces import sphere_points

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), h, [-1] * 3, [1] * 3)
    rng = np.random.default_rng(0)
    cap = bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float))
    u0 = bm.extend(cap + sigma * rng.standard_normal(len(bm)))
    _warm_up()
    return bm, u0, sphere_points(4000), rng


def sphere(h=0.05, t=0.02, sigma=0.2, eps=1e-2):
    from skimage.restoration import denoise_tv_chambolle

    bm, u0, points, rng = _noisy_cap(h, sigma)
    ref = bm.sample(cf.regularize(bm, u0, cf.TotalVariation(eps), t, scheme="rkl2", max_stages=4,
                                  record_energy=False).u, points)[:, 0]
    change = np.linalg.norm(ref - bm.sample(u0, points).reshape(-1))
    rows = []
    for label, kw in (("semi-implicit", {}), ("semi-implicit 40 steps", {"min_steps": 40}),
                      ("rkl2 (12 stages)", {"scheme": "rkl2"}),
                      ("rkl2 projected", {"scheme": "rkl2", "flow": cf.TotalVariation(eps, stencil="projected")})):
        flow = kw.pop("flow", cf.TotalVariation(eps))
        seconds, res = _timed(cf.regularize, bm, u0, flow, t, record_energy=False, **kw)
        got = bm.sample(res.u, points, bounded=res.limited)[:, 0]
        rows.append({"case": "sphere", "method": label, "h": h, "band_points": len(bm), "steps": res.steps,
                     "stages": res.stages, "krylov_iterations": _krylov(res), "products": _products(res),
                     "solves": _solves(res), "seconds": seconds,
                     "ns_per_node": 1e9 * seconds / len(bm),
                     "error_vs_reference": float(np.linalg.norm(got - ref) / change), "load": _load()})
        print(_row(rows[-1]), flush=True)
    side = int(round(np.sqrt(len(bm))))
    image = (np.arange(side)[:, None] > 0.65 * side).astype(float) + sigma * rng.standard_normal((side, side))
    denoise_tv_chambolle(image[:16, :16], weight=0.1)
    seconds, _ = _timed(denoise_tv_chambolle, image, weight=0.1)
    rows.append({"case": "sphere", "method": "skimage denoise_tv_chambolle (2-D grid)", "h": h,
                 "band_points": side * side, "steps": None, "stages": None, "krylov_iterations": None,
                 "seconds": seconds, "ns_per_node": 1e9 * seconds / (side * side), "error_vs_reference": None,
                 "load": _load()})
    print(_row(rows[-1]), flush=True)
    return rows


def tolerance_choice(tolerances=(1e-1, 1e-2, 1e-3, 1e-4, 1e-5), spacing=1.5, eps=1e-2):
    """TV with step-size control on the sphere's noisy cap (t = 0.02) and on fsaverage5's thickness (left
    pial at ``spacing``, t = 4 mm^2), each against a fine explicit run of the same flow."""
    from cortexflow.mesh.transfer import band_to_vertices

    bm, u0, points, _ = _noisy_cap(0.05, 0.2)
    rows = _tolerance_rows("sphere h=0.05 noisy cap", bm, u0, lambda u, bounded: bm.sample(u, points, bounded=bounded)
                           [:, 0], bm.sample(u0, points).reshape(-1), 0.02, eps, tolerances)
    ls, thickness, u0 = _thickness("left", spacing)
    label = f"fsaverage5 lh.pial {spacing} mm thickness"
    cortex_rows = _tolerance_rows(label, ls.manifold, u0, lambda u, bounded: band_to_vertices(ls, u, bounded=bounded)
                                  [:, 0], thickness, 4.0, eps, tolerances)
    # Beltrami (beta 1) with its default steps, for the ratios the stiff flows are held to
    flow = cf.Beltrami(1.0)
    cf.regularize(ls.manifold, u0, flow, 4.0, record_energy=False)  # its stable-step estimate, remembered
    seconds, res = _timed(cf.regularize, ls.manifold, u0, flow, 4.0)
    ref = cf.regularize(ls.manifold, u0, flow, 4.0, scheme="rkl2", max_stages=4, min_steps=8 * res.steps,
                        record_energy=False)
    got, reference = (band_to_vertices(ls, r.u, bounded=r.limited)[:, 0] for r in (res, ref))
    beltrami = {"case": "tolerance baseline", "domain": label, "flow": "beltrami beta=1", "steps": res.steps,
                "stages": res.stages, "seconds": seconds, **_errors(got, reference, thickness),
                "reference": f"rkl2 4 stages, {ref.steps} steps", "load": _load()}
    print(_row(beltrami), flush=True)
    for r in cortex_rows:
        if r["case"] == "tolerance":
            r["ratio_to_beltrami"] = r["seconds"] / seconds
    print("seconds / Beltrami's: " + ", ".join(
        f"{'fixed' if r['tolerance'] is None else format(r['tolerance'], '.0e')} {r['ratio_to_beltrami']:.2f}x"
        for r in cortex_rows if "ratio_to_beltrami" in r))
    return rows + cortex_rows + [beltrami]


def _tolerance_rows(label, bm, u0, sample, start, t, eps, tolerances):
    """TV on (bm, u0) for t with the default fixed steps and with each tolerance; ``sample(u, bounded)``:
    the values compared (at points or vertices), ``start``: the input's there."""
    reference_seconds, ref = _timed(cf.regularize, bm, u0, cf.TotalVariation(eps), t, scheme="rkl2", max_stages=4,
                                    record_energy=False)
    reference = sample(ref.u, True)
    rows = []
    for tolerance in (None, *tolerances):
        seconds, res = _timed(cf.regularize, bm, u0, cf.TotalVariation(eps), t, tolerance=tolerance)
        got = sample(res.u, res.limited)
        rows.append({"case": "tolerance", "domain": label, "band_points": len(bm), "t": t, "epsilon": eps,
                     "tolerance": tolerance, "steps": res.steps, "rejected": len(res.rejected),
                     "solves": _solves(res), "products": _products(res), "seconds": seconds,
                     **_errors(got, reference, start),
                     "estimates_sum": float(np.sum(res.errors)),
                     "energy_monotone": bool(np.all(np.diff(res.energies) <= 0)),
                     "in_range": bool(got.min() >= start.min() - 1e-12 and got.max() <= start.max() + 1e-12),
                     "reference": f"rkl2 4 stages, {ref.steps} steps", "reference_seconds": reference_seconds,
                     "load": _load()})
        print(_row(rows[-1]), flush=True)
    rows.append(_per_unit_time(label, bm, u0, t, eps, max(tolerances)))
    print(_row(rows[-1]), flush=True)
    return rows


def _errors(got, reference, start):
    """The largest error relative to the reference's largest value, and the relative L2 error over the change
    (reference - start)."""
    return {"max_error": float(np.max(np.abs(got - reference)) / np.max(np.abs(reference))),
            "error_vs_reference": float(np.linalg.norm(got - reference) / np.linalg.norm(reference - start))}


def _per_unit_time(label, bm, u0, t, eps, tolerance):
    """The semi-implicit control with RKL2's bound per unit time instead of per step (docs/math.md): the
    loosest tolerance, and where the run stops if the bound cannot be met."""
    from cortexflow.flows import stepping
    from cortexflow.flows.integrators import PredictorControl

    class PerUnitTime(PredictorControl):
        per_unit_time = True

    chosen = stepping._control

    def per_unit_time(integrator, *args):
        control = chosen(integrator, *args)
        control.__class__ = PerUnitTime
        return control

    stepping._control = per_unit_time
    try:
        seconds, res = _timed(cf.regularize, bm, u0, cf.TotalVariation(eps), t, tolerance=tolerance,
                              record_energy=False)
        stopped = None
    except cf.flows.ToleranceError as error:
        seconds, res, stopped = None, None, str(error)
    finally:
        stepping._control = chosen
    return {"case": "tolerance per unit time", "domain": label, "t": t, "epsilon": eps, "tolerance": tolerance,
            "steps": None if res is None else res.steps, "seconds": seconds, "stopped": stopped, "load": _load()}


def _thickness(hemisphere, spacing):
    """fsaverage5's pial surface of a hemisphere (nilearn, offline) at ``spacing`` mm, its FreeSurfer
    thickness at the vertices and on the band: (level set, thickness, band values)."""
    from nilearn import datasets

    from cortexflow.mesh import mesh_level_set
    from cortexflow.mesh.transfer import vertex_to_band

    fs = datasets.load_fsaverage("fsaverage5")
    pial = fs["pial"].parts[hemisphere]
    v, f = np.asarray(pial.coordinates, float), np.asarray(pial.faces, np.int64)
    thickness = np.asarray(datasets.load_fsaverage_data("fsaverage5", data_type="thickness").data.parts[hemisphere],
                           float)
    # the right one has 4 intersecting faces
    ls = mesh_level_set(v, f, spacing, name=f"fsaverage5 {hemisphere} pial",
                        allow_self_intersections=hemisphere == "right")
    return ls, thickness, vertex_to_band(ls, thickness)


def value_range(spacing=1.5, time_=4.0):
    from cortexflow.mesh.transfer import band_to_vertices

    ls, thickness, u0 = _thickness("left", spacing)
    rows = []
    flows = (("heat", cf.Heat()), ("isotropic", cf.Isotropic()), ("p=1.5", cf.PHarmonic(1.5, 1e-2)),
             ("tv compact", cf.TotalVariation(1e-2)), ("tv projected", cf.TotalVariation(1e-2, stencil="projected")),
             ("beltrami beta=10", cf.Beltrami(10.0)))
    for label, flow in flows:
        for limiter in (False, True):
            seconds, res = _timed(cf.regularize, ls.manifold, u0, flow, time_, record_energy=False,
                                  limiter=limiter)
            out = band_to_vertices(ls, res.u, bounded=res.limited)[:, 0]
            worst = int(np.argmin(out - thickness))
            rows.append({"case": "range", "flow": label, "limiter": limiter, "scheme": res.scheme, "spacing": spacing,
                         "time": time_, "input_range": [float(thickness.min()), float(thickness.max())],
                         "output_range": [float(out.min()), float(out.max())], "largest_clip": res.largest_clip,
                         "worst_vertex": [float(thickness[worst]), float(out[worst])], "seconds": seconds,
                         "load": _load()})
            print(_row(rows[-1]), flush=True)
    return rows


def spectrum(h=0.25):
    from cortexflow.flows import ClosestPointOperator

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), h, [-1] * 3, [1] * 3, hops=1)
    op = ClosestPointOperator(bm, cf.Heat(), 1)
    n = len(bm)
    A = np.empty((n, n))
    e, out = np.zeros((n, 1)), np.empty((n, 1))
    for j in range(n):
        e[:] = 0.0
        e[j] = 1.0
        A[:, j] = op(e, out)[:, 0]
    lam = np.linalg.eigvals(A)
    radius = float(np.abs(lam).max())
    row = {"case": "spectrum", "h": h, "band_points": n, "min_real": float(lam.real.min()),
           "max_real": float(lam.real.max()), "max_abs_imag_over_radius": float(np.abs(lam.imag).max() / radius),
           "power_iteration_over_radius": op.spectral_radius() / radius, "load": _load()}
    print(_row(row), flush=True)
    return row


def linear(spacing=0.75, time_=100.0, channels=4, stages=(20, 30)):
    from nilearn import datasets

    from cortexflow.mesh import mesh_level_set
    from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band

    fs = datasets.load_fsaverage("fsaverage5")
    pial = fs["pial"].parts["left"]
    v, f = np.asarray(pial.coordinates, float), np.asarray(pial.faces, np.int64)
    ls = mesh_level_set(v, f, spacing, name="fsaverage5 lh.pial")
    bm = ls.manifold
    # maps smooth in the surface's own coordinates (the spherical registration, radius 100 mm): plane
    # waves of 50 mm along random directions, which differ across the banks of a sulcus
    sphere = np.asarray(fs["sphere"].parts["left"].coordinates, float)
    directions = np.random.default_rng(0).standard_normal((3, channels))
    vertex_data = np.cos(2 * np.pi * (sphere @ directions) / np.linalg.norm(directions, axis=0) / 50.0)
    u0 = vertex_to_band(ls, vertex_data)
    _warm_up()
    rows, results = [spectrum()], {}
    methods = [("chebyshev", {"scheme": "chebyshev"}), ("rkl2 default", {"limiter": False}),
               *((f"rkl2 {s} stages", {"limiter": False, "max_stages": s}) for s in stages),
               ("rkl2 4x steps", {"limiter": False, "min_steps": None})]
    for label, kw in methods:
        if kw.get("min_steps", 0) is None:
            kw["min_steps"] = 4 * rows[2]["steps"]
        seconds, res = _timed(cf.regularize, bm, u0, cf.Heat(), time_, record_energy=False, **kw)
        results[label] = band_to_vertices(ls, res.u)
        rows.append({"case": "linear", "method": label, "spacing": spacing, "time": time_, "band_points": len(bm),
                     "channels": channels, "steps": res.steps, "stages": res.stages,
                     "evaluations": res.evaluations, "widenings": res.diagnostics.get("widenings", 0),
                     "seconds": seconds, "load": _load()})
    reference = results["rkl2 4x steps"]
    change = np.linalg.norm(reference - vertex_data)
    for r in rows[1:]:
        out = results[r["method"]]
        r["error_vs_rkl2_4x"] = float(np.linalg.norm(out - reference) / change)
        r["error_vs_chebyshev"] = float(np.linalg.norm(out - results["chebyshev"]) / change)
        print(_row(r), flush=True)
    return rows


def _row(r):
    if r["case"] == "spectrum":
        return (f"heat operator on the sphere h={r['h']} ({r['band_points']} nodes): real parts in "
                f"[{r['min_real']:.1f}, {r['max_real']:.1e}], |Im| <= {r['max_abs_imag_over_radius']:.4f} of the "
                f"radius, power iteration {r['power_iteration_over_radius']:.4f} of it  load {r['load']}")
    if r["case"] == "range":
        return (f"{r['flow']:<17} limiter {str(r['limiter']):<5} {r['scheme']:<13} range "
                f"[{r['output_range'][0]:7.3f}, {r['output_range'][1]:6.3f}] of [{r['input_range'][0]:.3f}, "
                f"{r['input_range'][1]:.3f}]  largest clip {r['largest_clip']:.3g}  worst vertex "
                f"{r['worst_vertex'][0]:.2f} -> {r['worst_vertex'][1]:.2f}  {r['seconds']:6.1f} s  load {r['load']}")
    if r["case"] == "tolerance baseline":
        return (f"{r['domain']}: {r['flow']} {r['steps']} steps x {r['stages']}  {r['seconds']:6.2f} s  largest error "
                f"{r['max_error']:.2e}, of the change {r['error_vs_reference']:.4f} vs {r['reference']}  "
                f"load {r['load']}")
    if r["case"] == "tolerance per unit time":
        return (f"{r['domain']}: tv eps={r['epsilon']:g} tolerance={r['tolerance']:.0e} per unit time: "
                + (r["stopped"] or f"{r['steps']} steps, {r['seconds']:.2f} s") + f"  load {r['load']}")
    if r["case"] == "tolerance":
        tolerance = "fixed" if r["tolerance"] is None else f"{r['tolerance']:.0e}"
        return (f"{r['domain']}: tv eps={r['epsilon']:g} tolerance={tolerance:<6} {r['steps']:>4} steps "
                f"({r['rejected']:>3} rejected), "
                f"{r['solves']:>4} solves, {r['products']:>4} products  {r['seconds']:6.2f} s  largest error "
                f"{r['max_error']:.2e}, of the change {r['error_vs_reference']:.4f} vs {r['reference']}  "
                f"estimates {r['estimates_sum']:.2e}  energy down {r['energy_monotone']}  in range {r['in_range']}  "
                f"load {r['load']}")
    if r["case"] == "linear":
        widened = f" (interval widened {r['widenings']}x)" if r["widenings"] else ""
        return (f"heat {r['method']:<16} {r['steps']:>3} steps x {r['stages']:>3}: {r['evaluations']:>4} evaluations"
                f"{widened} of {r['channels']} channels  {r['seconds']:7.1f} s  error of the change vs rkl2 4x "
                f"{r['error_vs_rkl2_4x']:.2e}, vs chebyshev {r['error_vs_chebyshev']:.2e}  load {r['load']}")
    if r["case"] == "cortex":
        return (f"{r['flow']:<16} {r['scheme']:<13} {r['preconditioner'] or '':<9} "
                f"{'cubic E ' if r['preconditioner_extension'] == 'cubic' else '':<8}{r['steps']:>3} steps x "
                f"{r['stages']:>2} "
                f"(krylov {r['krylov_iterations']:>4}, {r['products']:>4} products, in {r['solves']:>2} solves)  "
                f"{r['seconds']:7.1f} s "
                f"(repeated {' '.join(f'{x:.1f}' for x in r['repeats_seconds'])} s)  "
                + ("" if r["reference"] is None else f"error {r['error_vs_reference']:.3f} vs {r['reference']} "
                   f"({r['reference_steps']} steps, {r['reference_seconds']:.0f} s)  ")
                + f"range [{r['output_range'][0]:.3f}, {r['output_range'][1]:.3f}] of "
                f"[{r['input_range'][0]:.3f}, {r['input_range'][1]:.3f}]  energy down {r['energy_monotone']}  "
                f"load {r['load']}")
    err = "" if r["error_vs_reference"] is None else f"error {r['error_vs_reference']:.4f}"
    return (f"{r['method']:<40} {r['band_points']:>7} nodes  {r['seconds']:7.2f} s  {r['ns_per_node']:8.0f} ns/node  "
            f"{err}  load {r['load']}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=["cortex", "sphere", "tolerance", "linear", "range"], default="sphere")
    parser.add_argument("--tolerances", type=float, nargs="+", default=[1e-1, 1e-2, 1e-3, 1e-4, 1e-5],
                        help="tolerance case: the tolerances")
    parser.add_argument("--channels", type=int, default=4, help="linear case: channels of heat")
    parser.add_argument("--max-stages", type=int, nargs="+", default=[20, 30],
                        help="linear case: RKL2 runs with these stage caps, next to the default 12")
    parser.add_argument("--spacing", type=float, default=None,
                        help="grid spacing in mm (default 0.75; range and tolerance cases 1.5)")
    parser.add_argument("--time", type=float, default=None, help="flow time (default 4, linear case 100)")
    parser.add_argument("--preconditioner", choices=PRECONDITIONERS, nargs="+", default=[DEFAULT_PRECONDITIONER],
                        help="cortex case: the preconditioner(s), and with each its Krylov method, in the "
                             "semi-implicit runs (each flow runs with each, in the same process)")
    parser.add_argument("--implicit-reference", action="store_true",
                        help="reference of the semi-implicit flows: 8x shorter semi-implicit steps (see the docstring)")
    parser.add_argument("--no-reference", action="store_true",
                        help="cortex case: no reference runs (timings and iterations alone)")
    parser.add_argument("--flows", choices=list(CORTEX_FLOWS), nargs="+", default=list(CORTEX_FLOWS),
                        help="cortex case: the flows to run")
    parser.add_argument("--repeats", type=int, default=1, help="cortex case: repeated runs after the first")
    parser.add_argument("--profile", action="store_true",
                        help="cortex case: print where the first repeated run of each flow spends its time")
    parser.add_argument("--hemisphere", choices=["left", "right"], default="left", help="cortex case: the hemisphere")
    parser.add_argument("--steps", type=int, default=None, help="cortex case: equal steps of the semi-implicit runs")
    parser.add_argument("--preconditioner-extension", choices=["multilinear", "cubic"], nargs="+",
                        default=["multilinear"],
                        help="cortex case: the multigrid preconditioner's extension(s) (each flow runs with each)")
    args = parser.parse_args(argv)
    if args.spacing is None:
        args.spacing = 1.5 if args.case in ("range", "tolerance") else 0.75
    if args.case == "cortex":
        rows = cortex(args.spacing, args.time or 4.0, args.implicit_reference, args.preconditioner,
                      not args.no_reference, args.flows, max(1, args.repeats), args.profile, args.hemisphere,
                      args.steps, args.preconditioner_extension)
    elif args.case == "tolerance":
        rows = tolerance_choice(args.tolerances, args.spacing)
    elif args.case == "range":
        rows = value_range(args.spacing, args.time or 4.0)
    elif args.case == "linear":
        rows = linear(args.spacing, args.time or 100.0, args.channels, args.max_stages)
    else:
        rows = sphere()
    if args.case == "cortex" and "beltrami" in args.flows:
        print("seconds / Beltrami's (first run, repeated): " + ", ".join(
            f"{r['flow']} {r['ratio_to_beltrami']:.2f}x, {r['repeat_ratio_to_beltrami']:.2f}x" for r in rows))
    for r in rows:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
