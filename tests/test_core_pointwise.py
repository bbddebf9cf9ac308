"""The paper's Gram-Schmidt construction (Lemma 1, eq. 7) against the closed form of the Beltrami flux."""
import numpy as np
import pytest

from cortexflow.kernels.pointwise import beltrami_flux_batch, projected_gradient_batch


def _random_case(n, k, m, points=300, seed=0):
    rng = np.random.default_rng(seed + 100 * n + 10 * k + m)
    G = rng.standard_normal((points, n, k))
    X = rng.standard_normal((points, n, m)) * rng.uniform(0.1, 3.0, (points, 1, 1))
    return G, X


@pytest.mark.parametrize("n,k", [(2, 1), (3, 1), (3, 2), (4, 1), (4, 2), (4, 3)])
@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("beta", [0.05, 1.0, 6.0])
def test_gram_schmidt_equals_closed_form(n, k, m, beta):
    G, X = _random_case(n, k, m)
    closed, sg_closed = np.empty_like(X), np.empty(len(G))
    gs, sg_gs = np.empty_like(X), np.empty(len(G))
    beltrami_flux_batch(G, X, beta, False, closed, sg_closed)
    beltrami_flux_batch(G, X, beta, True, gs, sg_gs)
    scale = np.max(np.abs(closed), axis=(1, 2), keepdims=True)
    assert np.max(np.abs(gs - closed) / scale) < 1e-10
    assert np.max(np.abs(sg_gs - sg_closed) / sg_closed) < 1e-10


@pytest.mark.parametrize("n,k,m", [(3, 1, 1), (4, 2, 3), (3, 2, 2)])
def test_closed_form_matches_the_matrix_formula(n, k, m):
    """sqrt(det(G^T G) det(I + b^2 A)) P X (I + b^2 A)^-1 with A = (P X)^T (P X), by dense linear algebra."""
    beta = 1.7
    G, X = _random_case(n, k, m, points=50, seed=5)
    flux, sqrt_g = np.empty_like(X), np.empty(len(G))
    beltrami_flux_batch(G, X, beta, False, flux, sqrt_g)
    for q in range(len(G)):
        P = np.eye(n) - G[q] @ np.linalg.solve(G[q].T @ G[q], G[q].T)
        J = P @ X[q]
        M = np.eye(m) + beta ** 2 * J.T @ J
        s = np.sqrt(np.linalg.det(G[q].T @ G[q]) * np.linalg.det(M))
        assert np.allclose(flux[q], s * J @ np.linalg.inv(M), rtol=1e-12, atol=1e-12)
        assert np.isclose(sqrt_g[q], s, rtol=1e-12)


def test_lemma_1_determinant_and_projection():
    """Product of Gram-Schmidt norms = sqrt(det(G^T G)); J = P_G X is orthogonal to span(G)."""
    G, X = _random_case(4, 2, 3, points=100, seed=9)
    J, g0 = np.empty_like(X), np.empty(len(G))
    projected_gradient_batch(G, X, J, g0)
    assert np.allclose(g0, np.linalg.det(np.einsum("pnk,pnl->pkl", G, G)), rtol=1e-12)
    assert np.max(np.abs(np.einsum("pnk,pnm->pkm", G, J))) < 1e-12
    # Projection is idempotent.
    J2, _ = np.empty_like(J), np.empty(len(G))
    projected_gradient_batch(G, J, J2, _)
    assert np.allclose(J2, J, atol=1e-13)


def test_scalar_beltrami_flux_is_du_over_sqrt_one_plus_beta2_du2():
    G, X = _random_case(3, 1, 1, points=100, seed=11)
    G /= np.linalg.norm(G, axis=1, keepdims=True)
    beta = 2.5
    flux, sqrt_g = np.empty_like(X), np.empty(len(G))
    beltrami_flux_batch(G, X, beta, True, flux, sqrt_g)
    Du = X[:, :, 0] - np.sum(X[:, :, 0] * G[:, :, 0], axis=1, keepdims=True) * G[:, :, 0]
    expected = Du / np.sqrt(1 + beta ** 2 * np.sum(Du ** 2, axis=1, keepdims=True))
    assert np.allclose(flux[:, :, 0], expected, rtol=1e-12, atol=1e-14)


