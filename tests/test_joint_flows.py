"""Joint flows (one metric for all channels): equivariance, zero-channel padding, the subspace route of a
recording, agreement with the coupled Beltrami flow, stability and edges."""
import numpy as np
import pytest

import cortexflow as cf
from cortexflow.flows import ClosestPointOperator
from data_synth.surfaces import sphere_points

SPHERE = cf.ImplicitManifold.sphere()
JOINT = [cf.JointBeltrami(3.0), cf.JointPHarmonic(1.5, 0.05), cf.JointTotalVariation(0.05)]


@pytest.fixture(scope="module")
def cut_band():
    """Sphere band with two sheets (tags) and two regions (labels): cut faces and least-squares rows."""
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)
    x = bm.band.points
    tags = np.where(x[:, :1] > 0.3, -1.0, 1.0) * bm.normals[:, :, 0]
    return cf.BandedManifold(bm.band, bm.closest, bm.normals, tags=tags, labels=(x[:, 2] > -0.2).astype(np.int32))


def _velocity(bm, flow, u, penalized=True):
    op = ClosestPointOperator(bm, flow, u.shape[1])
    out = np.empty_like(u)
    if penalized:
        return op(u, out)
    return flow.velocity(bm, bm.extend(u), op.work, out)


def _smooth_patterns(bm, count, rng, noise=0.05):
    """Band data: Gaussian bumps around random points of the sphere, plus noise off the extension."""
    centres = sphere_points(count) @ np.linalg.qr(rng.standard_normal((3, 3)))[0]
    x = bm.closest
    bumps = np.exp(-np.sum((x[:, None, :] - centres[None]) ** 2, axis=2) / 0.3)
    return bumps + noise * rng.standard_normal(bumps.shape)


@pytest.mark.parametrize("flow", JOINT, ids=str)
def test_joint_velocity_is_equivariant_under_orthogonal_mixing(cut_band, flow):
    rng = np.random.default_rng(1)
    u = 3 * _smooth_patterns(cut_band, 7, rng)
    Q = np.linalg.qr(rng.standard_normal((7, 7)))[0]
    v = _velocity(cut_band, flow, u)
    assert np.max(np.abs(_velocity(cut_band, flow, u @ Q) - v @ Q)) <= 1e-10 * np.max(np.abs(v))


def test_the_coupled_flow_is_not_equivariant_its_penalty_is_per_channel(cut_band):
    """Why the joint form exists: Beltrami's per-channel penalty coefficient breaks the equivariance
    (its flux alone does not)."""
    rng = np.random.default_rng(1)
    u = 3 * _smooth_patterns(cut_band, 3, rng)
    Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    flow = cf.Beltrami(3.0)
    v = _velocity(cut_band, flow, u)
    assert np.max(np.abs(_velocity(cut_band, flow, u @ Q) - v @ Q)) > 1e-6 * np.max(np.abs(v))
    f = _velocity(cut_band, flow, u, penalized=False)
    assert np.max(np.abs(_velocity(cut_band, flow, u @ Q, penalized=False) - f @ Q)) <= 1e-10 * np.max(np.abs(f))


@pytest.mark.parametrize("flow", JOINT, ids=str)
def test_appending_zero_channels_changes_nothing(cut_band, flow):
    rng = np.random.default_rng(2)
    u = 3 * _smooth_patterns(cut_band, 5, rng)
    v = _velocity(cut_band, flow, u)
    padded = _velocity(cut_band, flow, np.concatenate([u, np.zeros((len(u), 15))], axis=1))
    assert np.max(np.abs(padded[:, :5] - v)) <= 1e-12 * np.max(np.abs(v))
    assert np.max(np.abs(padded[:, 5:])) <= 1e-12 * np.max(np.abs(v))


def test_joint_beltrami_is_the_coupled_flow_where_both_apply(cut_band):
    """Three channels: the same flux (n x n form against the m x m form); one channel: the same velocity."""
    rng = np.random.default_rng(3)
    u = 3 * _smooth_patterns(cut_band, 3, rng)
    joint = _velocity(cut_band, cf.JointBeltrami(2.5), u, penalized=False)
    coupled = _velocity(cut_band, cf.Beltrami(2.5), u, penalized=False)
    assert np.max(np.abs(joint - coupled)) <= 1e-12 * np.max(np.abs(coupled))
    one = u[:, :1].copy()
    v1 = _velocity(cut_band, cf.Beltrami(2.5), one)
    assert np.max(np.abs(_velocity(cut_band, cf.JointBeltrami(2.5), one) - v1)) <= 1e-13 * np.max(np.abs(v1))
    p1 = _velocity(cut_band, cf.PHarmonic(1.5, 0.05, stencil="projected"), one)  # the joint flows' stencil
    assert np.max(np.abs(_velocity(cut_band, cf.JointPHarmonic(1.5, 0.05), one) - p1)) <= 1e-13 * np.max(np.abs(p1))


