"""The compact p-harmonic stencil and its semi-implicit (lagged-diffusivity) steps."""
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

import cortexflow as cf
from cortexflow.flows import ClosestPointOperator, SolverError
from data_synth.surfaces import sphere_points

SPHERE = cf.ImplicitManifold.sphere()


@pytest.fixture(scope="module")
def sphere_band():
    return cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)


def _noisy_cap(bm, sigma=0.2, seed=0):
    rng = np.random.default_rng(seed)
    return bm.extend(bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float)) + sigma * rng.standard_normal(len(bm)))


def test_compact_stencil_with_p_2_is_the_heat_flow(sphere_band):
    bm = sphere_band
    u = bm.extend(np.random.default_rng(1).standard_normal((len(bm), 2)))
    heat = ClosestPointOperator(bm, cf.Heat(), 2)(u, np.empty_like(u))
    compact = ClosestPointOperator(bm, cf.PHarmonic(2.0, stencil="compact"), 2)(u, np.empty_like(u))
    # on the nodes whose neighbours all have their 2n neighbours; elsewhere the face gradient
    # cannot be formed and the face is closed (as in the projected face fluxes)
    full = bm.active(1)
    inner = full & np.all(full[bm.band.neighbors], axis=1)
    assert inner.mean() > 0.5
    assert np.max(np.abs(compact - heat)[inner]) <= 1e-12 * np.max(np.abs(heat))


@pytest.mark.slow
def test_semi_implicit_heat_converges_at_second_order_in_time_and_to_the_exact_solution():
    """Compact p = 2 (the heat flow) with semi-implicit steps (implicit Euler, then BDF2), u0 = z,
    t = 0.5: against the semi-discrete solution exp(t A) u0 (Chebyshev, to 1e-10) the time error
    falls at second order; against the exact exp(-2t) z the error reaches the spatial one.
    (Slow: h = 0.05 and a 1e-10 solver tolerance; the TV and p = 1.5 case below checks the order
    at h = 0.1.)"""
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.05, [-1] * 3, [1] * 3)
    points = sphere_points(2000)
    exact = np.exp(-1.0) * points[:, 2]
    u0 = bm.extend_function(lambda x: x[:, 2])
    flow = cf.PHarmonic(2.0, stencil="compact")
    semi_discrete = bm.sample(cf.regularize(bm, u0, flow, 0.5, scheme="chebyshev", record_energy=False).u, points)[:, 0]
    errors, exact_errors = [], []
    for steps in (10, 20, 40):
        res = cf.regularize(bm, u0, flow, 0.5, scheme="semi-implicit", dt=0.5 / steps, solver_tol=1e-10,
                            record_energy=False, limiter=False)
        assert res.steps == steps and list(res.diagnostics["euler_steps"]) == [1]  # then BDF2 throughout
        got = bm.sample(res.u, points)[:, 0]
        errors.append(np.max(np.abs(got - semi_discrete)) / np.max(exact))
        exact_errors.append(np.max(np.abs(got - exact)) / np.max(exact))
    orders = np.log(np.array(errors[:-1]) / errors[1:]) / np.log(2)
    assert np.all(orders > 1.7), errors
    spatial = np.max(np.abs(semi_discrete - exact)) / np.max(exact)
    assert spatial < 8e-4 and exact_errors[-1] < 2 * spatial, (spatial, exact_errors)