def _exact_flux(G, X, beta, d):
    """Row d of sqrt(g0 gamma) J (I + b^2 J^T J)^-1 with rational arithmetic (fractions), one final sqrt."""
    from fractions import Fraction

    n, k = G.shape
    m = X.shape[1]
    F = lambda a: [[Fraction(float(v)) for v in row] for row in a]
    Gq, Xq, b2 = F(G), F(X), Fraction(float(beta)) ** 2

    def mul(A, B):
        return [[sum(A[i][t] * B[t][j] for t in range(len(B))) for j in range(len(B[0]))] for i in range(len(A))]

    def T(A):
        return [list(r) for r in zip(*A)]

    def inv(A):  # Gauss-Jordan, exact
        s = len(A)
        M = [row[:] + [Fraction(int(i == j)) for j in range(s)] for i, row in enumerate(A)]
        for c in range(s):
            p = next(r for r in range(c, s) if M[r][c] != 0)
            M[c], M[p] = M[p], M[c]
            M[c] = [v / M[c][c] for v in M[c]]
            for r in range(s):
                if r != c:
                    M[r] = [a - M[r][c] * b for a, b in zip(M[r], M[c])]
        return [row[s:] for row in M]

    def det(A):
        M, total = [row[:] for row in A], Fraction(1)
        for c in range(len(M)):
            p = next(r for r in range(c, len(M)) if M[r][c] != 0)
            if p != c:
                M[c], M[p], total = M[p], M[c], -total
            total *= M[c][c]
            for r in range(c + 1, len(M)):
                M[r] = [a - M[r][c] / M[c][c] * b for a, b in zip(M[r], M[c])]
        return total

    gtg = mul(T(Gq), Gq)
    P = [[Fraction(int(i == j)) - v for j, v in enumerate(row)] for i, row in enumerate(mul(mul(Gq, inv(gtg)), T(Gq)))]
    J = mul(P, Xq)
    A = [[Fraction(int(i == j)) + b2 * v for j, v in enumerate(row)] for i, row in enumerate(mul(T(J), J))]
    row = mul([J[d]], inv(A))[0]
    return np.sqrt(float(det(gtg) * det(A))) * np.array([float(v) for v in row])


def _former_adjugate_flux(G, X, beta, d):
    """The closed form of the earlier three-channel kernel: the 3 x 3 adjugate of I + b^2 J^T J."""
    g = G[:, 0]
    J = X - np.outer(g, g @ X) / (g @ g)
    M = np.eye(3) + beta ** 2 * J.T @ J
    adj = np.array([[M[(i + 1) % 3, (j + 1) % 3] * M[(i + 2) % 3, (j + 2) % 3]
                     - M[(i + 1) % 3, (j + 2) % 3] * M[(i + 2) % 3, (j + 1) % 3] for i in range(3)] for j in range(3)])
    return np.sqrt((g @ g) / (M[0] @ adj[:, 0])) * (adj @ J[d])


@pytest.mark.parametrize("beta", [1.0, 1e2, 1e4, 1e6])
def test_tangent_form_of_the_group_flux_is_accurate_for_large_beta(beta):
    """The velocity kernels' n x n (tangent) form against exact rational arithmetic, three channels on a
    surface in R^3 (rank-deficient J^T J): relative error at rounding level for every beta. The former
    3 x 3 adjugate closed form loses accuracy like beta^2 |J|^2 (checked here, so the test can tell them apart)."""
    from cortexflow.kernels.fused import tangent_flux_batch

    G, X = _random_case(3, 1, 3, points=20, seed=int(np.log10(beta)))
    flux = np.empty_like(X)
    tangent_flux_batch(G, X, beta, flux)
    worst_tangent = worst_adjugate = 0.0
    for q in range(len(G)):
        for d in range(3):
            exact = _exact_flux(G[q], X[q], beta, d)
            scale = np.max(np.abs(exact))
            worst_tangent = max(worst_tangent, np.max(np.abs(flux[q, d] - exact)) / scale)
            worst_adjugate = max(worst_adjugate, np.max(np.abs(_former_adjugate_flux(G[q], X[q], beta, d) - exact))
                                 / scale)
    assert worst_tangent < 1e-13, worst_tangent
    if beta >= 1e4:
        assert worst_adjugate > 1e3 * worst_tangent, (worst_adjugate, worst_tangent)
