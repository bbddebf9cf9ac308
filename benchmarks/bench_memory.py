"""Memory of a flow per band node and channel, and the estimate the runs check before building.

    python benchmarks/bench_memory.py                      # icosphere of radius 50 mm, h = 1.5 mm
    python benchmarks/bench_memory.py --spacing 1.0 --channels 1 4 16

For each flow and channel count: the band's node count against the estimate of
cortexflow.mesh.budget (area / h^2 x 2 x half-width), and the peak of the arrays allocated
while the flow runs (numpy's allocations, traced by tracemalloc) per node and channel,
which FLOW_BYTES_PER_NODE_CHANNEL must cover. Prints a table, then one JSON object per case.
"""
from __future__ import annotations

import argparse
import json
import tracemalloc

import numpy as np


def main(argv=None):
    from cortexflow.flows import flow_from_name
    from cortexflow.mesh import Mesh
    from cortexflow.mesh.budget import (FLOW_BYTES_PER_NODE_CHANNEL, SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL,
                                        memory_estimate)
    from cortexflow.mesh.parts import surface_level_set
    from cortexflow.mesh.smoothing import regularize_vertices
    from data_synth.surfaces import icosphere

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacing", type=float, default=1.5)
    parser.add_argument("--channels", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--flows", nargs="+", default=["heat", "beltrami", "tv"])
    args = parser.parse_args(argv)
    v, f = icosphere(4, radius=50.0)
    ls = surface_level_set(Mesh(v, f, "mm", "icosphere"), args.spacing)
    estimate = memory_estimate(v, f, args.spacing)
    rows = []
    for name in args.flows:
        for m in args.channels:
            frames = np.random.default_rng(0).standard_normal((1, len(v), m))
            regularize_vertices(ls, frames, flow_from_name(name), 1.0)  # compiles the kernels first
            tracemalloc.start()
            _, (result,) = regularize_vertices(ls, frames, flow_from_name(name), 1.0)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            rows.append({"flow": name, "channels": m, "spacing": args.spacing, "nodes": ls.band_size,
                         "nodes_estimated": round(estimate.nodes), "peak_bytes": peak,
                         "bytes_per_node_channel": peak / ls.band_size / m,
                         "scheme": result.scheme,
                         "estimate_bytes_per_node_channel": SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL
                         if result.scheme == "semi-implicit" else FLOW_BYTES_PER_NODE_CHANNEL})
    print(f"{'flow':<10}{'channels':>9}{'nodes':>10}{'estimated':>11}{'B/node/channel':>16}{'estimate':>10}")
    for r in rows:
        print(f"{r['flow']:<10}{r['channels']:>9}{r['nodes']:>10}{r['nodes_estimated']:>11}"
              f"{r['bytes_per_node_channel']:>16.1f}{r['estimate_bytes_per_node_channel']:>10}")
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
