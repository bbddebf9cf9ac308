"""The paper's image experiments, reproduced: a colour image on a surface with beta = 0.5 vs 6,
and a grey image on the brain surface with beta = 6 (Shafrir, Sochen, Deriche, section 6).
The colour image is scikit-image's coffee on a sphere (the paper used a teapot); the grey image
a checkerboard carried to fsaverage5's pial surface through its registration sphere.

    python benchmarks/paper_experiments.py [--figures docs/figures] [--quick]

Prints a table and one JSON object per line; writes two PNG figures. (The third experiment,
the half-sphere tangent field, is ``benchmarks/constraint_experiments.py``.)

Scale: as on the paper's pixel grids, the grid spacing is the unit of length (1 "pixel"), and
image values are in [0, 1]; beta is then the same number as the paper's.

Measures (on the surface, against the clean image):
- error: RMS of u - clean over the surface;
- noise: RMS of u - clean where the clean image is smooth (its gradient is in the lowest 50%);
- edge retention: mean |grad u| over the strongest 10% clean edges divided by the same for the
  clean image (1 = edges as sharp as the clean image's, 0 = flat).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import cortexflow as cf


def _equirectangular(image, theta, phi):
    """Bilinear samples of an (H, W[, C]) image at polar angle theta in [0, pi], longitude phi in [-pi, pi)."""
    from scipy import ndimage

    image = np.asarray(image, dtype=float)
    if image.ndim == 2:
        image = image[:, :, None]
    rows = theta / np.pi * (image.shape[0] - 1)
    cols = (phi + np.pi) / (2 * np.pi) * (image.shape[1] - 1)
    return np.stack([ndimage.map_coordinates(image[:, :, c], [rows, cols], order=1, mode="nearest")
                     for c in range(image.shape[2])], axis=-1)


def _angles(points):
    r = np.linalg.norm(points, axis=1)
    return np.arccos(np.clip(points[:, 2] / r, -1, 1)), np.arctan2(points[:, 1], points[:, 0])


def _measures(u, clean, grad_u, grad_clean):
    strength = np.linalg.norm(grad_clean.reshape(len(grad_clean), -1), axis=1)
    smooth = strength <= np.quantile(strength, 0.5)
    edges = strength >= np.quantile(strength, 0.9)
    mag = np.linalg.norm(grad_u.reshape(len(grad_u), -1), axis=1)
    return {"error": float(np.sqrt(np.mean((u - clean) ** 2))),
            "noise": float(np.sqrt(np.mean((u - clean)[smooth] ** 2))),
            "edge_retention": float(mag[edges].mean() / strength[edges].mean())}


def colour_image_on_a_sphere(radius=30.0, sigma=0.1, time_=0.75, seed=0):
    """Colour image (scikit-image's coffee) on a sphere; noisy; Beltrami beta = 0.5 and 6, same time."""
    from skimage import data, transform

    lat = int(round(np.pi * radius))
    image = transform.resize(data.coffee(), (lat, 2 * lat), anti_aliasing=True)
    sphere = cf.ImplicitManifold.sphere(radius=radius)
    bm = cf.BandedManifold.from_implicit(sphere, 1.0, [-radius] * 3, [radius] * 3)
    theta_b, phi_b = _angles(bm.closest)
    clean_band = _equirectangular(image, theta_b, phi_b)
    rng = np.random.default_rng(seed)
    noisy = bm.extend(clean_band + sigma * rng.standard_normal(clean_band.shape))
    # Evaluate on a latitude-longitude grid away from the poles (the unwrapped figure).
    th, ph = np.meshgrid(np.linspace(0.15 * np.pi, 0.85 * np.pi, lat), np.linspace(-np.pi, np.pi, 2 * lat,
                                                                                    endpoint=False), indexing="ij")
    pts = radius * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    clean_grid = _equirectangular(image, th.ravel(), ph.ravel())

    def grid_gradient(values):
        img = values.reshape(th.shape + (3,))
        d_th = np.gradient(img, axis=0) / (radius * (th[1, 0] - th[0, 0]))
        d_ph = np.gradient(img, axis=1) / (radius * np.sin(th)[..., None] * (ph[0, 1] - ph[0, 0]))
        return np.stack([d_th, d_ph], -1).reshape(len(pts), -1)

    g_clean = grid_gradient(clean_grid)
    rows = []
    panels = {"clean": clean_grid, "noisy": bm.sample(noisy, pts)}
    rows.append({"experiment": "colour-sphere", "method": "noisy", "band_points": len(bm),
                 **_measures(panels["noisy"], clean_grid, grid_gradient(panels["noisy"]), g_clean)})
    for beta in (0.5, 6.0):
        start = time.perf_counter()
        res = cf.regularize(bm, noisy, cf.Beltrami(beta), time_, record_energy=True)
        values = bm.sample(res.u, pts)
        panels[f"Beltrami beta={beta:g}"] = values
        rows.append({"experiment": "colour-sphere", "method": f"beltrami beta={beta:g}", "time": time_,
                     "seconds": time.perf_counter() - start, "steps": res.steps,
                     "energy_monotone": bool(np.all(np.diff(res.energies) <= 0)),
                     **_measures(values, clean_grid, grid_gradient(values), g_clean)})
    return rows, panels, th.shape


def grey_image_on_the_brain(sigma=0.15, time_=1.0, spacing=1.0, seed=0):
    """Grey image (a checkerboard of 8 x 16 fields in the sphere's angles, 0.2 / 0.8) on fsaverage5's
    left pial surface through its registration sphere; beta = 6 against the heat flow, same time."""
    import igl
    from nilearn import datasets

    from cortexflow.mesh import smooth_vertex_values

    fs = datasets.load_fsaverage("fsaverage5")
    pial = fs["pial"].parts["left"]
    sphere = fs["sphere"].parts["left"]
    vertices, faces = np.asarray(pial.coordinates, float), np.asarray(pial.faces, np.int64)
    theta, phi = _angles(np.asarray(sphere.coordinates, float))
    fields = (np.floor(theta / np.pi * 8) + np.floor((phi + np.pi) / (2 * np.pi) * 16)) % 2
    clean = 0.2 + 0.6 * fields
    rng = np.random.default_rng(seed)
    noisy = clean + sigma * rng.standard_normal(clean.shape)
    G = igl.grad(vertices, faces)

    def vertex_gradient(values):
        per_face = (G @ values).reshape(3, -1).T  # (F, 3) gradient per face
        acc = np.zeros((len(vertices), 3))
        np.add.at(acc, faces.ravel(), np.repeat(per_face, 3, axis=0))
        return acc / np.bincount(faces.ravel(), minlength=len(vertices))[:, None]

    g_clean = vertex_gradient(clean)
    rows = [{"experiment": "grey-brain", "method": "noisy", **_measures(noisy, clean, vertex_gradient(noisy), g_clean)}]
    maps = {"clean": clean, "noisy": noisy}
    for label, flow in (("heat", "heat"), ("beltrami beta=6", "beltrami")):
        start = time.perf_counter()
        out, info = smooth_vertex_values(vertices, faces, noisy, flow, time=time_, spacing=spacing, beta=6.0)
        values = out[0, :, 0]
        maps[label] = values
        rows.append({"experiment": "grey-brain", "method": label, "time": time_, "spacing": spacing,
                     "band_points": info["band_size"], "seconds": time.perf_counter() - start,
                     **_measures(values, clean, vertex_gradient(values), g_clean)})
    return rows, maps, (vertices, faces)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--figures", type=Path, default=None, help="directory for the PNG figures")
    parser.add_argument("--quick", action="store_true", help="a smaller sphere and a coarser brain grid")
    args = parser.parse_args(argv)
    rows_a, panels, shape = colour_image_on_a_sphere(radius=16.0 if args.quick else 30.0)
    rows_b, maps, (vertices, faces) = grey_image_on_the_brain(spacing=1.5 if args.quick else 1.0)
    rows = rows_a + rows_b
    print(f"{'experiment':<14} {'method':<20} {'error':>7} {'noise':>7} {'edges':>6}")
    for r in rows:
        print(f"{r['experiment']:<14} {r['method']:<20} {r['error']:7.4f} {r['noise']:7.4f} {r['edge_retention']:6.3f}")
    for r in rows:
        print(json.dumps(r))
    if args.figures is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from cortexflow import figures

        args.figures.mkdir(parents=True, exist_ok=True)
        fig, axes = plt.subplots(2, 2, figsize=(10, 5.4))
        for ax, (name, values) in zip(axes.ravel(), panels.items()):
            ax.imshow(np.clip(values.reshape(shape + (3,)), 0, 1))
            ax.set_title(name, fontsize=10)
            ax.set_axis_off()
        fig.suptitle("Colour image on a sphere (unwrapped, latitudes 27-153 deg): Beltrami, same time")
        fig.tight_layout()
        fig.savefig(args.figures / "paper_colour_sphere.png", dpi=110)
        fig = figures.surface_maps_figure(vertices, faces, maps, views=("lateral",), cmap="gray", symmetric=False,
                                          title="heat vs Beltrami beta=6")
        fig.savefig(args.figures / "paper_grey_brain.png", dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
