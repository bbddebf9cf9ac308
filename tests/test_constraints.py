"""Value constraints (paper section 4): gradient projection, Newton reprojection, the experiments."""
import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

from cortexflow import Beltrami, BandedManifold, Heat, ImplicitManifold, regularize
from cortexflow.flows.constraints import (Combined, ConstraintError, Explicit, Implicit, Sphere, Tangent, UnitNorm,
                                          constraint_from_names, orthonormal_rows)

_spec = importlib.util.spec_from_file_location(
    "constraint_experiments", Path(__file__).resolve().parents[1] / "benchmarks" / "constraint_experiments.py")
experiments = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(experiments)


@pytest.fixture(scope="module")
def sphere_bm():
    return BandedManifold.from_implicit(ImplicitManifold.sphere(), 0.1, [-1, -1, -1], [1, 1, 1])


@pytest.fixture(scope="module")
def circle_bm():
    return BandedManifold.from_implicit(ImplicitManifold.circle(), 0.1, [-1, -1, -1], [1, 1, 1])


class Recording:
    """Wraps a constraint; records the residual of every step's values before the Newton reprojection."""

    def __init__(self, inner, project=True):
        self.inner, self.project, self.before = inner, project, []

    def project_velocity(self, bm, u, v):
        if self.project:
            self.inner.project_velocity(bm, u, v)

    def reproject(self, bm, u, initial=False):
        self.before.append(float(np.max(np.abs(self.inner.values(bm.closest, bm.normals, u)))))
        return self.inner.reproject(bm, u, initial=initial)


# --- the projections on plain arrays ----------------------------------------------------------
def test_gram_schmidt_projection_matches_the_closed_form():
    rng = np.random.default_rng(0)
    C = rng.standard_normal((50, 2, 5))
    v = rng.standard_normal((50, 5))
    Q, L = orthonormal_rows(C)
    assert np.allclose(np.einsum("plm,pkm->plk", Q, Q), np.eye(2), atol=1e-12)
    assert np.allclose(np.einsum("pij,pjm->pim", L, Q), C, atol=1e-12)
    projected = v - np.einsum("plm,pl->pm", Q, np.einsum("plm,pm->pl", Q, v))
    for i in range(len(v)):
        c = C[i]
        expected = v[i] - c.T @ np.linalg.solve(c @ c.T, c @ v[i])  # P_C of paper eq. 4
        assert np.allclose(projected[i], expected, atol=1e-12)


def test_implicit_point_dependent_constraint_equals_tangent(sphere_bm):
    """u . x = 0 given by the user (on the unit sphere x is the normal) is exactly Tangent()."""
    user = Implicit(lambda x, u: np.sum(x * u, axis=1), lambda x, u: x, 1, name="u.x = 0")
    u0 = sphere_bm.extend_function(lambda p: np.stack([-p[:, 1], p[:, 0], 0.3 + 0 * p[:, 0]], axis=1))
    a = regularize(sphere_bm, u0, Beltrami(1.0), 0.02, constraint=user, scheme="euler")
    b = regularize(sphere_bm, u0, Beltrami(1.0), 0.02, constraint=Tangent(), scheme="euler")
    assert a.residuals.max() <= 1e-10
    assert np.max(np.abs(a.u - b.u)) < 1e-10


def test_explicit_constraint_fixes_its_channels_and_frees_the_others(sphere_bm):
    target = lambda x: x[:, 2:3] ** 2  # noqa: E731
    rng = np.random.default_rng(1)
    u0 = rng.standard_normal((len(sphere_bm), 2))
    res = regularize(sphere_bm, u0, Heat(), 0.05, constraint=Explicit(target, [1]), scheme="euler")
    assert res.residuals.max() <= 1e-12
    assert np.allclose(res.u[:, 1], sphere_bm.closest[:, 2] ** 2, atol=1e-12)
    assert np.std(res.u[:, 0]) < 0.5 * np.std(u0[:, 0])  # the free channel was smoothed


def test_feature_sphere_and_general_implicit_reach_tolerance():
    rng = np.random.default_rng(2)
    u = rng.standard_normal((200, 3)) + 3.0
    x = rng.standard_normal((200, 3))
    normals = x[:, :, None]
    s = Sphere(2.0, center=[3.0, 3.0, 3.0])
    projected, before = s.project(u, x, normals, warn_above=np.inf)
    assert before > 0.1
    assert np.max(np.abs(np.linalg.norm(projected - 3.0, axis=1) - 2.0)) <= 1e-12
    # an ellipsoid u0^2 + 4 u1^2 + 9 u2^2 = 1 needs several Newton iterations
    ell = Implicit(lambda x, u: u[:, 0] ** 2 + 4 * u[:, 1] ** 2 + 9 * u[:, 2] ** 2 - 1,
                   lambda x, u: np.stack([2 * u[:, 0], 8 * u[:, 1], 18 * u[:, 2]], axis=1), 1, name="ellipsoid")
    e, _ = ell.project(u - 3.0, x, normals, warn_above=np.inf)
    assert np.max(np.abs(e[:, 0] ** 2 + 4 * e[:, 1] ** 2 + 9 * e[:, 2] ** 2 - 1)) <= 1e-12


