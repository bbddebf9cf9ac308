"""``cortexflow bench``: speed of the core against a baseline measured in the same run.

Cases
-----
sphere-heat
    Unit sphere, h = 0.05, u0 = z, t = 0.5, exact exp(-2t) z. cortexflow's default
    scheme (RKL2 on the stabilised closest-point operator, numba kernels) against
    the explicit closest-point recipe of the literature on scipy.sparse: a tricubic
    extension matrix E and a 7-point Laplacian L, u <- E (u + dt L u), dt = 0.1 h^2.
    Both times are for the time stepping (matrix assembly, band construction and
    JIT compilation excluded); the error is the relative L-infinity error on the
    sphere.
tolerance
    The same sphere case, and the degree-2 harmonic xy (t = 0.2), with the default
    fixed steps and with step-size control at tolerances 1e-2 ... 1e-6: steps,
    rejections, operator evaluations, the time error (against fine steps on the
    same band) and the total error (against the exact solution).
beltrami-step
    Cost per band point of one evaluation of the Beltrami velocity (extension,
    face fluxes, divergence, penalty) for m = 1 and m = 3 channels, next to the
    floor set by the bytes such an evaluation must move (its inputs read once, its
    output written once) at the copy bandwidth measured in the same run, and next
    to the traffic of this implementation (its intermediate arrays included: for one channel the
    velocity's three passes write and read band-wide gradients and fluxes).
channels
    Cost per band node and channel of the extension, the heat velocity and the
    Beltrami velocity for 1, 3, 16 and 64 channels (coupled Beltrami for 1 and 3,
    the joint form for 16 and 64, and every channel its own metric: per-frame
    batches), each next to its own memory floor at the same copy bandwidth.

Machines here are shared: every timing is the minimum over repeats, and the
ratios (not the absolute times) are what to compare across runs.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from ..synthetic import sphere_points

__all__ = ["main", "sphere_heat", "beltrami_step", "channel_costs", "tolerance_choice", "copy_bandwidth"]


def _conditions():
    """Threads of the kernels and the 1-minute load average, reported with every timing."""
    import numba

    return {"threads": numba.get_num_threads(), "load_average": round(os.getloadavg()[0], 2)}


def _best_of(repeats, fn):
    best, value = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        value = fn()
        best = min(best, time.perf_counter() - start)
    return best, value


def _extension_matrix(bm):
    """The cubic closest-point extension as a scipy.sparse matrix (the baseline's E)."""
    import scipy.sparse as sp

    plan = bm.plan
    n = bm.ndim
    s = plan.frac
    w1 = np.stack([-s * (s - 1) * (s - 2) / 6, (s + 1) * (s - 1) * (s - 2) / 2,
                   -(s + 1) * s * (s - 2) / 2, (s + 1) * s * (s - 1) / 6], axis=-1)  # (N, n, 4)
    weights = w1[:, 0, :]
    for d in range(1, n):
        weights = (weights[:, :, None] * w1[:, d, None, :]).reshape(len(s), -1)
    cols = plan.nodes()
    rows = np.repeat(np.arange(len(s)), cols.shape[1])
    return sp.csr_matrix((weights.ravel(), (rows, cols.ravel())), shape=(len(s), len(bm)))


def _laplacian_matrix(bm):
    import scipy.sparse as sp

    nb = bm.band.neighbors
    active = bm.active(1)
    h2 = bm.band.grid.spacing ** 2
    rows, cols, vals = [], [], []
    idx = np.flatnonzero(active)
    for d in range(bm.ndim):
        for side in (0, 1):
            rows.append(idx)
            cols.append(nb[idx, 2 * d + side])
            vals.append(np.full(idx.size, 1.0 / h2[d]))
        rows.append(idx)
        cols.append(idx)
        vals.append(np.full(idx.size, -2.0 / h2[d]))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(bm), len(bm)))


