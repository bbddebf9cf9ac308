"""Constrained regularization: residuals, the identity map of S^2, the paper's tangent field, fsaverage5.

Prints a table per experiment and one JSON line per measurement; writes the
figures of docs/constraints.md.

    python benchmarks/constraint_experiments.py                  # everything (a few minutes)
    python benchmarks/constraint_experiments.py --skip-fsaverage # the synthetic experiments only

The experiment functions are importable (the tests run them at small sizes).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cortexflow import Beltrami, BandedManifold, Heat, ImplicitManifold, regularize  # noqa: E402
from cortexflow.flows.constraints import Combined, Tangent, UnitNorm  # noqa: E402


def emit(kind, **fields):
    """One JSON line per measurement."""
    print(json.dumps({"experiment": kind, **fields}, default=float), flush=True)


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform unit vectors."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def angle_deg(a, b) -> np.ndarray:
    """Angle between the rows of a and b, in degrees."""
    c = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


# --- 1. residuals after every step ------------------------------------------------------------
def residual_case(domain: str, constraint_name: str, flow, h: float = 0.1, time_: float = 0.05, seed: int = 0):
    """Max constraint residual over all steps of a constrained run from noisy data.

    domain: 'sphere' (codimension 1) or 'circle' (codimension 2, in R^3).
    constraint_name: 'tangent', 'unit' or 'tangent+unit'.
    Returns (result, banded manifold, constraint).
    """
    manifold = ImplicitManifold.sphere() if domain == "sphere" else ImplicitManifold.circle()
    bm = BandedManifold.from_implicit(manifold, h, [-1, -1, -1], [1, 1, 1])
    constraint = {"tangent": Tangent(), "unit": UnitNorm(), "tangent+unit": Combined([Tangent(), UnitNorm()])}[
        constraint_name]
    p = bm.closest
    rng = np.random.default_rng(seed)
    if domain == "circle":
        u0 = np.stack([-p[:, 1], p[:, 0], 0 * p[:, 2]], axis=1)  # along the circle
    else:
        u0 = np.stack([-p[:, 1], p[:, 0], 0.5 + 0 * p[:, 2]], axis=1)  # not tangent, no zeros
    u0 = u0 + 0.2 * rng.standard_normal(u0.shape)
    res = regularize(bm, u0, flow, time_, constraint=constraint, scheme="euler")
    return res, bm, constraint


# --- 2. the identity map of S^2 as a unit direction field -------------------------------------
def identity_map_error(h: float, flow, time_: float = 0.1, constrained: bool = True, n_points: int = 2000):
    """Max |u(p) - p| at points p of S^2 after the flow from u = identity (under |u| = 1, or free)."""
    bm = BandedManifold.from_implicit(ImplicitManifold.sphere(), h, [-1, -1, -1], [1, 1, 1])
    u0 = bm.extend_function(lambda p: p)
    res = regularize(bm, u0, flow, time_, constraint=UnitNorm() if constrained else None)
    p = fibonacci_sphere(n_points)
    return float(np.max(np.linalg.norm(bm.sample(res.u, p) - p, axis=1))), res, len(bm)


# --- 3. the paper's experiment: a piecewise-smooth tangent field with a discontinuity ---------
D_EAST = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)
D_WEST = np.array([-1.0, 0.0, -1.0]) / np.sqrt(2.0)


def discontinuous_field(p, radius):
    """Tangent projection of D_EAST where x > 0 and of D_WEST where x < 0, on the sphere of that radius.

    On the upper half sphere its length is >= 1/sqrt(2) and its direction jumps by
    90 to 180 degrees across the half great circle x = 0.
    """
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    d = np.where(p[:, :1] > 0, D_EAST, D_WEST)
    return d - np.sum(d * n, axis=1, keepdims=True) * n


class HalfSphereField:
    """The paper's tangent-field experiment on the upper half sphere, in grid units.

    The sphere has radius 1/h and the grid spacing 1 (lengths in grid spacings,
    as on the paper's pixel grid), so beta = 6 means what it does there; on the
    unit sphere it would be beta = 6 h. Every band node gets Gaussian noise of
    standard deviation ``sigma`` per component; the constrained flows start from
    its tangent projection. Errors are measured at nearly uniform points of the
    half sphere z > 0.1 R, from the cubic interpolant of the band values.
    """

    def __init__(self, h: float = 0.07, sigma: float = 0.3, seed: int = 0, n_points: int = 6000):
        self.h, self.radius = h, 1.0 / h
        R = self.radius
        self.bm = BandedManifold.from_implicit(ImplicitManifold.sphere(R), 1.0, [-R] * 3, [R] * 3)
        rng = np.random.default_rng(seed)
        self.clean_band = self.bm.extend_function(lambda p: discontinuous_field(p, R))
        self.noisy = self.clean_band + sigma * rng.standard_normal(self.clean_band.shape)
        Tangent().newton(self.bm.closest, self.bm.normals, self.noisy)
        p = fibonacci_sphere(n_points)
        self.points = R * p[p[:, 2] > 0.1]
        self.clean = discontinuous_field(self.points, R)
        self.distance = R * np.arcsin(np.abs(self.points[:, 0]) / R)  # geodesic distance to the line x = 0
        self.smooth = self.distance > 0.3 * R
        z = np.linspace(0.2, 0.9, 40) * R
        self.line = np.stack([0 * z, np.sqrt(R * R - z * z), z], axis=1)

    def across(self, delta):
        """Points at geodesic distance delta on either side of the discontinuity."""
        a = delta / self.radius
        ex = np.array([self.radius, 0.0, 0.0])
        return np.cos(a) * self.line + np.sin(a) * ex, np.cos(a) * self.line - np.sin(a) * ex

    def metrics(self, u, delta: float = 1.5) -> dict:
        """Angular errors (deg) overall / smooth region / near the line, and the jump across it."""
        err = angle_deg(self.bm.sample(u, self.points), self.clean)
        plus, minus = self.across(delta)
        jump = angle_deg(self.bm.sample(u, plus), self.bm.sample(u, minus))
        return {"mean_error": float(err.mean()), "smooth_error": float(err[self.smooth].mean()),
                "near_error": float(err[self.distance < 3.0].mean()), "jump": float(jump.mean())}

    def exact_jump(self, delta: float = 1.5) -> float:
        plus, minus = self.across(delta)
        R = self.radius
        return float(angle_deg(discontinuous_field(plus, R), discontinuous_field(minus, R)).mean())

    def beltrami(self, beta: float = 6.0, time_: float = 5.0):
        return regularize(self.bm, self.noisy, Beltrami(beta), time_, constraint=Tangent(), scheme="euler",
                          record_energy=False)

    def isotropic_matched(self, target_smooth_error: float, max_time: float = 20.0):
        """Heat flow (tangent-constrained) until its smooth-region error drops to the target.

        If it never gets there (the blur of the edge spreads into the smooth region
        first), the run stops at its smallest smooth-region error.
        Returns (values, time, smooth-region error) of the state kept.
        """
        best = {"error": np.inf, "u": self.noisy, "time": 0.0}

        def stop(step, t, u):
            e = self.metrics(u)["smooth_error"]
            if e >= best["error"]:
                return True  # past its best
            best.update(error=e, u=u.copy(), time=t)
            return e <= target_smooth_error

        regularize(self.bm, self.noisy, Heat(), max_time, constraint=Tangent(), scheme="euler",
                   record_energy=False, callback=stop)
        return best["u"], best["time"], best["error"]


def half_sphere_figure(exp: HalfSphereField, fields: dict, path: Path, n_arrows: int = 400):
    """Quiver plots of the half sphere seen from above (orthographic projection on the xy plane)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R = exp.radius
    p = R * fibonacci_sphere(2 * n_arrows)
    p = p[p[:, 2] > 0.05 * R]
    clean = discontinuous_field(p, R)
    fig, axes = plt.subplots(1, len(fields), figsize=(3.3 * len(fields), 3.6))
    for ax, (title, u) in zip(axes, fields.items()):
        v = exp.bm.sample(u, p)
        err = angle_deg(v, clean)
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        q = ax.quiver(p[:, 0], p[:, 1], v[:, 0], v[:, 1], err, cmap="plasma", clim=(0, 45), scale=20,
                      width=0.007)
        ax.plot([0, 0], [-R, R], color="0.6", lw=0.8, ls="--")
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(title, fontsize=9)
    fig.colorbar(q, ax=axes, shrink=0.8, label="angular error (deg)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


# --- 4. a mesh: the noisy tangent gradient of a smooth map ----------------------------------
def smooth_map(p, scale):
    """f(p) = sin(x/s) cos(y/s) + sin(z/s) and its ambient gradient."""
    x, y, z = (p[:, i] / scale for i in range(3))
    f = np.sin(x) * np.cos(y) + np.sin(z)
    g = np.stack([np.cos(x) * np.cos(y), -np.sin(x) * np.sin(y), np.cos(z)], axis=1) / scale
    return f, g


def mesh_tangent_gradient(vertices, faces, spacing, scale, time_, *, sigma=0.5, unit="mm", seed=0,
                          name="mesh"):
    """Regularize the noisy tangent gradient of :func:`smooth_map` on a mesh, with and without Tangent().

    The noise is 3-D Gaussian (so the input is not tangent: it is projected at the
    vertices first, with a warning) of ``sigma`` times the RMS gradient length.
    Both results are projected onto the vertex tangent planes at the end. Errors are
    relative RMS errors at the vertices against the clean tangent gradient (``bias``:
    the same flow run on the clean field); ``normal_fraction`` is RMS(u . n) / RMS|u|
    at the vertices before the final projection. The first run includes the one-off
    estimate of the stable step (cached on the band).
    """
    import warnings

    from cortexflow.mesh import mesh_level_set, vertex_normals
    from cortexflow.mesh.transfer import band_to_vertices, vertex_to_band

    t0 = time.perf_counter()
    ls = mesh_level_set(vertices, faces, spacing, unit=unit, name=name)
    seconds_ls = time.perf_counter() - t0
    v, f = ls.vertices, ls.faces
    n = vertex_normals(v, f)
    _, g = smooth_map(v, scale)
    clean = g - np.sum(g * n, axis=1, keepdims=True) * n
    rms = np.sqrt(np.mean(np.sum(clean ** 2, axis=1)))
    rng = np.random.default_rng(seed)
    noisy = clean + sigma * rms * rng.standard_normal(clean.shape)
    tangent = Tangent()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        projected, before = tangent.project(noisy, v, n, what=f"{name}: noisy gradient")
    out = {"vertices": len(v), "band": len(ls.band), "spacing": spacing, "time": time_,
           "input_residual": before, "warned": any("violate" in str(w.message) for w in caught),
           "seconds_level_set": seconds_ls}

    def rel(u):
        return float(np.sqrt(np.mean(np.sum((u - clean) ** 2, axis=1))) / rms)

    def normal_fraction(u):
        return float(np.sqrt(np.mean(np.sum(u * n, axis=1) ** 2)) / np.sqrt(np.mean(np.sum(u ** 2, axis=1))))

    out["error_noisy"] = rel(projected)

    def run(u0, constraint):
        res = regularize(ls.manifold, vertex_to_band(ls, u0), Heat(), time_, constraint=constraint,
                         record_energy=False)
        u = band_to_vertices(ls, res.u)
        return res, u, tangent.project(u, v, n, warn_above=np.inf)[0]

    for label, constraint in (("constrained", tangent), ("free", None)):
        t0 = time.perf_counter()
        res, u, final = run(projected, constraint)
        out[f"seconds_{label}"] = time.perf_counter() - t0
        out[f"normal_fraction_{label}"] = normal_fraction(u)
        out[f"error_{label}"] = rel(final)
        out[f"bias_{label}"] = rel(run(clean, constraint)[2])  # the same flow on the clean field
        if constraint is not None:
            out["max_band_residual"] = float(res.residuals.max())
            out["steps"] = res.steps
            out["_result"] = (clean, projected, final)
    return out, ls


def load_fsaverage_pial_left():
    from nilearn import datasets

    part = datasets.load_fsaverage("fsaverage5")["pial"].parts["left"]
    return np.asarray(part.coordinates, dtype=float), np.asarray(part.faces, dtype=np.int64)


# --- driver ---------------------------------------------------------------------------------
def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-fsaverage", action="store_true")
    parser.add_argument("--figures", default=str(ROOT / "docs" / "figures"))
    args = parser.parse_args(argv)
    figures = Path(args.figures)
    figures.mkdir(parents=True, exist_ok=True)

    print("\n## residuals after every step (Euler, t = 0.05, h = 0.1, noisy start)")
    print(f"{'domain':8s} {'constraint':14s} {'flow':10s} {'steps':>5s} {'max residual':>13s}")
    for domain, names in (("sphere", ("tangent", "unit")), ("circle", ("tangent", "unit", "tangent+unit"))):
        for cname in names:
            for flow in (Heat(), Beltrami(1.0)):
                res, bm, _ = residual_case(domain, cname, flow)
                worst = float(res.residuals.max())
                print(f"{domain:8s} {cname:14s} {flow.name:10s} {res.steps:5d} {worst:13.2e}")
                emit("residuals", domain=domain, constraint=cname, flow=repr(flow), steps=res.steps,
                     max_residual=worst, h=0.1)

    print("\n## identity map of S^2 under |u| = 1 (t = 0.1): max |u(p) - p| on S^2")
    print(f"{'flow':22s} {'h':>6s} {'band':>7s} {'error':>10s} {'order':>6s} {'free flow':>10s}")
    for flow in (Heat(), Beltrami(1.0)):
        prev = None
        for h in (0.1, 0.07, 0.05):
            err, res, N = identity_map_error(h, flow)
            free, _, _ = identity_map_error(h, flow, constrained=False)
            order = np.log(prev[1] / err) / np.log(prev[0] / h) if prev else float("nan")
            print(f"{repr(flow):22s} {h:6.3f} {N:7d} {err:10.2e} {order:6.2f} {free:10.2e}")
            emit("identity_map", flow=repr(flow), h=h, band=N, error=err, order=order, unconstrained_error=free,
                 max_residual=float(res.residuals.max()))
            prev = (h, err)

    print("\n## paper's experiment: noisy discontinuous tangent field on the half sphere (grid units, h = 1/R)")
    exp = HalfSphereField(h=0.07)
    rows = {"clean (discretized)": exp.metrics(exp.clean_band), "noisy": exp.metrics(exp.noisy)}
    t0 = time.perf_counter()
    bel = exp.beltrami(6.0, 5.0)
    rows["Beltrami beta=6, t=5"] = exp.metrics(bel.u)
    iso_u, iso_t, _ = exp.isotropic_matched(rows["Beltrami beta=6, t=5"]["smooth_error"])
    rows[f"isotropic, t={iso_t:.2f} (matched/best)"] = exp.metrics(iso_u)
    rkl2 = regularize(exp.bm, exp.noisy, Heat(), iso_t, constraint=Tangent(), record_energy=False)
    rows[f"isotropic RKL2 steps, t={iso_t:.2f}"] = exp.metrics(rkl2.u)
    print(f"exact jump at +-1.5 h: {exp.exact_jump():.1f} deg; band {len(exp.bm)} nodes; "
          f"max residual Beltrami {bel.residuals.max():.1e}; "
          f"{time.perf_counter() - t0:.1f} s")
    print(f"{'field':34s} {'mean err':>9s} {'smooth':>7s} {'near':>7s} {'jump':>7s}")
    for label, m in rows.items():
        print(f"{label:34s} {m['mean_error']:9.2f} {m['smooth_error']:7.2f} {m['near_error']:7.2f} "
              f"{m['jump']:7.1f}")
        emit("half_sphere", field=label, exact_jump=exp.exact_jump(), band=len(exp.bm), **m)
    half_sphere_figure(exp, {"clean": exp.clean_band, "noisy (sigma = 0.3)": exp.noisy,
                             "Beltrami beta = 6": bel.u, f"isotropic, t = {iso_t:.2f}": iso_u},
                       figures / "constraints_half_sphere.png")

    if args.skip_fsaverage:
        return
    print("\n## fsaverage5 left pial (mm): noisy tangent gradient of f = sin(x/s)cos(y/s) + sin(z/s), s = 20 mm")
    v, f = load_fsaverage_pial_left()
    out, ls = mesh_tangent_gradient(v, f, spacing=1.0, scale=20.0, time_=4.0, name="fsaverage5 pial left")
    clean, noisy, final = out.pop("_result")
    for key, value in out.items():
        print(f"  {key:24s} {value}")
    emit("fsaverage5_tangent_gradient", **out)
    from cortexflow.viz.figures import save, surface_maps_figure

    rms = np.sqrt(np.mean(np.sum(clean ** 2, axis=1)))
    maps = {"|noisy - clean| / rms": np.linalg.norm(noisy - clean, axis=1) / rms,
            "|regularized - clean| / rms": np.linalg.norm(final - clean, axis=1) / rms}
    save(surface_maps_figure(ls.vertices, ls.faces, maps, cmap="magma_r", symmetric=False,
                             title="fsaverage5: error of the tangent gradient (heat, Tangent(), t = 4 mm^2)"),
         figures / "constraints_fsaverage5.png")


if __name__ == "__main__":
    main()
