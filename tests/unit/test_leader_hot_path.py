"""The leader's fast paths (PF Gaussian-sum update for K = 2, read-out, predict, LeaderCore's ring
buffers, windowed observability) against the general or straightforward code they replace."""

from __future__ import annotations

import copy
import math

import numpy as np

from protocol.angles import wrap
import pytest

from agents.estimation import leader_model as lmod
from agents.estimation.particle_filter import BearingParticleFilter
from agents.leader.core import LeaderCore
from agents.observability import windowed_observability_matrix, windowed_observability_sv
from protocol.scenario import PFParams, load

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])
PARAMS = PFParams(n_particles=300, process_std=(0.005, 0.005, 0.005), init_std=(0.1, 0.1, 0.05))


def _warm_filter(seed: int = 3, steps: int = 30, w: float = 0.2) -> BearingParticleFilter:
    pf = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(seed))
    g = np.random.default_rng(seed + 100)
    for k in range(steps):
        if k:
            pf.predict(0.4, w, 0.01)
        pf.update(np.array([0.8, -0.5]) + 0.05 * g.standard_normal(2))
        pf.estimate()
    return pf


def test_kernel2_equals_the_general_kernel_bit_for_bit():
    """The K = 2 kernel runs the general block kernel's arithmetic in the same order."""
    a = _warm_filter()
    a.predict(0.4, 0.2, 0.01)
    b = copy.deepcopy(a)
    zl = [0.83, -0.47]
    ll_a = a.proposal.update(zl, a.landmarks_xy, a._lm_list).copy()  # K = 2, N <= block: the K = 2 kernel
    ll_b = b.proposal.kernel_update(zl, b.landmarks_xy, b._lm_list).copy()
    assert np.array_equal(ll_a, ll_b)
    assert np.array_equal(a.particles, b.particles)
    assert a.proposal.p6 == b.proposal.p6
    assert a.proposal._k2 is not None and b.proposal._k2 is None  # each took its own path


@pytest.mark.parametrize("w", [0.0, 0.3, -0.6])
def test_predict_turning_the_stored_trig_matches_fresh_sin_cos(w):
    """After an update, predict turns the stored cos/sin of the headings by dth/2 instead of new
    sin/cos passes: the same cloud, kernel covariance and mean to rounding (straight: identical cloud)."""
    a = _warm_filter()
    b = copy.deepcopy(a)
    b.particle_set.mean_cache = b.particle_set.mean_cache[:3] + (None, None)  # no stored sums: fresh sin/cos
    a.predict(0.4, w, 0.01)
    b.predict(0.4, w, 0.01)
    if w == 0.0:
        assert np.array_equal(a.particles, b.particles)
    assert np.allclose(a.particles, b.particles, rtol=0, atol=1e-14)
    assert np.allclose(a.P, b.P, rtol=1e-12, atol=0)
    ma, ca = a.estimate()
    mb, cb = b.estimate()
    assert np.allclose(ma, mb, rtol=0, atol=1e-13) and np.allclose(ca, cb, rtol=1e-11, atol=0)


def test_copies_and_pickles_run_on_their_own_store():
    """The filter keeps views of its particle store; a copy or a pickle makes its own."""
    import pickle

    a = _warm_filter()
    copies = [copy.deepcopy(a), pickle.loads(pickle.dumps(a))]
    for k in range(20):
        for f in [a, *copies]:
            f.predict(0.4, 0.3, 0.01)
            f.update(np.array([0.8, -0.5 + 0.01 * k]))
    ma, ca = a.estimate()
    for b in copies:
        mb, cb = b.estimate()
        assert np.array_equal(ma, mb) and np.array_equal(ca, cb) and np.array_equal(a.particles, b.particles)
        assert not np.shares_memory(b.particles, a.particles)


def test_read_out_is_the_weighted_mean_and_covariance():
    pf = _warm_filter()
    mean, cov = pf.estimate()
    X, w = pf.particles, pf.weights
    m = np.array([w @ X[:, 0], w @ X[:, 1], math.atan2(w @ np.sin(X[:, 2]), w @ np.cos(X[:, 2]))])
    d = X - m
    d[:, 2] = wrap(d[:, 2])
    assert np.allclose(mean, m, rtol=0, atol=1e-14)
    assert np.allclose(cov, (d * w[:, None]).T @ d + pf.P, rtol=1e-12, atol=0)
    assert pf.n_eff == pytest.approx(1.0 / (w @ w), rel=1e-12)
    assert w.sum() == pytest.approx(1.0, abs=1e-14)


def test_weights_are_a_copy_and_assignable():
    pf = _warm_filter()
    w = pf.weights
    w[:] = 0.0  # a copy: the filter is not touched
    assert pf.weights.sum() == pytest.approx(1.0)
    new = np.random.default_rng(0).random(pf.n)
    new /= new.sum()
    pf.weights = new
    X = pf.particles
    assert np.array_equal(pf.weights, new)
    assert pf.estimate()[0][0] == pytest.approx(new @ X[:, 0], abs=1e-14)
    with pytest.raises(ValueError, match="weights"):
        pf.weights = np.ones(3)


def test_setting_particles_after_an_update_resets_the_read_out():
    pf = _warm_filter()
    g = np.random.default_rng(1)
    new = np.column_stack((g.normal(2.0, 0.1, pf.n), g.normal(-1.0, 0.1, pf.n), g.normal(0.3, 0.02, pf.n)))
    pf.particles = new
    mean, _ = pf.estimate()
    w = pf.weights
    assert mean[0] == pytest.approx(w @ new[:, 0], abs=1e-13) and mean[1] == pytest.approx(w @ new[:, 1], abs=1e-13)
    assert np.array_equal(pf.particles, new)