def sphere_heat(h=0.05, t=0.5, repeats=5, baseline_repeats=2):
    """The sphere-heat case: returns a dict (see the module docstring)."""
    import cortexflow as cf

    sphere = cf.ImplicitManifold.sphere()
    bm = cf.BandedManifold.from_implicit(sphere, h, [-1] * 3, [1] * 3, hops=1)
    points = sphere_points(4000)
    exact = np.exp(-2 * t) * points[:, 2]
    u0 = bm.extend_function(lambda x: x[:, 2])

    def error(u):
        return float(np.max(np.abs(bm.sample(u, points).reshape(-1) - exact)) / np.max(np.abs(exact)))

    cf.regularize(bm, u0, cf.Heat(), t / 50, record_energy=False)  # compile
    runs = [cf.regularize(bm, u0, cf.Heat(), t, record_energy=False) for _ in range(repeats)]
    ours = min(runs, key=lambda r: r.seconds)
    # The power iteration for the stable step is part of solving; it is cached after the first run.
    setup, _ = _best_of(1, lambda: cf.flows.ClosestPointOperator(bm, cf.Heat(), 1).spectral_radius(seed=1))

    E = _extension_matrix(bm)
    L = _laplacian_matrix(bm)
    dt_base = 0.1 * h * h
    steps = int(np.ceil(t / dt_base))
    dt_base = t / steps

    def baseline():
        u = E @ u0
        for _ in range(steps):
            u = E @ (u + dt_base * (L @ u))
        return u

    base_seconds, u_base = _best_of(baseline_repeats, baseline)
    return {
        "case": "sphere-heat", "h": h, "t": t, "band_points": len(bm),
        "error": error(ours.u), "seconds": ours.seconds, "stable_step_seconds": setup,
        "steps": ours.steps, "stages": ours.stages, "scheme": ours.scheme,
        "baseline_error": error(u_base), "baseline_seconds": base_seconds, "baseline_steps": steps,
        "speedup": base_seconds / (ours.seconds + setup), **_conditions(),
    }


def tolerance_choice(h=0.05, tolerances=(1e-2, 1e-3, 1e-4, 1e-5, 1e-6), reference_steps=4000):
    """Error and evaluations of RKL2 with step-size control at several tolerances, next to fixed steps.

    Two cases on the sphere: u0 = z (t = 0.5, exact exp(-2t) z) and the degree-2 harmonic xy
    (t = 0.2, exp(-6t)). The time error is against ``reference_steps`` RKL2 steps on the same band
    (what the time stepping converges to), the total error against the exact solution. The
    fixed steps are explicit Euler at its stability limit and the RKL2 default.
    """
    import cortexflow as cf

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), h, [-1] * 3, [1] * 3, hops=1)
    points = sphere_points(4000)
    rows = []
    for name, f, rate, t in (("z", lambda x: x[:, 2], 2.0, 0.5), ("xy", lambda x: x[:, 0] * x[:, 1], 6.0, 0.2)):
        u0 = bm.extend_function(f)
        exact = np.exp(-rate * t) * f(points)
        reference = bm.sample(cf.regularize(bm, u0, cf.Heat(), t, dt=t / reference_steps, record_energy=False).u,
                              points).reshape(-1)
        for scheme, tolerance in (("euler", None), ("rkl2", None), *(("rkl2", tol) for tol in tolerances)):
            res = cf.regularize(bm, u0, cf.Heat(), t, scheme=scheme, tolerance=tolerance, record_energy=False)
            got = bm.sample(res.u, points).reshape(-1)
            rows.append({"case": "tolerance", "h": h, "band_points": len(bm), "u0": name, "t": t,
                         "scheme": scheme, "tolerance": tolerance, "steps": res.steps, "rejected": len(res.rejected),
                         "stages": res.stages, "evaluations": res.evaluations,
                         "time_error": float(np.max(np.abs(got - reference)) / np.max(np.abs(reference))),
                         "error": float(np.max(np.abs(got - exact)) / np.max(np.abs(exact))),
                         "seconds": res.seconds})
    return rows


