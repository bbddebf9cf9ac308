"""Grids and narrow bands: indexing, neighbour tables, closure, memory proportional to the band."""
import tracemalloc

import numpy as np
import pytest

import cortexflow as cf
from cortexflow.core import Band, Grid, StencilError
from cortexflow.core import InterpolationPlan, required_half_width


def test_grid_indexing_round_trip_with_per_axis_spacing():
    grid = Grid([0.0, -1.0, 2.0], [0.1, 0.2, 0.05], [7, 5, 11])
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(0, s, 50) for s in grid.shape], axis=1)
    assert np.array_equal(grid.multi_index(grid.flat_index(idx)), idx)
    assert np.allclose(grid.coordinates(idx), grid.origin + idx * grid.spacing)


def test_grid_rejects_bad_parameters():
    with pytest.raises(ValueError, match="spacing"):
        Grid([0, 0], [0.1, -0.1], [3, 3])
    with pytest.raises(ValueError, match="shape"):
        Grid([0, 0], 0.1, [3])


@pytest.mark.parametrize("n", [2, 3, 4])
def test_neighbor_table_matches_brute_force(n):
    grid = Grid(np.zeros(n), 1.0, [6] * n)
    rng = np.random.default_rng(n)
    flat = rng.choice(6 ** n, size=6 ** n // 2, replace=False)
    band = Band(grid, flat)
    members = set(band.flat.tolist())
    for p in rng.choice(len(band), min(40, len(band)), replace=False):
        for d in range(n):
            for side, step in ((0, -1), (1, 1)):
                idx = band.index[p].copy()
                idx[d] += step
                expected = -1
                if 0 <= idx[d] < 6 and int(grid.flat_index(idx)) in members:
                    expected = int(np.searchsorted(band.flat, grid.flat_index(idx)))
                assert band.neighbors[p, 2 * d + side] == expected


def test_full_stencil_masks_on_a_box_with_a_hole():
    grid = Grid([0, 0, 0], 1.0, [7, 7, 7])
    index = grid.multi_index(np.arange(343))
    hole = np.array([3, 3, 3])
    band = Band(grid, np.flatnonzero(np.any(index != hole, axis=1)))  # every node but the centre
    one = band.has_full_stencil(1)
    two = band.has_full_stencil(2)
    interior = np.all((band.index >= 1) & (band.index <= 5), axis=1)
    offset = band.index - hole
    axis_neighbour = np.sum(np.abs(offset), axis=1) == 1  # the hole is one of their axis neighbours
    diagonal = (np.sum(np.abs(offset), axis=1) == 2) & (np.max(np.abs(offset), axis=1) == 1)  # x + e_d +- e_d'
    assert np.array_equal(one, interior & ~axis_neighbour)
    assert np.array_equal(two, interior & ~axis_neighbour & ~diagonal)
    assert axis_neighbour.sum() == 6 and diagonal.sum() == 12


def test_interpolation_plan_reproduces_cubics_exactly():
    grid = Grid([-1, -1, -1], 0.1, [21, 21, 21])
    band = Band(grid, np.arange(np.prod(grid.shape)))
    rng = np.random.default_rng(3)
    targets = rng.uniform(-0.7, 0.7, (200, 3))
    x = band.points
    f = lambda p: 1 + p[:, 0] ** 3 - 2 * p[:, 1] ** 2 * p[:, 2] + p[:, 0] * p[:, 1] * p[:, 2] ** 3
    plan = InterpolationPlan.build(band, targets)
    assert np.max(np.abs(plan.apply(f(x)) - f(targets))) < 1e-12


@pytest.mark.parametrize("n", [2, 3, 4])
def test_multilinear_extension_is_exact_for_multilinear_data_and_second_order(n):
    """The preconditioners' extension: the interpolant over the central cell (n = 3 has its own unrolled
    branch), which products of affine functions of each axis determine uniquely."""
    rng = np.random.default_rng(n)
    coefficients = rng.standard_normal((n, 2))
    multilinear = lambda p: np.prod(coefficients[:, 0] + coefficients[:, 1] * p, axis=1)
    smooth = lambda p: np.sin(2 * p[:, 0] + p[:, 1]) * np.cos(np.sum(p[:, 1:], axis=1))
    errors = []
    for h in (0.2, 0.1):
        size = int(round(2 / h)) + 1
        grid = Grid([-1.0] * n, h, [size] * n)
        band = Band(grid, np.arange(np.prod(grid.shape)))
        targets = rng.uniform(-0.5, 0.5, (300, n))
        plan = InterpolationPlan.build(band, targets)
        values = np.column_stack([multilinear(band.points), smooth(band.points)])
        got = plan.apply_multilinear(values, np.empty((300, 2)))
        assert np.max(np.abs(got[:, 0] - multilinear(targets))) < 1e-12
        errors.append(np.max(np.abs(got[:, 1] - smooth(targets))))
    assert 1.8 < np.log2(errors[0] / errors[1]) < 2.3


def test_plan_outside_band_raises_a_clear_error():
    sphere = cf.ImplicitManifold.sphere()
    bm = cf.BandedManifold.from_implicit(sphere, 0.2, [-1] * 3, [1] * 3)
    with pytest.raises(StencilError, match="not inside the band"):
        bm.sample(np.zeros(len(bm)), [[0.0, 0.0, 0.0]])


def test_band_of_a_4d_manifold_does_not_depend_on_the_box():
    """Memory and point count follow the band, not the bounding box (the dense 4-D grid is never allocated)."""
    torus = cf.ImplicitManifold.clifford_torus()
    peaks, sizes = [], []
    for box in (1.0, 4.0):  # the dense grid grows 256x between the two boxes
        tracemalloc.start()
        bm = cf.BandedManifold.from_implicit(torus, 0.25, [-box] * 4, [box] * 4, hops=1)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        sizes.append(len(bm))
    assert sizes[0] == sizes[1]
    assert peaks[1] < 1.5 * peaks[0]
    assert peaks[1] / sizes[1] < 8192  # bytes per band point, whatever the box


def test_band_contains_exactly_the_nodes_within_the_half_width():
    sphere = cf.ImplicitManifold.sphere(radius=0.8, center=[0.1, 0.0, -0.05])
    h = 0.1
    bm = cf.BandedManifold.from_implicit(sphere, h, [-1] * 3, [1] * 3, hops=1)
    grid = bm.band.grid
    all_idx = np.stack(np.meshgrid(*[np.arange(s) for s in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    dist = sphere.distance(grid.coordinates(all_idx))
    expected = np.sort(grid.flat_index(all_idx[dist <= required_half_width(3, 1) * h]))
    assert np.array_equal(bm.band.flat, expected)


@pytest.mark.parametrize("m", [1, 3, 20])
def test_unrolled_3d_extension_equals_the_generic_kernel_and_is_channel_count_independent(m):
    from cortexflow.kernels.extension import extend, extend_3d

    bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.1, [-1] * 3, [1] * 3, hops=1)
    values = np.random.default_rng(m).standard_normal((len(bm), m))
    plan = bm.plan
    no_rows, no_weights = np.zeros(0, dtype=np.int32), np.zeros((0, 0))
    a, b = np.empty_like(values), np.empty_like(values)
    extend(values, plan.line_start, plan.frac, no_rows, no_weights, a)
    extend_3d(values, plan.line_start, plan.frac, no_rows, no_weights, b)
    assert np.max(np.abs(a - b)) < 1e-13
    # One channel at a time (the scalar loop) gives the same bits as all together (the channel loop).
    for j in range(m):
        single = np.empty((len(bm), 1))
        extend_3d(np.ascontiguousarray(values[:, j:j + 1]), plan.line_start, plan.frac, no_rows, no_weights, single)
        assert np.array_equal(single[:, 0], b[:, j])


def _two_sheet_box(n):
    """A full box band, tags +e_0 on nodes with x_0 < 0.05 and -e_0 beyond (two 'sheets')."""
    grid = Grid([-1.0] * n, 0.1, [21] * n)
    band = Band(grid, np.arange(np.prod(grid.shape)))
    tags = np.zeros((len(band), n))
    tags[:, 0] = np.where(band.points[:, 0] < 0.05, 1.0, -1.0)
    return band, tags


@pytest.mark.parametrize("n", [2, 3])
def test_tag_fallback_is_exact_for_quadratics_and_never_reads_the_other_sheet(n):
    band, tags = _two_sheet_box(n)
    x = band.points
    other = tags[:, 0] < 0
    rng = np.random.default_rng(n)
    # Targets on the first sheet whose stencils cross the cut at x_0 = 0.05: three layers of
    # the first sheet in the stencil determine a quadratic; two (the last cell) a function
    # linear across the cut and quadratic along it.
    cases = [((-0.1, 0.0), lambda p: 1 + p[:, 0] - 2 * p[:, 1] ** 2 + 3 * p[:, 0] * p[:, -1] + p[:, 0] ** 2),
             ((0.0, 0.04), lambda p: 1 + p[:, 0] - 2 * p[:, 1] ** 2 + 3 * p[:, 0] * p[:, -1])]
    for (lo, hi), f in cases:
        targets = rng.uniform(-0.6, 0.6, (200, n))
        targets[:, 0] = rng.uniform(lo, hi, 200)
        plan = InterpolationPlan.build(band, targets)
        fallback = plan.tag_fallback(tags, np.tile(np.eye(n)[0], (200, 1)), 0.5)
        assert len(fallback.targets) == 200
        got = plan.apply(np.where(other, 1e6, f(x)), fallback=fallback)  # other-sheet values never enter
        assert np.max(np.abs(got - f(targets))) < 1e-5
        np.testing.assert_allclose(fallback.weights.sum(1), 1.0, atol=1e-6)
        assert np.all(fallback.weights[other[fallback.nodes]] == 0)
    # away from the cut every node agrees: the cubic is kept
    far = InterpolationPlan.build(band, rng.uniform(-0.6, -0.25, (50, n)))
    assert len(far.tag_fallback(tags, np.tile(np.eye(n)[0], (50, 1)), 0.5).targets) == 0


def test_tag_fallback_is_third_order_for_smooth_data():
    errors = []
    for h in (0.1, 0.05):
        grid = Grid([-1.0] * 3, h, [int(round(2 / h)) + 1] * 3)
        band = Band(grid, np.arange(np.prod(grid.shape)))
        tags = np.zeros((len(band), 3))
        tags[:, 0] = np.where(band.points[:, 0] < h / 2, 1.0, -1.0)
        rng = np.random.default_rng(0)
        targets = np.column_stack([rng.uniform(-h, 0.0, 200), rng.uniform(-0.5, 0.5, (200, 2))])
        plan = InterpolationPlan.build(band, targets)
        fallback = plan.tag_fallback(tags, np.tile([1.0, 0.0, 0.0], (200, 1)), 0.5)
        assert len(fallback.targets) == 200
        f = lambda p: np.sin(2 * p[:, 0] + p[:, 1]) * np.cos(3 * p[:, 2])
        errors.append(np.max(np.abs(plan.apply(f(band.points), fallback=fallback) - f(targets))))
    assert np.log2(errors[0] / errors[1]) > 2.7


@pytest.mark.parametrize("n", [2, 3])
def test_labels_separate_sheets_like_tags(n):
    """Labels alone (no tags) cut a box in two: the fallback rows equal those of the same cut made by tags."""
    band, tags = _two_sheet_box(n)
    labels = np.where(tags[:, 0] > 0, 3, 7).astype(np.int32)
    rng = np.random.default_rng(n)
    targets = rng.uniform(-0.6, 0.6, (100, n))
    targets[:, 0] = rng.uniform(-0.1, 0.04, 100)
    plan = InterpolationPlan.build(band, targets)
    by_tags = plan.tag_fallback(tags, np.tile(np.eye(n)[0], (100, 1)), 0.5)
    by_labels = plan.tag_fallback(np.zeros((len(band), 0)), np.zeros((100, 0)), 0.5, labels, np.full(100, 3))
    assert np.array_equal(by_labels.targets, by_tags.targets) and len(by_tags.targets) == 100
    assert np.array_equal(by_labels.weights, by_tags.weights)
    f = band.points[:, 0] + band.points[:, -1] ** 2
    assert np.array_equal(plan.apply(f, fallback=by_labels), plan.apply(f, fallback=by_tags))
    with pytest.raises(ValueError, match="labels for both"):
        plan.tag_fallback(tags, np.tile(np.eye(n)[0], (100, 1)), 0.5, labels, None)