def test_an_outlier_for_every_particle_still_gives_normalised_weights():
    """Weights are exp(log w + loglik) normalised, without a shift by the max; when every weight
    would underflow (here: both bearings pi/2 off for the whole cloud) the max shift is used."""
    pf = _warm_filter()
    before = pf.weights
    mean, _ = pf.estimate()
    z_true = lmod.bearings(mean, LM2)
    pf.predict(0.4, 0.2, 0.01)
    pf.update(wrap(z_true + np.array([math.pi / 2, -math.pi / 2])))
    w = pf.weights
    assert np.all(np.isfinite(w)) and w.sum() == pytest.approx(1.0, abs=1e-12) and 1.0 <= pf.n_eff <= pf.n
    assert not np.array_equal(w, before)
    assert np.all(np.isfinite(pf.estimate()[1]))


def test_lists_from_the_core_equal_the_public_update():
    """LeaderCore hands the PF Python lists (_update); the public update takes arrays and masks."""
    a = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(9))
    b = BearingParticleFilter(PARAMS, LM2, np.random.default_rng(9))
    g = np.random.default_rng(10)
    for k in range(60):
        if k:
            a.predict(0.4, 0.1, 0.01)
            b.predict(0.4, 0.1, 0.01)
        z = np.array([0.8, -0.5]) + 0.05 * g.standard_normal(2)
        valid = g.random(2) > 0.2
        if k % 17 == 5:
            z[1] = np.nan
        a.update(z, valid)
        used = [bool(v) and math.isfinite(x) for v, x in zip(valid, z)]
        b.update_lists([float(x) if u else 0.0 for x, u in zip(z, used)], used)
        ma, ca = a.estimate()
        mb, cb = b.estimate()
        assert np.array_equal(ma, mb) and np.array_equal(ca, cb)


def _reference_windowed_matrix(p, u, dt_s, lm, valid=None):
    """The windowed observability matrix as first written (one expression per quantity)."""
    dth = u[:, 1] * dt_s
    small = np.abs(dth) < 1e-9
    chord = np.where(small, u[:, 0] * dt_s, 2.0 * u[:, 0] / np.where(small, 1.0, u[:, 1]) * np.sin(dth / 2.0))
    mid = p[:, 2] + dth / 2.0
    a = np.concatenate(([0.0], np.cumsum(-chord * np.sin(mid))[:-1]))
    b = np.concatenate(([0.0], np.cumsum(chord * np.cos(mid))[:-1]))
    dx = lm[None, :, 0] - p[:, 0:1]
    dy = lm[None, :, 1] - p[:, 1:2]
    r2 = dx * dx + dy * dy
    hx, hy = dy / r2, -dx / r2
    O = np.stack((hx, hy, hx * a[:, None] + hy * b[:, None] - 1.0), axis=2)
    if valid is not None:
        O = O * np.asarray(valid, dtype=bool)[:, :, None]
    return O.reshape(-1, 3)


@pytest.mark.parametrize("turn", ["straight", "turning", "mixed"])
def test_windowed_observability_matrix_equals_the_reference_bit_for_bit(turn):
    g = np.random.default_rng({"straight": 0, "turning": 1, "mixed": 2}[turn])
    lm = np.array([[5.0, 5.0], [10.0, -5.0], [-4.0, 7.0]])
    for _ in range(50):
        wn, k = int(g.integers(1, 60)), int(g.integers(1, 4))
        p = g.normal(0.0, 3.0, (wn, 3))
        w = {"straight": np.zeros(wn), "turning": g.uniform(-1, 1, wn),
             "mixed": g.choice([0.0, 0.6, -0.3, 1e-12], wn)}[turn]
        u = np.column_stack((g.uniform(0, 1, wn), w))
        valid = g.random((wn, k)) > 0.2 if wn % 2 else None
        ref = _reference_windowed_matrix(p, u, 0.01, lm[:k], valid)
        assert np.array_equal(windowed_observability_matrix(p, u, 0.01, lm[:k], valid), ref)
        if ref.shape[0] >= 3:
            assert windowed_observability_sv(p, u, 0.01, lm[:k], valid) == float(
                np.linalg.svd(ref, compute_uv=False)[2])


def test_core_index_uses_the_last_window_oldest_first():
    """LeaderCore's ring buffers, read oldest first after wrapping, give the index of the explicit
    window of its last `obs_window` estimates, commands and masks."""
    sc = load("paper_2lm")
    core = LeaderCore(sc, 1, sc.rng("agent", 1), obs_window=7)
    g = np.random.default_rng(4)
    means, cmds, masks = [], [], []
    for k in range(95):
        ok = [bool(g.random() > 0.1), bool(g.random() > 0.1)]
        out = core.step(k, [(1, 0.8 + 0.01 * g.standard_normal(), ok[0]), (2, -0.5, ok[1])])
        means.append(out.mean)
        cmds.append(out.command)
        masks.append(ok)
        if k % core._obs_every == 0:
            lo = max(0, k + 1 - 7)
            want = windowed_observability_sv(np.array(means[lo:]), np.array(cmds[lo:]), core.dt_s,
                                              core.landmarks_xy, np.array(masks[lo:]))
            assert out.obs_sv == want