@pytest.mark.parametrize("flow", [cf.TotalVariation(1e-2), cf.PHarmonic(1.5, 1e-2)], ids=["tv", "p=1.5"])
def test_semi_implicit_converges_to_the_fine_step_explicit_flow(sphere_band, flow):
    bm = sphere_band
    u0 = _noisy_cap(bm)
    points = sphere_points(3000)
    t = 0.02
    ref = bm.sample(cf.regularize(bm, u0, flow, t, scheme="rkl2", max_stages=4, min_steps=300,
                                  record_energy=False).u, points)
    change = np.linalg.norm(ref - bm.sample(u0, points))
    errors = []
    for steps in (4, 8, 16):
        res = cf.regularize(bm, u0, flow, t, min_steps=steps, solver_tol=1e-8)
        assert res.scheme == "semi-implicit" and res.steps == steps
        assert len(res.diagnostics["iterations"]) >= steps
        assert np.all(np.diff(res.energies) < 0), res.energies
        errors.append(np.linalg.norm(bm.sample(res.u, points) - ref) / change)
    # BDF2: second order until the reference's own error (about 2e-5 of the change) is reached
    assert np.log(errors[0] / errors[1]) / np.log(2) > 1.5, errors
    assert errors[1] < 1e-3 and errors[2] < errors[1], errors


def test_solver_cost_does_not_grow_with_one_over_epsilon(sphere_band):
    """The explicit step shrinks tenfold from epsilon 1e-2 to 1e-3; the semi-implicit step and its
    Krylov iterations stay about the same."""
    bm = sphere_band
    u0 = _noisy_cap(bm)
    runs = {eps: cf.regularize(bm, u0, cf.TotalVariation(eps), 0.02, record_energy=False) for eps in (1e-2, 1e-3)}
    assert runs[1e-2].steps == runs[1e-3].steps
    its = {eps: r.diagnostics["iterations"].sum() for eps, r in runs.items()}
    assert its[1e-3] <= 1.5 * its[1e-2], its
    assert runs[1e-3].dt_euler < 0.2 * runs[1e-2].dt_euler


@pytest.mark.parametrize("preconditioner", ["jacobi", "multigrid"])
def test_a_step_solves_the_frozen_system_to_the_solver_tolerance(preconditioner):
    """One implicit Euler step of TV against a dense direct solve of the same frozen system."""
    from cortexflow.flows.semi_implicit import LaggedDiffusivity

    bm = cf.BandedManifold.from_implicit(SPHERE, 0.25, [-1.5] * 3, [1.5] * 3)
    u = _noisy_cap(bm)[:, None]
    solver = LaggedDiffusivity(ClosestPointOperator(bm, cf.TotalVariation(1e-3), 1), 1e-6, 300, preconditioner)
    dt = 0.01
    x, its = solver.step(u, None, dt, None, 1)
    n = len(bm)
    system, e, column = np.empty((n, n)), np.zeros((n, 1)), np.empty((n, 1))
    for j in range(n):  # the frozen coefficients of that step are still held
        e[:] = 0.0
        e[j] = 1.0
        system[:, j] = solver._apply(e, bm.extend(e), dt, column)[:, 0]
    exact = np.linalg.solve(system, u[:, 0])
    assert its > 1
    assert np.linalg.norm(system @ x[:, 0] - u[:, 0]) <= 1e-6 * np.linalg.norm(u)
    assert np.max(np.abs(x[:, 0] - exact)) <= 1e-4 * np.max(np.abs(exact))


def test_the_solves_inner_products_give_a_channel_the_same_bits_alone_or_among_others():
    from cortexflow.kernels import vectors

    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((100_003, 5)), rng.standard_normal((100_003, 5))
    together = vectors.dots(a, b, np.empty(5))
    for j in range(5):
        alone = vectors.dots(np.ascontiguousarray(a[:, j:j + 1]), np.ascontiguousarray(b[:, j:j + 1]), np.empty(1))
        assert alone[0] == together[j]
        assert abs(together[j] - np.sum(a[:, j] * b[:, j])) <= 1e-12 * np.sum(np.abs(a[:, j] * b[:, j]))
    w = a.copy()
    vectors.subtract_scaled(w, together, b)
    assert np.array_equal(w, a - together * b)