@pytest.mark.parametrize("flow", [cf.JointBeltrami(3.0), cf.JointTotalVariation(0.05)], ids=str)
def test_a_recording_runs_in_its_sensor_subspace(flow):
    """C = 16 sensor patterns, T = 200 frames: X = U S V^T. The joint flow of the T band channels
    Phi X equals the joint flow of the 16 channels Phi U S, times V^T (velocity and whole run).
    beta is scaled by 1/sqrt(T) as the joint mode does (beta keeps its per-frame meaning)."""
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)
    rng = np.random.default_rng(4)
    C, T = 16, 200
    phi = _smooth_patterns(bm, C, rng)
    X = rng.standard_normal((C, T)) * np.geomspace(3.0, 0.01, C)[:, None]
    U, S, Vt = np.linalg.svd(X, full_matrices=False)
    if isinstance(flow, cf.JointBeltrami):
        flow = cf.JointBeltrami(flow.beta / np.sqrt(T))
    full = phi @ X
    reduced = phi @ (U * S)
    v_full = _velocity(bm, flow, full)
    assert np.max(np.abs(_velocity(bm, flow, reduced) @ Vt - v_full)) <= 1e-9 * np.max(np.abs(v_full))
    run_full = cf.regularize(bm, full, flow, 0.02)
    run_reduced = cf.regularize(bm, reduced, flow, 0.02)
    assert run_full.steps == run_reduced.steps and run_full.steps >= 10
    assert np.max(np.abs(run_reduced.u @ Vt - run_full.u)) <= 1e-9 * np.max(np.abs(run_full.u))
    np.testing.assert_allclose(run_reduced.energies, run_full.energies, rtol=1e-9)
    assert np.max(np.abs(run_full.u - bm.extend(full))) > 1e-3 * np.max(np.abs(full))  # the flow did something


@pytest.mark.parametrize("flow", [cf.JointBeltrami(4.0), cf.JointTotalVariation(0.05)], ids=str)
def test_joint_flows_are_stable_at_the_default_step_decrease_their_energy_and_keep_a_common_edge(flow):
    """Four channels share an edge with different jumps, under noise. Default RKL2 steps (at the stable
    limit of the existing estimate): the energy decreases every step, and at the noise level heat
    reaches, the joint flow keeps more of the edge."""
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.1, [-1] * 3, [1] * 3)
    points = sphere_points(4000)
    jumps = np.array([1.0, 0.5, -0.5, 0.25])

    def edge(x):
        return (x[:, 2] > 0.3).astype(float)[:, None] * jumps

    rng = np.random.default_rng(5)
    u0 = bm.extend(edge(bm.closest) + 0.15 * rng.standard_normal((len(bm), 4)))
    above = (points[:, 2] > 0.35) & (points[:, 2] < 0.45)
    below = (points[:, 2] < 0.25) & (points[:, 2] > 0.15)
    flat = np.abs(points[:, 2] - 0.3) > 0.25

    def noise_and_contrast(u):
        v = bm.sample(u, points)
        noise = np.sqrt(np.mean((v - edge(points))[flat] ** 2))
        return noise, np.mean((v[above].mean(0) - v[below].mean(0)) / jumps)

    heat = cf.regularize(bm, u0, cf.Heat(), 0.004)
    target, heat_contrast = noise_and_contrast(heat.u)
    state = {}

    def stop(step, t, u):
        state["noise"], state["contrast"] = noise_and_contrast(u)
        return state["noise"] <= target

    res = cf.regularize(bm, u0, flow, 0.2, min_steps=40, callback=stop)
    assert res.stop_reason == "callback", state
    assert np.all(np.isfinite(res.u))
    assert np.all(np.diff(res.energies) < 0), res.energies
    assert state["contrast"] > heat_contrast + 0.1, (state, heat_contrast)


def test_joint_runs_refuse_value_constraints():
    bm = cf.BandedManifold.from_implicit(SPHERE, 0.2, [-1] * 3, [1] * 3)
    u = bm.extend(np.tile([1.0, 0.0, 0.0], (len(bm), 1)))
    with pytest.raises(ValueError, match="joint flow"):
        cf.regularize(bm, u, cf.JointBeltrami(1.0), 0.01, constraint=cf.flows.UnitNorm())


def test_flow_from_name_couplings():
    assert isinstance(cf.flow_from_name("beltrami", beta=2.0, coupling="joint"), cf.JointBeltrami)
    assert cf.flow_from_name("beltrami", beta=2.0, coupling="frame").group == 1
    assert cf.flow_from_name("beltrami", beta=2.0).group is None
    assert isinstance(cf.flow_from_name("tv", coupling="joint"), cf.JointPHarmonic)
    assert type(cf.flow_from_name("tv", coupling="frame")) is cf.TotalVariation
    assert isinstance(cf.flow_from_name("heat", coupling="joint"), cf.Heat)
    with pytest.raises(ValueError, match="coupling must be one of"):
        cf.flow_from_name("beltrami", coupling="together")
