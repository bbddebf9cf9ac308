"""The memory estimate made before a level set is built: its node count and flow memory hold up against
the real ones, and a run over the limit is refused with a spacing that fits."""
import tracemalloc

import numpy as np
import pytest

from cortexflow.flows import Heat
from cortexflow.mesh import Mesh, surface_level_set
from cortexflow.mesh.budget import MemoryLimitError, memory_estimate
from cortexflow.mesh.smoothing import regularize_vertices
from data_synth.surfaces import icosphere


@pytest.fixture(scope="module")
def sphere():
    v, f = icosphere(3, radius=50.0)
    return Mesh(v, f, "mm", "sphere")


@pytest.mark.parametrize("spacing", [4.0, 2.5])
def test_estimated_nodes_and_flow_memory_hold(sphere, spacing):
    ls = surface_level_set(sphere, spacing)
    est = memory_estimate(sphere.vertices, sphere.faces, spacing, channels=4)
    assert 0.9 < est.nodes / ls.band_size < 1.1
    frames = np.random.default_rng(0).standard_normal((1, len(sphere.vertices), 4))
    regularize_vertices(ls, frames, Heat(), 1.0)  # compiled before measuring
    tracemalloc.start()
    regularize_vertices(ls, frames, Heat(), 1.0)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    flow_part = est.nodes * (est.per_node() - 160)
    assert peak <= flow_part <= 2 * peak


def test_over_the_limit_is_refused_with_a_spacing_that_fits(sphere):
    est = memory_estimate(sphere.vertices, sphere.faces, 0.5)
    limit = est.bytes / 10
    with pytest.raises(MemoryLimitError, match="or coarser fits") as info:
        surface_level_set(sphere, 0.5, max_memory=limit)
    fits = float(str(info.value).split("a spacing of ")[1].split(" ")[0])
    assert memory_estimate(sphere.vertices, sphere.faces, fits * 1.001).bytes <= limit
    assert memory_estimate(sphere.vertices, sphere.faces, fits * 0.95).bytes > limit


def test_a_mesh_in_the_wrong_unit_gets_a_hint(sphere):
    metres = Mesh(sphere.vertices / 1000.0, sphere.faces, "mm", "sphere-in-metres")
    with pytest.raises(MemoryLimitError, match="if the coordinates are in m, pass unit='m'"):
        surface_level_set(metres, 1e-5, max_memory=1e9)