def test_gmres_restarted_solves_each_channel_to_the_tolerance(monkeypatch):
    """Restarted every 2 iterations, with two channels that converge at different iterations (a noisy
    cap and a smooth field), GMRES still reaches the tolerance of each, against a dense direct solve
    of each channel's frozen system."""
    from cortexflow.flows import semi_implicit
    from cortexflow.flows.semi_implicit import LaggedDiffusivity

    bm = cf.BandedManifold.from_implicit(SPHERE, 0.25, [-1.5] * 3, [1.5] * 3)
    smooth = bm.extend(bm.extend_function(lambda x: x[:, 0] * x[:, 1]))
    u = np.column_stack([_noisy_cap(bm), smooth])
    dt, n = 0.01, len(bm)
    solver = LaggedDiffusivity(ClosestPointOperator(bm, cf.TotalVariation(1e-3), 2), 1e-6, 300, "multigrid")
    x_full, its_full = solver.step(u, None, dt, None, 1)
    monkeypatch.setattr(semi_implicit, "RESTART", 2)
    x, its = solver.step(u, None, dt, None, 1)
    assert its > 2 * semi_implicit.RESTART and its <= 2 * its_full, (its, its_full)
    e, column = np.zeros((n, 2)), np.empty((n, 2))
    systems = np.empty((2, n, n))
    for j in range(n):
        e[:] = 0.0
        e[j] = 1.0
        systems[:, :, j] = solver._apply(e, bm.extend(e), dt, column).T
    for channel in range(2):
        exact = np.linalg.solve(systems[channel], u[:, channel])
        change = np.linalg.norm(exact - u[:, channel])
        assert np.linalg.norm(x[:, channel] - exact) <= 2e-5 * change, channel  # measured 4e-7 to 8e-7
        assert np.linalg.norm(x_full[:, channel] - exact) <= 2e-5 * change, channel


def test_multigrid_iterations_grow_less_than_jacobis_with_one_over_epsilon_where_flat_data_meet_edges(sphere_band):
    """A cap on a field that is exactly flat on a third of the sphere (the medial wall's case): the
    face coefficients there are 1/epsilon. Multigrid (which sees the extension) takes a fraction of
    Jacobi's operator products, and its products grow less with 1/epsilon."""
    bm = sphere_band
    u0 = bm.extend(bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float) + np.where(
        x[:, 2] < -0.2, 0.0, 0.2 * np.sin(7 * x[:, 0]) * np.cos(5 * x[:, 1]))))
    its = {}
    for pre in ("jacobi", "multigrid"):
        for eps in (1e-2, 1e-4):
            res = cf.regularize(bm, u0, cf.TotalVariation(eps), 0.02, record_energy=False, preconditioner=pre,
                                max_iterations=1000, solver_tol=1e-3)
            its[pre, eps] = res.diagnostics["products"].sum()
    growth = {pre: its[pre, 1e-4] / its[pre, 1e-2] for pre in ("jacobi", "multigrid")}
    # measured: Jacobi (BiCGStab) 320 and 882 products, multigrid (GMRES, red-black sweeps) 50 and 100 (growth 2.8
    # and 2.0); 48 and 96 with lexicographic sweeps; under BiCGStab 64 and 130 (62 and 112 with the cubic
    # extension in the preconditioner)
    assert its["multigrid", 1e-2] < 0.4 * its["jacobi", 1e-2], its
    assert its["multigrid", 1e-4] < 0.3 * its["jacobi", 1e-4], its
    assert growth["multigrid"] < growth["jacobi"], its


def _grid_laplacian(seed=4, side=14, keep=0.8):
    """A 7-point M-matrix on a random subset of a side^3 grid (a band's pattern): its nodes' grid index
    and the CSR matrix, sorted, int32 indices."""
    rng = np.random.default_rng(seed)
    index = np.argwhere(np.ones((side,) * 3, bool))
    index = index[rng.random(len(index)) < keep]
    position = {tuple(p): i for i, p in enumerate(index)}
    rows, cols, vals = [], [], []
    for i, p in enumerate(index):
        for axis in range(3):
            q = p.copy()
            q[axis] += 1
            j = position.get(tuple(q))
            if j is not None:
                k = rng.uniform(0.01, 100.0)  # TV's contrast
                rows += [i, j]
                cols += [j, i]
                vals += [-k, -k]
    A = sp.csr_matrix((vals, (rows, cols)), shape=(len(index),) * 2)
    A = (A + sp.diags(1.0 - np.asarray(A.sum(axis=1)).ravel())).tocsr()
    A.sort_indices()
    A.indptr, A.indices = A.indptr.astype(np.int32), A.indices.astype(np.int32)
    return index, A


