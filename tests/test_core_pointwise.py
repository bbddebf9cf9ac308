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
