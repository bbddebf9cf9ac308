"""Denoise cortical thickness on fsaverage5: heat vs Beltrami vs clean map.

Adds Gaussian noise of known size to nilearn's fsaverage5 thickness map, regularizes it with
the heat flow and the Beltrami flow on the cortex's level set, and prints the error of each
against the clean map. Only public steps are used.

    python pipelines/thickness_denoise.py [OUT_DIR]
"""
import sys
from pathlib import Path

import numpy as np

from cortexflow import figures
from cortexflow.pipeline import Regularizer, build_levelset, load_mesh, load_values


def main(out_dir="."):
    out_dir = Path(out_dir)
    mesh = load_mesh("fsaverage5:pial_left")
    clean = load_values("fsaverage5:thickness_left", mesh)[0]            # (V, 1), mm
    rng = np.random.default_rng(0)
    noisy = clean + rng.normal(scale=0.5, size=clean.shape)              # 0.5 mm noise
    levelset = build_levelset(mesh, spacing=2.0)
    results = {"noisy": noisy}
    for label, flow, kw in (("heat", "heat", {}), ("beltrami", "beltrami", {"beta": 2.0})):
        results[label], _ = Regularizer(levelset, flow, time=4.0, **kw)(noisy)
    print(f"{'map':10s} {'RMS error vs clean (mm)':>24s}")
    for label, values in results.items():
        print(f"{label:10s} {np.sqrt(np.mean((values - clean) ** 2)):24.4f}")
    fig = figures.surface_maps_figure(mesh.vertices, mesh.faces,
                                      {"clean": clean[:, 0], **{k: v[:, 0] for k, v in results.items()}},
                                      cmap="viridis", unit="mm", title="fsaverage5 thickness")
    print("figure:", figures.save(fig, out_dir / "thickness_denoise.png"))


if __name__ == "__main__":
    main(*sys.argv[1:])