def test_the_surface_face_kernel_gives_the_general_kernels_bits():
    """The face coefficients of surfaces in R^3 (the cortex) come from a kernel of their own, in scalars:
    the general kernel's operations in its order, so the same bits, closed faces included."""
    from cortexflow.flows.contacts import band_links
    from cortexflow.kernels import implicit

    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1.5] * 3, [1.5] * 3)
    w = bm.extend(np.random.default_rng(4).standard_normal((len(bm), 3)))
    h = np.asarray(bm.spacing, dtype=float)
    grad = np.empty((len(bm), 3, 3))
    implicit._node_gradients(w, bm.neighbors, band_links(bm), 0.5 / h, grad)
    for p, eps in ((1.0, 1e-2), (1.5, 1e-3)):
        surface, general = np.empty((len(bm), 3, 3)), np.empty((len(bm), 3, 3))
        implicit._surface_faces(w, bm.neighbors, band_links(bm), bm.normals, 1.0 / h, p, eps, surface, grad)
        implicit._general_faces(w, bm.neighbors, band_links(bm), bm.normals, 1.0 / h, p, eps, general, grad)
        assert np.array_equal(surface, general)
        assert np.any(surface == 0.0) and np.all(surface >= 0.0) and np.any(surface > 1.0)
        dispatched = np.empty_like(general)  # what the flows call: the surface kernel here
        implicit.face_coefficients(w, bm.neighbors, band_links(bm), bm.normals, 1.0 / h, 0.5 / h, p, eps, dispatched,
                                   np.empty_like(grad))
        assert np.array_equal(dispatched, general)


def test_the_coupling_is_the_frozen_operators_neighbour_part_scaled():
    """tau K y, with its own kernel (and the contacts' rows), has the bits of tau times the frozen
    operator of a zero vector, per channel."""
    from cortexflow.flows.contacts import ContactClosure, contact_links
    from cortexflow.kernels import implicit

    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1.5] * 3, [1.5] * 3)
    rng = np.random.default_rng(5)
    y, k = rng.standard_normal((len(bm), 2)), rng.random((len(bm), 3, 2))
    k[::7] = 0.0  # closed faces
    inv_h2 = 1.0 / np.asarray(bm.spacing, dtype=float) ** 2
    tau, links, zero = np.array([0.3, 2.5]), contact_links(bm), np.zeros((len(bm), 2))
    operator, coupling = np.empty((len(bm), 2)), np.empty((len(bm), 2))
    implicit.frozen_operator(y, zero, bm.neighbors, links, inv_h2, k, operator)
    implicit.frozen_coupling(y, bm.neighbors, links, inv_h2, k, tau, coupling)
    assert np.array_equal(coupling, tau * operator) and np.any(coupling != 0.0)
    x = bm.closest
    closure = ContactClosure(bm, np.flatnonzero(np.linalg.norm(bm.points - x, axis=1) < 0.05), diagonals=True)
    kc = rng.random((len(closure.nodes), 4, 2))
    rows = closure.frozen_rows(y, zero, kc, operator.copy())
    scaled = closure.coupling(y, kc, tau, coupling.copy())
    assert len(closure.nodes) > 10 and np.array_equal(scaled, tau * rows)


