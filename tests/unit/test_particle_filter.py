"""Particle filter, resampling and the leader's own model (belief) against the world's truth."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from protocol.angles import wrap
import pytest
from filterpy.monte_carlo import resampling as fp_resampling

from agents.estimation import leader_model as lmod
from agents.estimation.particle_filter import BearingParticleFilter
from agents.estimation.resampling import systematic_indices, systematic_resample
from protocol.scenario import PFParams, load
from world.kinematics import step_exact_many
from world.sensing import bearings_to_landmarks

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])


# ---- the agents' model agrees with the world's truth ----------------------------------------------
def test_agent_model_matches_world_kinematics_and_sensing():
    rng = np.random.default_rng(3)
    poses = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi], size=(200, 3))
    for v, w in ((0.4, 0.0), (0.4, 0.6283), (1.3, -2.0), (0.0, 1.0)):
        a = lmod.step_many(poses, v, w, 0.2)
        b = step_exact_many(poses, np.full(200, v), np.full(200, w), 0.2)
        assert np.allclose(a[:, :2], b[:, :2], atol=1e-12)
        assert np.allclose(wrap(a[:, 2] - b[:, 2]), 0.0, atol=1e-12)
    for p in poses[:20]:
        assert np.allclose(lmod.bearings(p, LM2), bearings_to_landmarks(p, LM2), atol=1e-12)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(4)
    for _ in range(20):
        x = rng.uniform([-3, -3, -3], [3, 3, 3])
        v, w, dt = rng.uniform(0, 1), rng.uniform(-2, 2), 0.2
        F = lmod.motion_jacobian(x, v, w, dt)
        H = lmod.bearing_jacobian(x, LM2)
        e = 1e-6
        for j in range(3):
            d = np.zeros(3)
            d[j] = e
            fd = (lmod.step(x + d, v, w, dt) - lmod.step(x - d, v, w, dt)) / (2 * e)
            fd[2] = wrap(fd[2] * 2 * e) / (2 * e)
            assert np.allclose(F[:, j], fd, atol=1e-7)
            hd = wrap(lmod.bearings(x + d, LM2) - lmod.bearings(x - d, LM2)) / (2 * e)
            assert np.allclose(H[:, j], hd, atol=1e-6)


# ---- resampling ----------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 7, 500, 5000])
def test_systematic_resampling_equals_filterpy(monkeypatch, n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        w = rng.exponential(size=n) ** 3
        w /= w.sum()
        u = float(rng.random())
        monkeypatch.setattr(fp_resampling, "random", lambda: u)
        ref = fp_resampling.systematic_resample(w)
        ours = systematic_indices(w, u)
        assert np.array_equal(ours, ref)


def test_systematic_resampling_edges():
    w = np.array([0.0, 0.0, 1.0, 0.0])
    assert np.array_equal(systematic_indices(w, 0.0), [2, 2, 2, 2])
    assert np.array_equal(systematic_indices(np.full(4, 0.25), 0.999999), [0, 1, 2, 3])
    idx = systematic_resample(np.full(10, 0.1), np.random.default_rng(0))
    assert np.array_equal(idx, np.arange(10))
    with pytest.raises(ValueError, match=r"\(N,\)"):
        systematic_indices(np.ones((2, 2)) / 4, 0.5)
    with pytest.raises(ValueError, match="offset"):
        systematic_indices(np.ones(2) / 2, 1.0)


# ---- the filter ----------------------------------------------------------------------------------
def _run(pf: BearingParticleFilter, steps: int, seed: int = 0, lm=LM2, v=0.4, w=0.2, dt=0.01, qstd=0.005):
    """Simulate a truth with the model and run the filter on it; return truth and estimates."""
    g = np.random.default_rng(seed)
    x = np.zeros(3)
    xs, ms = [], []
    for k in range(steps):
        if k > 0:
            x = lmod.step(x, v, w, dt) + qstd * g.standard_normal(3)
            pf.predict(v, w, dt)
        z = wrap(lmod.bearings(x, lm) + 0.05 * g.standard_normal(lm.shape[0])) if lm.size else np.zeros(0)
        pf.update(z)
        xs.append(x.copy())
        ms.append(pf.estimate()[0])
    return np.array(xs), np.array(ms)


PARAMS = PFParams(n_particles=300, process_std=(0.005, 0.005, 0.005), init_std=(0.1, 0.1, 0.05))


@pytest.mark.parametrize("proposal", ["bootstrap", "linearized", "gaussian_sum"])
def test_seeded_runs_are_bit_identical(proposal):
    prm = dataclasses.replace(PARAMS, resample_ess_ratio=0.99)  # resample often: exercise that branch
    a = BearingParticleFilter(prm, LM2, np.random.default_rng(11), proposal=proposal, jitter_bandwidth=0.1)
    b = BearingParticleFilter(prm, LM2, np.random.default_rng(11), proposal=proposal, jitter_bandwidth=0.1)
    _, ma = _run(a, 300)
    _, mb = _run(b, 300)
    assert np.array_equal(ma, mb)
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.weights, b.weights)
    assert a.resample_count > 0  # the resampling branch was exercised
    c = BearingParticleFilter(prm, LM2, np.random.default_rng(12), proposal=proposal, jitter_bandwidth=0.1)
    _, mc = _run(c, 300)
    assert not np.array_equal(ma, mc)


LM3 = np.array([[5.0, 5.0], [10.0, -5.0], [-4.0, 7.0]])


@pytest.mark.parametrize("lm", [LM2, LM3], ids=["2lm", "3lm"])  # K = 3 takes the batched-solve paths
@pytest.mark.parametrize("proposal", ["bootstrap", "linearized", "gaussian_sum"])
def test_filter_tracks_with_two_or_three_landmarks(proposal, lm):
    pf = BearingParticleFilter(PARAMS, lm, np.random.default_rng(5), proposal=proposal)
    xs, ms = _run(pf, 600, seed=2, lm=lm)
    err = np.hypot(*(ms[:, :2] - xs[:, :2]).T)
    assert err[-100:].mean() < 0.3
    assert np.abs(wrap(ms[:, 2] - xs[:, 2]))[-100:].mean() < 0.06
    mean, cov = pf.estimate()
    assert mean.shape == (3,) and cov.shape == (3, 3)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert 1.0 <= pf.n_eff <= pf.n


def test_zero_landmarks_is_prediction_only():
    pf = BearingParticleFilter(PARAMS, np.zeros((0, 2)), np.random.default_rng(0), proposal="bootstrap")
    m0, _ = pf.estimate()
    w0 = pf.weights.copy()
    for _ in range(100):
        pf.predict(0.4, 0.0, 0.01)
        pf.update(np.zeros(0))
    m, cov = pf.estimate()
    assert np.array_equal(pf.weights, w0) and pf.resample_count == 0
    assert m[0] == pytest.approx(m0[0] + 0.4, abs=0.03)  # dead reckoning: 100 steps of 4 mm
    assert cov[0, 0] > 0.1**2 * 0.8  # spread never shrinks without a measurement


def test_invalid_bearings_are_ignored():
    a = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(1), proposal="bootstrap")
    b = BearingParticleFilter(PARAMS, LM2[:1], np.random.default_rng(1), proposal="bootstrap")
    for _ in range(20):
        a.predict(0.4, 0.1, 0.01)
        b.predict(0.4, 0.1, 0.01)
        a.update(np.array([0.3, np.nan]), np.array([True, False]))
        b.update(np.array([0.3]))
    assert np.allclose(a.estimate()[0], b.estimate()[0], atol=0, rtol=0)
    c = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(1), proposal="bootstrap")
    for _ in range(20):  # a NaN bearing without a mask is skipped, as if masked
        c.predict(0.4, 0.1, 0.01)
        c.update(np.array([0.3, np.nan]))
    assert np.array_equal(c.estimate()[0], a.estimate()[0])
    before = a.particles.copy()
    a.update(np.array([np.nan, np.nan]), np.array([False, False]))  # none valid: no reweighting
    assert np.all(np.isfinite(a.particles)) and a.particles.shape == before.shape


def test_circular_mean_and_wrapped_covariance_near_pi():
    pf = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(0), proposal="bootstrap")
    g = np.random.default_rng(1)
    pf.particles = np.column_stack((np.zeros(300), np.zeros(300), wrap(math.pi + 0.01 * g.standard_normal(300))))
    pf.weights = np.full(300, 1 / 300)
    mean, cov = pf.estimate()
    assert abs(wrap(mean[2] - math.pi)) < 0.003
    assert math.sqrt(cov[2, 2]) == pytest.approx(0.01, rel=0.15)  # not ~pi: residuals are wrapped


def test_shape_errors_name_expected_and_got():
    pf = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"z_rad must have shape \(2,\), got \(3,\)"):
        pf.update(np.zeros(3))
    with pytest.raises(ValueError, match=r"valid must have shape \(2,\), got \(1,\)"):
        pf.update(np.zeros(2), np.array([True]))
    with pytest.raises(ValueError, match=r"landmarks_xy must have shape \(N, 2\), got \(2, 3\)"):
        BearingParticleFilter(PARAMS, np.zeros((2, 3)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="proposal"):
        BearingParticleFilter(PARAMS, LM2, np.random.default_rng(0), proposal="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dt_s"):
        pf.predict(0.4, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"x must have shape \(N, 3\), got \(3,\)"):
        lmod.step_many(np.zeros(3), 0.1, 0.0, 0.1)


def test_initial_particles_follow_the_prior():
    sc = load("accuracy_2lm")
    pf = BearingParticleFilter(sc.pf, LM2, sc.rng("agent", 1), n_particles=20000, proposal="bootstrap")
    mean, cov = pf.estimate()
    assert np.allclose(mean, sc.pf.init_mean, atol=0.005)
    assert np.allclose(np.sqrt(np.diag(cov)), sc.pf.init_std, rtol=0.03)


@pytest.mark.parametrize("lm", [LM2[:1], LM2, LM3], ids=["1lm", "2lm", "3lm"])
def test_gaussian_sum_blocked_update_equals_one_block(lm):
    """Large N runs the Gaussian-sum update over blocks of particles (with a shorter last block):
    the same numbers as one block, with masked bearings too."""
    a = BearingParticleFilter(PARAMS, lm, np.random.default_rng(7))
    b = BearingParticleFilter(PARAMS, lm, np.random.default_rng(7))
    b.proposal.block = 64  # 300 particles = 4 blocks of 64 + 44
    g = np.random.default_rng(8)
    for k in range(200):
        if k:
            a.predict(0.4, 0.2, 0.01)
            b.predict(0.4, 0.2, 0.01)
        z = 0.5 + 0.05 * g.standard_normal(lm.shape[0])
        valid = g.random(lm.shape[0]) > 0.2
        a.update(z, valid)
        b.update(z, valid)
    ma, ca = a.estimate()
    mb, cb = b.estimate()
    assert np.allclose(ma, mb, rtol=0, atol=1e-12) and np.allclose(ca, cb, rtol=0, atol=1e-12)
    assert np.allclose(a.particles, b.particles, rtol=0, atol=1e-12) and np.allclose(a.weights, b.weights)
    assert np.allclose(a.P, a.P.T) and np.all(np.linalg.eigvalsh(a.P) > 0)