def copy_bandwidth(megabytes=256, repeats=5):
    """Copy bandwidth in bytes/s (read + write counted), numpy copy of a large array."""
    a = np.ones(megabytes * 2 ** 20 // 8)
    b = np.empty_like(a)
    seconds, _ = _best_of(repeats, lambda: np.copyto(b, a))
    return 2 * a.nbytes / seconds


# Bytes per band node of the plan and geometry the kernels read (n = 3, one level set):
# the extension's 16 int32 line starts and 3 float64 fractions, the int32 neighbour table,
# the uint32 link bits, the level-set gradients.
_PLAN, _NBR, _LINKS, _NORMALS = 4 * 16 + 8 * 3, 4 * 6, 4, 8 * 3


def beltrami_step(h=0.05, channels=(1, 3), repeats=20, bandwidth=None):
    """Per-point cost of one Beltrami velocity evaluation versus the memory-traffic floor."""
    import cortexflow as cf
    from cortexflow.flows import ClosestPointOperator

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), h, [-1] * 3, [1] * 3)
    bandwidth = copy_bandwidth() if bandwidth is None else bandwidth
    rows = []
    rng = np.random.default_rng(0)
    for m in channels:
        u = bm.extend(rng.standard_normal((len(bm), m)))
        op = ClosestPointOperator(bm, cf.Beltrami(2.0), m)
        out = np.empty_like(u)
        op(u, out)  # compile
        seconds, _ = _best_of(repeats, lambda op=op, u=u, out=out: op(u, out))
        # Inputs read once: u, the extension plan, the neighbour table and the level-set
        # gradients; output: the velocity.
        bytes_per_point = 8 * m + _PLAN + _NBR + _NORMALS + 8 * m
        # What this implementation moves: the extension (plan, u, w written), then the velocity: for
        # one channel three passes (w, neighbours, links, the gradients written; the same and the
        # normals read, the fluxes written; links twice, normals, neighbours, gradients, fluxes, u
        # and w read, the velocity written), for more the fused block pass (w, u, neighbours,
        # links, normals read, the velocity written).
        traffic = (_PLAN + 16 * m) + ((8 + _NBR + _LINKS + 24) + (_LINKS + _NBR + 8 + 24 + _NORMALS + 24)
                                      + (2 * _LINKS + _NORMALS + _NBR + 24 + 24 + 24) if m == 1
                                      else _NBR + _LINKS + _NORMALS + 24 * m)
        floor = bytes_per_point / bandwidth
        rows.append({"case": f"beltrami-step-m{m}", "h": h, "band_points": len(bm), "channels": m,
                     "seconds": seconds, "ns_per_point": 1e9 * seconds / len(bm),
                     "bytes_per_point": bytes_per_point, "bandwidth_GBps": bandwidth / 1e9,
                     "floor_ns_per_point": 1e9 * floor, "ratio_to_floor": seconds / len(bm) / floor,
                     "implementation_bytes_per_point": traffic,
                     "ratio_to_implementation_traffic": seconds / len(bm) / (traffic / bandwidth),
                     **_conditions()})
    return rows


def channel_costs(h=0.05, channels=(1, 3, 16, 64), repeats=10, bandwidth=None):
    """ns per band node and channel of the extension, heat velocity and Beltrami velocities, with floors."""
    import cortexflow as cf
    from cortexflow.flows import ClosestPointOperator

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), h, [-1] * 3, [1] * 3)
    n_pts = len(bm)
    bandwidth = copy_bandwidth() if bandwidth is None else bandwidth
    rng = np.random.default_rng(0)
    rows = []
    for m in channels:
        u = bm.extend(rng.standard_normal((n_pts, m)))
        w = np.empty_like(u)
        out = np.empty_like(u)
        cases = [("extension", lambda u=u, w=w: bm.extend(u, w), _PLAN + 16 * m)]
        velocity = {"heat": cf.Heat(), ("beltrami" if m <= 3 else "joint-beltrami"): (
            cf.Beltrami(2.0) if m <= 3 else cf.JointBeltrami(2.0))}
        if m > 1:
            velocity["beltrami-frames"] = cf.Beltrami(2.0, group=1)
        bm.extend(u, w)
        for name, flow in velocity.items():
            op = ClosestPointOperator(bm, flow, m)
            geometry = _NBR + _LINKS + (0 if name == "heat" else _NORMALS)
            cases.append((f"{name} velocity",
                          lambda flow=flow, op=op, u=u, w=w, out=out: flow.penalized_velocity(bm, u, w, op.work,
                                                                                              op.penalty, out),
                          geometry + 24 * m))
        for name, fn, floor_bytes in cases:
            fn()  # compile
            seconds, _ = _best_of(repeats, fn)
            per = 1e9 * seconds / (n_pts * m)
            floor = 1e9 * floor_bytes / bandwidth / m  # floor_bytes are per node
            rows.append({"case": "channels", "part": name, "h": h, "band_points": n_pts, "channels": m,
                         "seconds": seconds, "ns_per_node_channel": per, "floor_ns_per_node_channel": floor,
                         "floor_bytes_per_node": floor_bytes, "bandwidth_GBps": bandwidth / 1e9,
                         "ratio_to_floor": per / floor, **_conditions()})
    return rows