def test_the_sweeps_are_gauss_seidel_and_the_block_sums_are_bincounts():
    """From zero, a forward red-black sweep solves the lower triangle (D + L) x = b of the matrix in its
    colours' order and a backward one the upper, with the same bits on one thread and two, and with
    the same bits when told that x starts at zero (its first colour then reads no neighbour); after a
    forward sweep the residual is zero on the colour swept last; the residual is b - A x row by row,
    its block sums and the Galerkin sums add each block's values and A's entries to their coarse
    entries with np.bincount's bits."""
    import numba
    from scipy.linalg import solve_triangular

    from cortexflow.flows.semi_implicit import Hierarchy
    from cortexflow.kernels import multigrid

    index, A = _grid_laplacian()
    hierarchy = Hierarchy(index)
    rows, split = hierarchy.colours[0]
    assert len(hierarchy.blocks) >= 1 and 0 < split < len(rows)
    b = np.random.default_rng(5).standard_normal(len(index))
    permuted = A[rows][:, rows].toarray()
    threads = numba.get_num_threads()
    for forward, part in ((True, np.tril(permuted)), (False, np.triu(permuted))):
        sweeps = []
        for count in sorted({1, threads}):
            numba.set_num_threads(count)
            for from_zero in (False, True) if forward else (False,):
                x = np.zeros(len(index))
                multigrid.gauss_seidel(A.indptr, A.indices, A.data, x, b, rows, split, forward, from_zero)
                sweeps.append(x)
        numba.set_num_threads(threads)
        assert all(np.array_equal(sweeps[0], x) for x in sweeps)
        assert np.allclose(sweeps[0][rows], solve_triangular(part, b[rows], lower=forward), rtol=0, atol=1e-12)
        if forward:
            assert np.allclose((b - A @ sweeps[0])[rows[split:]], 0.0, rtol=0, atol=1e-12)
            assert np.max(np.abs(b - A @ sweeps[0])[rows[:split]]) > 1e-3
    x = np.random.default_rng(6).standard_normal(len(index))
    block, count = hierarchy.blocks[0]
    r = np.full(len(index), np.nan)
    multigrid.residual(A.indptr, A.indices, A.data, x, b, np.arange(len(index), dtype=np.int32), r)
    expected = b.copy()  # each row's residual, its entries subtracted in order as the kernel does
    for i in range(len(index)):
        for e in range(A.indptr[i], A.indptr[i + 1]):
            expected[i] -= A.data[e] * x[A.indices[e]]
    assert np.array_equal(r, expected) and np.allclose(r, b - A @ x, rtol=0, atol=1e-12)
    some = np.full(len(index), 7.0)
    multigrid.residual(A.indptr, A.indices, A.data, x, b, rows[:split], some)
    assert np.array_equal(some[rows[:split]], r[rows[:split]]) and np.all(some[rows[split:]] == 7.0)
    out = np.empty(count)
    multigrid.block_sums(r, *hierarchy.members[0], out)
    assert np.array_equal(out, np.bincount(block, weights=r))
    coarse = hierarchy.coarse_matrices(A)[1]
    entry = hierarchy._patterns[2][0][0]
    assert np.array_equal(coarse.data, np.bincount(entry, weights=A.data, minlength=len(coarse.data)))


def test_the_hierarchy_refuses_a_matrix_that_couples_nodes_of_one_parity():
    """The red-black sweeps update a colour in parallel: an entry between two nodes of one colour
    would race, so the hierarchy refuses such a matrix instead of sweeping it."""
    from cortexflow.flows.semi_implicit import Hierarchy

    index, A = _grid_laplacian()
    hierarchy = Hierarchy(index)
    hierarchy.coarse_matrices(A)  # the 7-point pattern is accepted
    rows, split = hierarchy.colours[0]
    i, j = rows[0], rows[1]  # two even nodes
    coupled = (A + sp.csr_matrix(([-0.1, -0.1], ([i, j], [j, i])), shape=A.shape)).tocsr()
    coupled.sort_indices()
    coupled.indptr, coupled.indices = coupled.indptr.astype(np.int32), coupled.indices.astype(np.int32)
    with pytest.raises(ValueError, match="couples two nodes of the same index parity"):
        Hierarchy(index).coarse_matrices(coupled)


