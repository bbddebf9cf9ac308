"""Regularize a tangent vector field on the cortex (vector Beltrami flow, m = 3 channels).

The ground truth is a smooth tangent field, the tangential part of a constant direction
(v = e - (e.n) n, n the outward vertex normal of fsaverage5's pial surface). Noise is added in
the tangent planes; the three components are regularized together by the vector Beltrami flow
(which aligns the channels' gradients) under the tangent constraint (paper section 4: the
velocity is projected on the tangent space and the values pulled back after every step).
Prints the mean angle to the truth before and after, and writes HDF5 + report.

    python pipelines/vector_field.py [OUT_DIR]
"""
import sys
from pathlib import Path

import numpy as np

from cortexflow.mesh import vertex_normals
from cortexflow.pipeline import (ComputedMap, OutputFile, Regularizer, StoredMap, build_levelset, load_mesh, render,
                                 write_maps)


def tangential(v, normals):
    """The part of vectors (V, 3) in the tangent planes of unit normals (V, 3)."""
    return v - np.sum(v * normals, axis=1, keepdims=True) * normals


def mean_angle(a, b):
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300)
    return float(np.degrees(np.mean(np.arccos(np.clip(cos, -1, 1)))))


def main(out_dir="."):
    out = Path(out_dir) / "vector_field.h5"
    mesh = load_mesh("fsaverage5:pial_left")
    normals = vertex_normals(mesh.vertices, mesh.faces)
    truth = tangential(np.tile([0.0, 0.0, 1.0], (len(mesh.vertices), 1)), normals)
    rng = np.random.default_rng(0)
    noisy = tangential(truth + rng.normal(scale=0.3, size=truth.shape), normals)
    levelset = build_levelset(mesh, spacing=2.0)
    step = Regularizer(levelset, "beltrami", time=8.0, beta=1.0, constraint="tangent")
    file = OutputFile(out, "vector-field-example", {"example": "pipelines/vector_field.py"}, mesh, 1, overwrite=True)
    stored = [StoredMap("truth", "", "synthetic", {}, 3, block=lambda a, b: truth[None]),
              StoredMap("noisy", "", "synthetic", {"noise": 0.3}, 3, block=lambda a, b: noisy[None])]
    write_maps(file, stored, ComputedMap("regularized", "", "regularize", step.parameters, step, lambda i: noisy),
               quiet=True)
    from cortexflow.io import read

    regularized = read(out).maps["regularized"].data[0]
    print(f"mean angle to the truth: noisy {mean_angle(noisy, truth):.1f} deg, "
          f"regularized {mean_angle(regularized, truth):.1f} deg")
    made = render(out, title="Tangent vector field on fsaverage5")
    print("wrote", out, "and", made["report"])


if __name__ == "__main__":
    main(*sys.argv[1:])
