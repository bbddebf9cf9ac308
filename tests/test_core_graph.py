"""Explicit domains z = phi(x, y), computed on the parameter grid (paper section 3.2)."""
import numpy as np
import pytest

import cortexflow as cf

SLOPE = np.array([0.6, -0.3])
WAVE = 2 * np.pi * np.array([1.0, 1.0])


def _tilted_plane(n):
    grid = cf.Grid([0, 0], 1.0 / n, [n, n])
    return cf.GraphDomain(grid, lambda x: x @ SLOPE, gradient=lambda x: np.tile(SLOPE, (len(x), 1)))


def test_heat_on_a_tilted_plane_matches_the_exact_decay():
    """On z = a.x the Laplace-Beltrami operator is g^ij d_i d_j with g = I + a a^T: cos(k.x) decays as exp(-k^T g^-1 k t)."""
    g = np.eye(2) + np.outer(SLOPE, SLOPE)
    lam = WAVE @ np.linalg.solve(g, WAVE)
    t = 0.2 / lam
    ns, errors = [32, 64], []
    for n in ns:
        dom = _tilted_plane(n)
        u0 = np.cos(dom.points[:, :2] @ WAVE)
        res = cf.regularize(dom, u0, cf.Isotropic(), t)
        errors.append(np.max(np.abs(res.u[:, 0] - np.exp(-lam * t) * u0)) / np.exp(-lam * t))
    order = np.log(errors[0] / errors[1]) / np.log(2)
    assert errors[-1] < 1e-3 and order >= 1.8, errors


def test_graph_beltrami_gram_schmidt_equals_closed_form_and_descends():
    grid = cf.Grid([0, 0], 1.0 / 40, [40, 40])
    dom = cf.GraphDomain(grid, lambda x: 0.15 * np.sin(2 * np.pi * x[:, 0]) * np.cos(2 * np.pi * x[:, 1]))
    rng = np.random.default_rng(0)
    u0 = (dom.points[:, :1] > 0.5) + 0.1 * rng.standard_normal((len(dom), 3))
    closed = cf.regularize(dom, u0, cf.Beltrami(3.0), 2e-3, dt=2e-4)
    gs = cf.regularize(dom, u0, cf.Beltrami(3.0, form="gram-schmidt"), 2e-3, dt=2e-4)
    assert np.max(np.abs(closed.u - gs.u)) < 1e-10
    assert np.all(np.diff(closed.energies) < 0)


def test_heat_fast_path_is_refused_on_graph_domains():
    with pytest.raises(ValueError, match="Isotropic"):
        cf.regularize(_tilted_plane(8), np.zeros(64), cf.Heat(), 0.1)