def test_the_multigrid_cycle_is_symmetric_and_contracts_the_error(sphere_band):
    """One V-cycle V of the frozen system's symmetric part M (the band's 2^3 blocks, level by level):
    a symmetric operator, and as a stationary iteration ``e <- (I - V M) e`` a contraction."""
    from cortexflow.flows.semi_implicit import LaggedDiffusivity, VCycle, _hierarchy

    bm = sphere_band
    u = _noisy_cap(bm)[:, None]
    solver = LaggedDiffusivity(ClosestPointOperator(bm, cf.TotalVariation(1e-2), 1), 1e-6, 300, "multigrid")
    solver.step(u, None, 0.01, None, 1)  # freezes the face coefficients at u
    M = solver._symmetric_part(0.01, 0)
    hierarchy = _hierarchy(bm)
    levels = hierarchy.blocks
    assert len(levels) >= 2 and levels[-1][1] <= 1000 < len(levels[-2][0])
    cycle = VCycle(M, hierarchy)
    # the coarse matrices from the cached patterns are the Galerkin products P^T A P
    fine = M
    for (block, count), coarse in zip(levels, cycle.matrices[1:]):
        P = sp.csr_matrix((np.ones(len(block)), (np.arange(len(block)), block)), shape=(len(block), count))
        product = (P.T @ fine @ P).tocsr()
        assert abs(coarse - product).max() <= 1e-12 * abs(product).max()
        fine = coarse
    # another sparsity (a face dropped) finds its own patterns: its products are its own
    other = M.tolil()
    i, j = M.nonzero()
    off = np.flatnonzero(i != j)[0]
    other[i[off], j[off]] = other[j[off], i[off]] = 0.0
    other = other.tocsr()
    other.eliminate_zeros()
    P = sp.csr_matrix((np.ones(len(levels[0][0])), (np.arange(len(bm)), levels[0][0])), shape=(len(bm), levels[0][1]))
    assert abs(hierarchy.coarse_matrices(other)[1] - (P.T @ other @ P)).max() <= 1e-12 * abs(M).max()
    assert abs(hierarchy.coarse_matrices(M)[1] - cycle.matrices[1]).max() == 0.0
    rng = np.random.default_rng(1)
    x, y = rng.standard_normal((2, len(bm)))
    assert abs(x @ cycle(y) - y @ cycle(x)) <= 1e-12 * np.linalg.norm(x) * np.linalg.norm(y)
    e = rng.standard_normal(len(bm))
    start = np.linalg.norm(e)
    for _ in range(5):
        e = e - cycle(M @ e)
    # measured: 0.35 per cycle
    assert (np.linalg.norm(e) / start) ** (1 / 5) < 0.5


def test_compact_tv_keeps_a_sharp_edge_in_range_without_the_safety_clip(sphere_band):
    bm = sphere_band
    u0 = bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float))
    # the stencil is monotone: explicit steps with dt max D <= 1 (half the Euler limit here) need no
    # clip; BDF2 steps (second order, not positive) that overshoot by more than OVERSHOOT (1e-4) are
    # taken again by implicit Euler, so the clip removes solver residue only (without the switch:
    # 1.1e-3 of the jump, measured)
    implicit = cf.regularize(bm, u0, cf.TotalVariation(1e-2), 0.005, record_energy=False)
    explicit = cf.regularize(bm, u0, cf.TotalVariation(1e-2), 0.005, scheme="euler", dt=0.5 * implicit.dt_euler,
                             record_energy=False)
    for res, clip in ((explicit, 1e-12), (implicit, 1e-4)):
        assert res.u.min() >= -1e-12 and res.u.max() <= 1 + 1e-12
        assert res.largest_clip <= clip, (res.scheme, res.largest_clip)
    switched = implicit.diagnostics["euler_steps"]
    assert switched[0] == 1 and 1 < len(switched) < implicit.steps, switched  # the switch acted, not everywhere
    res = cf.regularize(bm, u0, cf.TotalVariation(1e-2, stencil="projected"), 0.005, scheme="euler",
                        dt=0.5 * implicit.dt_euler, record_energy=False)
    assert res.largest_clip > 1e-6  # the projected stencil is not: the test can fail


