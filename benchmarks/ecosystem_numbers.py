"""The numbers docs/ecosystem.md quotes, measured: python benchmarks/ecosystem_numbers.py [--frames 3000].

1. heat inside a mask (upper unit hemisphere, P2(z), t = 0.05) against exp(-6 t) P2: relative error per grid;
2. the coregistration check on fsaverage5: median sensor distance to MNE's fsaverage head, right and wrong frame;
3. fsaverage5:cortex: the vertices it leaves out per hemisphere;
4. peak resident memory of exporting a long two-hemisphere map, per format (each in a fresh process).

Prints a table per item and one JSON line per measurement.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def masked_heat():
    from cortexflow.flows import Heat
    from cortexflow.mesh import Mesh, regularize_vertices, surface_level_set
    from data_synth.surfaces import icosphere

    rows = []
    for level, h in ((3, 0.1), (4, 0.05), (5, 0.025)):
        v, f = icosphere(level, radius=1.0)
        ls = surface_level_set(Mesh(v, f, "m", "sphere"), h)
        mask = v[:, 2] >= -1e-9
        p2 = (3 * v[:, 2] ** 2 - 1) / 2
        out, _ = regularize_vertices(ls.with_mask(mask), np.where(mask, p2, 10.0)[None, :, None], Heat(), 0.05)
        exact = np.exp(-0.3) * p2
        rows.append({"item": "masked heat", "spacing": h, "vertices": len(v),
                     "relative_error": float(np.abs(out[0, mask, 0] - exact[mask]).max() / np.abs(exact).max())})
    return rows


def scalp_check():
    from cortexflow.pipeline.steps import load_mesh
    from cortexflow.sensors import check_coregistration, fsaverage_scalp, read_montage

    mesh = load_mesh("fsaverage5:pial")
    biosemi = read_montage("biosemi64")
    right = read_montage("fsaverage_1005").pick(biosemi.names)
    rows = []
    for name, montage in (("fsaverage_1005", right), ("biosemi64", biosemi)):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rep = check_coregistration(montage, mesh.vertices, mesh.faces, scalp=fsaverage_scalp())
        rows.append({"item": "scalp check", "montage": name,
                     "median_to_scalp_mm": float(1e3 * np.median(rep.scalp_distances)),
                     "max_to_scalp_mm": float(1e3 * rep.scalp_distances.max()), "flagged": bool(rep.warnings)})
    rows.append({"item": "scalp check", "montage": "biosemi64 vs fsaverage_1005",
                 "median_offset_mm": float(1e3 * np.median(np.linalg.norm(biosemi.positions - right.positions,
                                                                           axis=1)))})
    return rows


def cortex_mask():
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from cortexflow.pipeline.steps import load_mask, load_mesh

    mesh = load_mesh("fsaverage5:white")
    mask = load_mask("fsaverage5:cortex", mesh)
    rows = []
    for h, part in (("left", slice(0, 10242)), ("right", slice(10242, 20484))):
        out = ~mask[part]
        faces = mesh.faces[np.all((mesh.faces >= part.start) & (mesh.faces < part.stop), axis=1)] - part.start
        edges = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        edges = edges[out[edges[:, 0]] & out[edges[:, 1]]]
        graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(out),) * 2)
        labels = connected_components(graph, directed=False)[1][out]
        rows.append({"item": "fsaverage5:cortex", "hemisphere": h, "left_out": int(out.sum()), "vertices": len(out),
                     "largest_region": int(np.bincount(labels).max())})
    return rows


# the process's own high-water mark (VmHWM; getrusage's maxrss would carry the parent's across exec)
_MEASURE = """
import sys, time
from cortexflow.io.export import export_map
start = time.perf_counter()
export_map(sys.argv[1], None, sys.argv[2], sys.argv[3])
seconds = time.perf_counter() - start
hwm = [line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM")][0]
print(int(hwm) / 1024, seconds)
"""


def export_memory(frames):
    from nilearn import datasets

    from cortexflow.io import Writer

    pial = datasets.load_fsaverage("fsaverage5")["pial"]
    vs = [np.asarray(pial.parts[h].coordinates, dtype=float) for h in ("left", "right")]
    fs = [np.asarray(pial.parts[h].faces) for h in ("left", "right")]
    V = np.vstack(vs)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "long.h5"
        with Writer(path, key="bench", config={"mesh": {"path": "fsaverage5:pial"}}, dtype="float32") as w:
            w.write_surface(V, np.vstack([fs[0], fs[1] + len(vs[0])]), parts=(["left", "right"],
                                                                              np.repeat([0, 1], len(vs[0]))))
            w.write_times(np.arange(frames) / 500.0)
            w.create_map("regularized", frames, len(V), 1, unit="V", step="regularize")
            rng = np.random.default_rng(0)
            for s in range(0, frames, 500):
                k = min(500, frames - s)
                w.write_frames("regularized", s, 1e-6 * rng.standard_normal((k, len(V), 1)).astype(np.float32))
            w.mark_ready()
            w.finish()
        size = path.stat().st_size / 2**20
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        for fmt in ("gifti", "mgh", "cifti", "stc", "npy"):
            run = subprocess.run([sys.executable, "-c", _MEASURE, str(path), fmt, str(Path(d) / "out")],
                                 capture_output=True, text=True, env=env, check=True)
            rss, seconds = map(float, run.stdout.split()[-2:])
            rows.append({"item": "export memory", "format": fmt, "frames": frames, "vertices": len(V),
                         "map_MiB": round(size, 1), "peak_rss_MiB": round(rss, 1), "seconds": round(seconds, 2)})
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000, help="frames of the long map (default 3000)")
    args = parser.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores")
    for rows in (masked_heat(), scalp_check(), cortex_mask(), export_memory(args.frames)):
        keys = [k for k in rows[0] if k != "item"]
        print(f"\n{rows[0]['item']}\n" + " | ".join(keys))
        for r in rows:
            print(" | ".join(str(r.get(k, "")) for k in keys))
        for r in rows:
            print(json.dumps(r))


if __name__ == "__main__":
    main()
