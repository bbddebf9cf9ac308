"""Every flow and every value constraint runs on every kind of domain, through the Domain contract alone."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.core import Domain
from cortexflow.flows import Combined, Explicit, Implicit, Sphere, Tangent, UnitNorm


def _banded():
    return cf.BandedManifold.from_implicit(cf.ImplicitManifold.sphere(), 0.2, [-1] * 3, [1] * 3)


def _graph():
    grid = cf.Grid([0, 0], 1.0 / 24, [24, 24])
    return cf.GraphDomain(grid, lambda x: 0.1 * np.sin(2 * np.pi * x[:, 0]) * np.cos(2 * np.pi * x[:, 1]))


DOMAINS = {"banded sphere": _banded, "periodic graph": _graph}
FLOWS = [cf.Heat(), cf.Isotropic(), cf.PHarmonic(1.5, 0.1), cf.TotalVariation(0.1), cf.Beltrami(2.0),
         cf.Beltrami(2.0, form="gram-schmidt")]


def _field(domain, m):
    x = domain.closest
    u = np.stack([np.cos(2 * x[:, 0] + j) * np.sin(3 * x[:, 1]) + 0.5 * x[:, 2] for j in range(m)], axis=1)
    return u


@pytest.mark.parametrize("kind", DOMAINS)
def test_the_domain_kinds_satisfy_the_contract(kind):
    domain = DOMAINS[kind]()
    assert isinstance(domain, Domain)
    assert domain.validate() is domain
    N = len(domain)
    assert domain.points.shape == domain.closest.shape == (N, domain.ndim)
    assert domain.neighbors.shape == (N, 2 * len(domain.spacing))
    w = domain.quadrature_weights()
    assert w.shape == (N,) and np.all(w >= 0)
    u = _field(domain, 2)
    assert np.allclose(domain.extend(domain.extend(u)), domain.extend(u), atol=1e-2)


@pytest.mark.parametrize("kind", DOMAINS)
@pytest.mark.parametrize("flow", FLOWS, ids=repr)
@pytest.mark.parametrize("m", [1, 3])
def test_every_flow_runs_on_every_domain_and_descends(kind, flow, m):
    domain = DOMAINS[kind]()
    u0 = _field(domain, m)
    if isinstance(flow, cf.Heat) and not domain.closest_point_laplacian:
        with pytest.raises(ValueError, match="use Isotropic"):
            cf.regularize(domain, u0, flow, 0.01)
        return
    res = cf.regularize(domain, u0, flow, 0.01)
    assert res.u.shape == u0.shape and np.all(np.isfinite(res.u))
    assert res.energies[-1] < res.energies[0]


def _constraints(domain):
    def circle_h(x, u):
        return u[:, 0] ** 2 + u[:, 1] ** 2 - 1

    def circle_jac(x, u):
        return np.stack([2 * u[:, 0], 2 * u[:, 1], 0 * u[:, 2]], axis=1)

    return {"tangent": Tangent(), "unit": UnitNorm(), "sphere": Sphere(2.0),
            "tangent+unit": Combined([Tangent(), UnitNorm()]),
            "explicit": Explicit(lambda x: x[:, :1], [0]),
            "implicit circle": Implicit(circle_h, circle_jac, 1, name="circle")}


@pytest.mark.parametrize("kind", DOMAINS)
@pytest.mark.parametrize("name", ["tangent", "unit", "sphere", "tangent+unit", "explicit", "implicit circle"])
def test_every_constraint_holds_on_every_domain(kind, name):
    domain = DOMAINS[kind]()
    constraint = _constraints(domain)[name]
    rng = np.random.default_rng(1)
    u0 = _field(domain, 3) + 0.3 + 0.05 * rng.standard_normal((len(domain), 3))
    with pytest.warns(UserWarning, match="violate the constraint"):
        res = cf.regularize(domain, u0, cf.Beltrami(1.0), 0.005, constraint=constraint)
    assert res.residuals.max() <= 1e-9
    h = constraint.values(domain.closest, domain.normals, res.u)
    assert np.max(np.abs(h)) <= 1e-9