def test_a_channel_that_keeps_overshooting_tries_bdf2_after_1_2_4_steps_on_implicit_euler(sphere_band,
                                                                                           monkeypatch):
    """Every BDF2 step overshoots (the limiter is made to say so): the channel retakes steps 2, 4,
    7 and 12 of 14 and takes implicit Euler in between, so 4 solves are wasted, not 13."""
    from cortexflow.flows.limiter import RangeLimiter

    monkeypatch.setattr(RangeLimiter, "excess", lambda self, u: np.ones(u.shape[1]))
    u0 = _noisy_cap(sphere_band)
    res = cf.regularize(sphere_band, u0, cf.TotalVariation(1e-2), 0.02, min_steps=14, record_energy=False)
    assert res.steps == 14 and list(res.diagnostics["euler_steps"]) == list(range(1, 15))
    assert len(res.diagnostics["iterations"]) == 14 + 4


def test_channels_switch_order_alone_and_the_tolerance_ignores_the_offset(sphere_band):
    """A sharp cap (its BDF2 steps overshoot) and a smooth field (they do not) in one run: each
    channel equals its run alone, so the cap's switch to implicit Euler leaves the smooth channel
    on BDF2. The same data shifted by 100 take the same iterations and give the same change: the
    solver's tolerance is relative to the step's residual, not to the data's size."""
    bm = sphere_band
    cap = bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float))
    smooth = bm.extend_function(lambda x: 0.5 + 0.2 * x[:, 0] * x[:, 1])
    flow, t = cf.TotalVariation(1e-2), 0.005
    both = cf.regularize(bm, np.column_stack([cap, smooth]), flow, t, record_energy=False)
    alone = [cf.regularize(bm, u, flow, t, record_energy=False) for u in (cap, smooth)]
    assert len(alone[0].diagnostics["euler_steps"]) > 1 and list(alone[1].diagnostics["euler_steps"]) == [1]
    for j in range(2):
        assert np.array_equal(both.u[:, j], alone[j].u[:, 0]), j
    shifted = cf.regularize(bm, cap + 100.0, flow, t, record_energy=False)
    assert np.array_equal(shifted.diagnostics["iterations"], alone[0].diagnostics["iterations"])
    change = np.max(np.abs(alone[0].u - cap[:, None]))
    assert np.max(np.abs((shifted.u - 100.0) - alone[0].u)) <= 1e-6 * change


def test_semi_implicit_keeps_tv_sharper_than_heat(sphere_band):
    """Edge contrast of a noisy cap when the noise has fallen to the same level."""
    bm = sphere_band
    u0 = _noisy_cap(bm, sigma=0.3)
    points = sphere_points(4000)
    flat = np.abs(points[:, 2] - 0.3) > 0.25
    above = (points[:, 2] > 0.35) & (points[:, 2] < 0.45)
    below = (points[:, 2] < 0.25) & (points[:, 2] > 0.15)
    clean = (points[:, 2] > 0.3).astype(float)

    def run(flow, t_max):
        state = {}

        def measure(step, t, u):
            v = bm.sample(u, points)[:, 0]
            state["contrast"] = v[above].mean() - v[below].mean()
            return np.sqrt(np.mean((v - clean)[flat] ** 2)) <= 0.12

        res = cf.regularize(bm, u0, flow, t_max, dt=t_max / 100, callback=measure, record_energy=False)
        assert res.stop_reason == "callback", flow
        return state["contrast"]

    assert run(cf.TotalVariation(0.02), 0.1) > run(cf.Heat(), 0.05) + 0.05