def test_input_violating_the_constraint_is_projected_with_a_warning(sphere_bm):
    u = np.tile([0.0, 0.0, 2.0], (10, 1))
    x = np.tile([0.0, 0.0, 1.0], (10, 1))
    with pytest.warns(UserWarning, match=r"violate the constraint Tangent\(\) \(max residual 2\)"):
        projected, before = Tangent().project(u, x, x, what="vectors")
    assert before == pytest.approx(2.0) and np.allclose(projected, 0.0)
    u0 = 2.0 * sphere_bm.closest  # |u| = 2: off the unit sphere by 1
    with pytest.warns(UserWarning, match=r"max residual 1"):
        UnitNorm().reproject(sphere_bm, u0, initial=True)
    assert np.allclose(np.linalg.norm(u0, axis=1), 1.0, atol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        UnitNorm().reproject(sphere_bm, u0, initial=True)  # already on the target: silent


# --- residuals after every step, codimension 1 and 2 ------------------------------------------
@pytest.mark.parametrize("flow", [Heat(), Beltrami(1.0)], ids=["heat", "beltrami"])
def test_tangent_and_unit_residuals_every_step_on_the_sphere(sphere_bm, flow):
    rng = np.random.default_rng(3)
    p = sphere_bm.closest
    u0 = np.stack([-p[:, 1], p[:, 0], 0.5 + 0 * p[:, 0]], axis=1) + 0.2 * rng.standard_normal(p.shape)
    for constraint in (Tangent(), UnitNorm()):
        rec = Recording(constraint)
        res = regularize(sphere_bm, u0, flow, 0.03, constraint=rec, scheme="euler")
        assert res.steps >= 10 and len(res.residuals) == res.steps + 1
        assert res.residuals.max() <= 1e-10
        # without the velocity projection the steps leave the target by far more
        free = Recording(type(constraint)(), project=False)
        regularize(sphere_bm, u0, flow, 0.03, constraint=free, scheme="euler")
        if isinstance(constraint, Tangent):  # against the domain's normals directly
            assert np.max(np.abs(np.einsum("pn,pn->p", res.u, sphere_bm.normals[:, :, 0]))) <= 1e-10
            # before[0]: the input, before[1]: after the extension, then one entry per step
            assert max(rec.before[2:]) <= 1e-12  # a linear constraint: projected steps stay on it
            assert max(free.before[2:]) > 1e-3
        else:
            assert np.max(np.abs(np.linalg.norm(res.u, axis=1) - 1)) <= 1e-10
            # projected steps drift off the sphere only at second order in the step
            assert np.median(rec.before[2:]) < min(0.01, 0.2 * np.median(free.before[2:]))


def test_tangent_unit_fields_on_a_circle_point_along_it(circle_bm):
    """Codimension 2: two normals per node; a tangent unit field is +-the circle's direction."""
    rng = np.random.default_rng(4)
    p = circle_bm.closest
    direction = np.stack([-p[:, 1], p[:, 0], 0 * p[:, 0]], axis=1)
    u0 = direction + 0.3 * rng.standard_normal(p.shape)
    for constraint in (Tangent(), Combined([Tangent(), UnitNorm()])):
        res = regularize(circle_bm, u0, Beltrami(1.0), 0.03, constraint=constraint, scheme="euler")
        assert res.residuals.max() <= 1e-10
        normal_part = np.einsum("pnk,pn->pk", circle_bm.normals, res.u)
        assert np.max(np.abs(normal_part)) <= 1e-10
        along = np.linalg.norm(np.cross(res.u, direction), axis=1)
        assert np.max(along) <= 1e-10  # parallel to the circle's tangent
    assert np.max(np.abs(np.linalg.norm(res.u, axis=1) - 1)) <= 1e-10


# --- the identity map of S^2 is harmonic ------------------------------------------------------
@pytest.mark.parametrize("flow", [Heat(), Beltrami(1.0)], ids=["heat", "beltrami"])
def test_identity_map_of_the_sphere_stays_put_and_converges(flow):
    errors = {h: experiments.identity_map_error(h, flow, time_=0.1)[0] for h in (0.1, 0.07)}
    order = np.log(errors[0.1] / errors[0.07]) / np.log(0.1 / 0.07)
    assert errors[0.07] < 5e-4
    assert order > 1.5, errors
    free = experiments.identity_map_error(0.1, flow, time_=0.1, constrained=False)[0]
    assert free > 100 * errors[0.1]  # without |u| = 1 the identity decays like exp(-2t)


# --- the paper's experiment -----------------------------------------------------------------
def test_beltrami_denoises_the_discontinuous_tangent_field_and_keeps_the_edge():
    exp = experiments.HalfSphereField(h=0.07, sigma=0.3, n_points=3000)
    noisy = exp.metrics(exp.noisy)
    clean = exp.metrics(exp.clean_band)
    bel = exp.beltrami(6.0, 5.0)
    assert bel.residuals.max() <= 1e-10
    b = exp.metrics(bel.u)
    assert b["mean_error"] <= 0.5 * noisy["mean_error"]
    assert b["jump"] >= 0.9 * clean["jump"]  # the jump across the line survives
    iso_u, iso_t, iso_smooth = exp.isotropic_matched(b["smooth_error"])
    i = exp.metrics(iso_u)
    assert iso_t > 0 and i["smooth_error"] == pytest.approx(iso_smooth)
    # heat at the same noise reduction (or its best, if it never gets there) blurs the edge
    assert i["jump"] < 0.8 * b["jump"]
    assert b["mean_error"] < i["mean_error"] and b["near_error"] < i["near_error"]


# --- a mesh: the tangent gradient of a smooth map -----------------------------------------------
def test_mesh_path_keeps_the_gradient_tangent_and_reduces_its_error():
    from data_synth.surfaces import icosphere

    v, f = icosphere(3, radius=1.0)
    out, _ = experiments.mesh_tangent_gradient(v, f, spacing=0.1, scale=0.5, time_=0.004, sigma=0.5, unit="m")
    assert out["warned"] and out["input_residual"] > 0.1
    assert out["max_band_residual"] <= 1e-10
    assert out["error_constrained"] < 0.7 * out["error_noisy"]
    assert out["normal_fraction_constrained"] < 0.02
    assert out["normal_fraction_constrained"] < 0.5 * out["normal_fraction_free"]


# --- bad inputs -----------------------------------------------------------------------------------
def test_vectors_of_the_wrong_dimension(sphere_bm):
    u0 = np.ones((len(sphere_bm), 2))
    with pytest.raises(ConstraintError, match=r"expected values of shape \(N, 3\), got \(N, 2\)"):
        regularize(sphere_bm, u0, Beltrami(1.0), 0.01, constraint=Tangent())
    with pytest.raises(ConstraintError, match=r"center has 3 coordinates, the values 2 channels"):
        Sphere(1.0, center=[0, 0, 0]).project(u0[:5], sphere_bm.closest[:5], sphere_bm.normals[:5])


def test_zero_vectors_under_a_unit_constraint(sphere_bm):
    u0 = sphere_bm.closest.copy()
    u0[sphere_bm.closest[:, 2] > 0.9] = 0.0  # a zero patch (an isolated zero node is interpolated away)
    with pytest.raises(ConstraintError, match=r"UnitNorm\(\): \d+ of \d+ values are zero vectors"):
        regularize(sphere_bm, u0, Heat(), 0.01, constraint=UnitNorm())


def test_jacobian_of_the_wrong_shape_and_a_wrong_jacobian(sphere_bm):
    bad = Implicit(lambda x, u: u[:, 0] ** 2 + u[:, 1] ** 2 - 1, lambda x, u: 2 * u[:, :2], 1, name="circle")
    with pytest.raises(ConstraintError, match=r"circle: jacobian\(x, u\) returned shape \(\d+, 2\), "
                                              r"expected \(\d+, 1, 3\)"):
        regularize(sphere_bm, sphere_bm.closest + 1.0, Heat(), 0.01, constraint=bad)
    wrong = Implicit(lambda x, u: u[:, 0] ** 2 - 4, lambda x, u: np.stack([0 * u[:, 0] + 1e-3, u[:, 1],
                                                                             0 * u[:, 2]], 1), 1, name="wrong")
    with pytest.raises(ConstraintError, match="did not converge"):
        wrong.project(np.ones((5, 3)), sphere_bm.closest[:5], sphere_bm.normals[:5], warn_above=np.inf)


def test_dependent_constraints_and_names():
    x = np.tile([0.0, 0.0, 1.0], (4, 1))
    u = np.tile([0.0, 0.0, 1.0], (4, 1))  # normal to M: cannot be a tangent unit vector
    with pytest.raises(ConstraintError, match="depends on the previous constraints at 4 of 4 points"):
        Combined([Tangent(), UnitNorm()]).project(u, x, x, warn_above=np.inf)
    assert isinstance(constraint_from_names("tangent"), Tangent)
    both = constraint_from_names(["tangent", "unit"])
    assert isinstance(both, Combined) and both.n_constraints == 2
    assert constraint_from_names("none") is None
    with pytest.raises(ConstraintError, match="unknown constraint 'normal'"):
        constraint_from_names("tangent,normal")