def _table(rows):
    lines = []
    for r in rows:
        if r["case"] == "tolerance":
            tol = "fixed" if r["tolerance"] is None else f"{r['tolerance']:.0e}"
            lines.append(f"{r['case']:<18} h={r['h']:<5} u0={r['u0']:<3} {r['scheme']:<5} tolerance={tol:<6} "
                         f"{r['steps']:>5} steps "
                         f"({r['rejected']} rejected, <= {r['stages']:>2} stages) {r['evaluations']:>6} evaluations   "
                         f"time error {r['time_error']:.2e}   error {r['error']:.2e}   {r['seconds']:7.3f} s")
        elif r["case"] == "channels":
            lines.append(f"{r['case']:<18} h={r['h']:<6} band={r['band_points']:>8}  m={r['channels']:<3} "
                         f"{r['part']:<28} {r['ns_per_node_channel']:8.2f} ns/node/channel   floor "
                         f"{r['floor_ns_per_node_channel']:6.2f}   ratio {r['ratio_to_floor']:5.1f}x   "
                         f"[{r['threads']} threads, load {r['load_average']}]")
        elif r["case"] == "sphere-heat":
            lines.append(f"{r['case']:<18} h={r['h']:<5} band={r['band_points']:>7}  "
                         f"cortexflow {r['seconds'] + r['stable_step_seconds']:7.3f} s (err {r['error']:.2e}, "
                         f"{r['steps']}x{r['stages']} {r['scheme']})   baseline {r['baseline_seconds']:7.3f} s "
                         f"(err {r['baseline_error']:.2e}, {r['baseline_steps']} steps)   speedup {r['speedup']:5.1f}x")
        else:
            lines.append(f"{r['case']:<18} h={r['h']:<5} band={r['band_points']:>7}  "
                         f"{r['ns_per_point']:7.1f} ns/point   floor {r['floor_ns_per_point']:5.1f} ns/point "
                         f"({r['bytes_per_point']} B at {r['bandwidth_GBps']:.1f} GB/s)   "
                         f"ratio {r['ratio_to_floor']:5.1f}x   (vs its own {r['implementation_bytes_per_point']} B "
                         f"of traffic: {r['ratio_to_implementation_traffic']:4.1f}x)   "
                         f"[{r['threads']} threads, load {r['load_average']}]")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="cortexflow bench",
                                     description="Speed of the core against a baseline measured in the same run.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Prints a table, or one JSON object per line with --json.")
    parser.add_argument("--case", choices=["all", "sphere-heat", "beltrami-step", "channels", "tolerance"],
                        default="all", help="which case to run (default: sphere-heat, beltrami-step and channels)")
    parser.add_argument("--h", type=float, default=0.05, help="grid spacing (default 0.05)")
    parser.add_argument("--channels", type=int, nargs="+", default=[1, 3, 16, 64],
                        help="channel counts of the channels case (default 1 3 16 64)")
    parser.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    args = parser.parse_args(argv)
    if not (0 < args.h <= 0.2):
        parser.error(f"--h must be in (0, 0.2], got {args.h}")
    if any(m < 1 for m in args.channels):
        parser.error(f"--channels must be >= 1, got {args.channels}")
    rows = []
    if args.case in ("all", "sphere-heat"):
        rows.append(sphere_heat(args.h))
    bandwidth = copy_bandwidth() if args.case in ("all", "beltrami-step", "channels") else None
    if args.case in ("all", "beltrami-step"):
        rows.extend(beltrami_step(args.h, bandwidth=bandwidth))
    if args.case in ("all", "channels"):
        rows.extend(channel_costs(args.h, tuple(args.channels), bandwidth=bandwidth))
    if args.case == "tolerance":
        rows.extend(tolerance_choice(args.h))
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print(_table(rows))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