def test_errors_name_the_flow_the_step_and_the_residual(sphere_band):
    bm = sphere_band
    u0 = _noisy_cap(bm)
    for preconditioner, krylov in (("multigrid", "GMRES"), ("jacobi", "BiCGStab")):
        with pytest.raises(SolverError, match=r"semi-implicit step 1 of the tv flow did not converge: relative "
                                              rf"residual [0-9.e-]+ \(to that of no step; channel 0\) after 1 {krylov} "
                                              r"iterations"):
            cf.regularize(bm, u0, cf.TotalVariation(1e-2), 0.02, solver_tol=1e-12, max_iterations=1,
                          preconditioner=preconditioner)
    with pytest.raises(ValueError, match="epsilon must be at least 1.5e-154"):
        cf.TotalVariation(1e-300)
    underflowing = cf.TotalVariation(1e-2)
    underflowing.epsilon = 1e-300  # past the check: where Du = 0 the face coefficients are infinite
    tilted_cap = bm.extend_function(lambda x: (x[:, 2] > 0.3) + 0.1 * x[:, 0])
    with pytest.raises(SolverError, match=r"semi-implicit step \d+ of the tv flow: the multigrid hierarchy of "
                                          r"channel 0 cannot be factored"):
        cf.regularize(bm, tilted_cap, underflowing, 0.02, preconditioner="multigrid")
    with pytest.raises(ValueError, match="needs a flow on the compact stencil"):
        cf.regularize(bm, u0, cf.Heat(), 0.01, scheme="semi-implicit")
    with pytest.raises(ValueError, match="needs a flow on the compact stencil"):
        cf.regularize(bm, u0, cf.TotalVariation(stencil="projected"), 0.01, scheme="semi-implicit")
    with pytest.raises(ValueError, match=r"preconditioner must be one of jacobi, multigrid; got 'ilu'"):
        cf.regularize(bm, u0, cf.TotalVariation(), 0.01, preconditioner="ilu")
    with pytest.raises(ValueError, match=r"solver_tol must be a finite number > 0 and <= 1"):
        cf.regularize(bm, u0, cf.TotalVariation(), 0.01, solver_tol=0.0)
    with pytest.raises(ValueError, match="stencil must be 'compact' or 'projected'"):
        cf.PHarmonic(1.5, stencil="fancy")
    unit = bm.extend_function(lambda x: x / np.linalg.norm(x, axis=1, keepdims=True))
    with pytest.raises(ValueError, match="cannot project its implicit steps onto a value constraint"):
        cf.regularize(bm, unit, cf.TotalVariation(), 0.01, scheme="semi-implicit", constraint=cf.flows.UnitNorm())
    res = cf.regularize(bm, unit, cf.TotalVariation(0.1), 1e-4, constraint=cf.flows.UnitNorm(), record_energy=False)
    assert res.scheme == "rkl2"  # the default under a constraint


_SCRIPT = """
import hashlib, numpy as np, cortexflow as cf
bm = cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.1, [-1] * 3, [1] * 3)
rng = np.random.default_rng(0)
u0 = bm.extend(bm.extend_function(lambda x: (x[:, 2] > 0.3).astype(float)) + 0.2 * rng.standard_normal(len(bm)))
for pre in ("jacobi", "multigrid"):
    res = cf.regularize(bm, u0, cf.TotalVariation(1e-2), 0.01, record_energy=False, preconditioner=pre)
    print(hashlib.sha256(res.u.tobytes()).hexdigest())
"""


def test_bit_identical_across_processes_and_thread_counts():
    import os

    digests = set()
    for threads in ("1", "2"):
        env = dict(os.environ, NUMBA_NUM_THREADS=threads, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads)
        out = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=env, check=True)
        digests.add(out.stdout.strip())
    assert len(digests) == 1, digests
