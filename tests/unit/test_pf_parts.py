"""The particle filter's parts on their own: the particle set (reweighting, N_eff, resampling) and
each proposal class against a straightforward per-particle version of its equations."""

from __future__ import annotations

import copy
import math

import numpy as np

from protocol.angles import wrap
import pytest

from agents.estimation import leader_model as lmod
from agents.estimation.particle_filter import PROPOSALS, BearingParticleFilter
from agents.estimation.pf_gaussian_sum import GaussianSum
from agents.estimation.pf_particles import ParticleSet
from agents.estimation.pf_proposals import Bootstrap, Linearized
from protocol.scenario import PFParams

LM3 = np.array([[5.0, 5.0], [10.0, -5.0], [-4.0, 7.0]])
PARAMS = PFParams(n_particles=40, process_std=(0.02, 0.03, 0.01), bearing_std_rad=0.05,
                  init_std=(0.3, 0.2, 0.1), init_mean=(1.0, -0.5, 0.3))


def _filter(proposal: str, k: int = 2, seed: int = 0) -> BearingParticleFilter:
    return BearingParticleFilter(PARAMS, LM3[:k], np.random.default_rng(seed), proposal=proposal)


def test_the_proposal_table_names_each_class_once():
    assert dict(PROPOSALS) == {"bootstrap": Bootstrap, "linearized": Linearized, "gaussian_sum": GaussianSum}
    for name, cls in PROPOSALS.items():
        assert cls.name == name and type(_filter(name).proposal) is cls
    with pytest.raises(ValueError, match="proposal must be one of 'bootstrap', 'linearized', 'gaussian_sum'"):
        _filter("magic")


# ---- the particle set ----------------------------------------------------------------------------
def _set(n: int = 50, seed: int = 0, **kw) -> ParticleSet:
    opts = {"ess_ratio": 0.5, "preserve_moments": False, "jitter_bandwidth": 0.0} | kw
    ps = ParticleSet(n, np.random.default_rng(seed), **opts)
    g = np.random.default_rng(seed + 1)
    ps.X[...] = g.normal(0.0, [[1.0], [0.5], [0.2]], (3, n))
    return ps


def test_reweight_multiplies_normalises_and_gives_n_eff():
    ps = _set()
    g = np.random.default_rng(5)
    w0 = g.random(50)
    w0 /= w0.sum()
    ps.w[...] = w0
    ps.logw[...] = np.log(w0)
    ps.changed()
    ll = -0.5 * g.random(50)
    ps.reweight(ll)
    want = w0 * np.exp(ll)
    want /= want.sum()
    assert np.allclose(ps.w, want, rtol=1e-13, atol=0) and ps.w.sum() == pytest.approx(1.0, abs=1e-14)
    assert ps.n_eff == pytest.approx(1.0 / (want @ want), rel=1e-12) and ps.resample_count == 0
    mean, _ = ps.moments()
    X = ps.X
    assert np.allclose(mean, [want @ X[0], want @ X[1], math.atan2(want @ np.sin(X[2]), want @ np.cos(X[2]))],
                       rtol=0, atol=1e-14)
    ps.reweight(np.zeros(50))  # no information: the weights stay
    assert np.allclose(ps.w, want, rtol=1e-13, atol=0)


def test_low_n_eff_resamples_and_moment_restoration_keeps_the_weighted_moments():
    ll = np.zeros(50)
    ll[:5] = 3.0  # five particles carry most of the weight: N_eff well below N / 2
    plain, kept = _set(), _set(preserve_moments=True)
    for ps in (plain, kept):
        ps.reweight(ll)
    ref = _set(ess_ratio=0.0)  # never resamples: the weighted moments before resampling
    ref.reweight(ll)
    m_ref, c_ref = ref.moments()
    assert plain.resample_count == kept.resample_count == 1 and ref.resample_count == 0
    for ps in (plain, kept):
        assert np.array_equal(ps.w, np.full(50, 1 / 50)) and np.array_equal(ps.logw, np.zeros(50))
    # x, y exactly; theta to the difference between its circular and linear mean (the map is affine)
    m_kept, c_kept = kept.moments()
    assert np.allclose(m_kept[:2], m_ref[:2], rtol=0, atol=1e-12) and abs(m_kept[2] - m_ref[2]) < 1e-3
    assert np.allclose(c_kept, c_ref, rtol=1e-4, atol=1e-9)
    m_plain, c_plain = plain.moments()
    assert not np.allclose(c_plain, c_ref, rtol=0.1)  # without restoration the moments drift
    assert np.all(np.abs(plain.X[2]) <= math.pi) and np.all(np.abs(kept.X[2]) <= math.pi)


def test_a_copy_of_the_set_has_its_own_store_and_views():
    ps = _set()
    cp = copy.deepcopy(ps)
    cp.X[0] += 1.0
    assert not np.shares_memory(cp.X, ps.X) and np.shares_memory(cp.X, cp.store) and np.shares_memory(cp.w, cp.store)
    assert np.allclose(cp.store[0], ps.store[0] + 1.0)


# ---- the proposals -------------------------------------------------------------------------------
def test_bootstrap_moves_by_f_then_draws_q_at_the_update():
    f = _filter("bootstrap", k=2)
    prop = f.proposal
    x0 = f.particles.copy()
    f.predict(0.4, 0.3, 0.1)
    moved = lmod.step_many(x0, 0.4, 0.3, 0.1)
    assert prop.noise_pending
    assert np.allclose(f.particles[:, :2], moved[:, :2], rtol=0, atol=1e-15)
    assert np.allclose(wrap(f.particles[:, 2] - moved[:, 2]), 0.0, rtol=0, atol=1e-15)
    g = copy.deepcopy(f.rng)  # the next draw is the process noise
    before = f.particles.copy()
    z = [0.6, -0.4]
    ll = prop.update(z, f.landmarks_xy, f._lm_list)
    q = g.standard_normal((3, f.n)).T * np.asarray(PARAMS.process_std)
    assert not prop.noise_pending and np.allclose(f.particles, before + q, rtol=0, atol=1e-15)
    nu = wrap(np.array(z)[None, :] - lmod.bearings_many(f.particles, f.landmarks_xy))
    assert np.allclose(ll, -0.5 * (nu**2).sum(axis=1) / PARAMS.bearing_std_rad**2, rtol=1e-12, atol=0)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_linearized_samples_the_linearised_optimal_proposal(k):
    f = _filter("linearized", k=k)
    f.predict(0.4, 0.3, 0.1)
    m = f.particles.copy()  # f(x_i): the proposal's linearisation points
    g = copy.deepcopy(f.rng)  # its next draws: q (3, N), then r (K, N)
    z = wrap(lmod.bearings(np.array(PARAMS.init_mean), LM3[:k]) + 0.05)
    ll = f.proposal.update(z.tolist(), f.landmarks_xy, f._lm_list)
    q = g.standard_normal((3, f.n)) * np.asarray(PARAMS.process_std)[:, None]
    r = PARAMS.bearing_std_rad * g.standard_normal((k, f.n))
    Q, R = np.diag(np.asarray(PARAMS.process_std) ** 2), PARAMS.bearing_std_rad**2 * np.eye(k)
    for i in range(f.n):
        H = lmod.bearing_jacobian(m[i], LM3[:k])
        S = H @ Q @ H.T + R
        G = Q @ H.T @ np.linalg.inv(S)
        nu = wrap(z - lmod.bearings(m[i], LM3[:k]))
        x = m[i] + q[:, i] + G @ (nu - H @ q[:, i] - r[:, i])
        assert np.allclose(f.particles[i], x, rtol=0, atol=1e-12)
        assert ll[i] == pytest.approx(-0.5 * (nu @ np.linalg.solve(S, nu) + np.linalg.slogdet(S)[1]), rel=1e-10)
    assert not f.proposal.noise_pending


@pytest.mark.parametrize("k", [1, 2, 3])
def test_gaussian_sum_takes_an_ekf_step_per_kernel_and_for_p(k):
    f = _filter("gaussian_sum", k=k)
    P0 = f.P.copy()
    assert np.allclose(P0, np.diag(0.5 * np.asarray(PARAMS.init_std) ** 2), rtol=1e-15, atol=0)
    f.predict(0.4, 0.3, 0.1)
    mean = f.particle_set.mean_array()
    # F at the arc's mid-heading of the weighted mean: mid = new mean heading - dth / 2 (dth = 0.03)
    F = lmod.motion_jacobian(mean - np.array([0.0, 0.0, 0.03]), 0.4, 0.3, 0.1)
    assert np.allclose(f.P, F @ P0 @ F.T + np.diag(np.asarray(PARAMS.process_std) ** 2), rtol=1e-12, atol=1e-15)
    assert not f.proposal.noise_pending  # no sampling: the process noise is in P
    m, P = f.particles.copy(), f.P.copy()
    z = wrap(lmod.bearings(np.array(PARAMS.init_mean), LM3[:k]) + 0.05)
    ll = f.proposal.update(z.tolist(), f.landmarks_xy, f._lm_list)
    R = PARAMS.bearing_std_rad**2 * np.eye(k)
    for i in range(f.n):
        H = lmod.bearing_jacobian(m[i], LM3[:k])
        S = H @ P @ H.T + R
        nu = wrap(z - lmod.bearings(m[i], LM3[:k]))
        assert np.allclose(f.particles[i], m[i] + P @ H.T @ np.linalg.solve(S, nu), rtol=0, atol=1e-12)
        assert ll[i] == pytest.approx(-0.5 * (nu @ np.linalg.solve(S, nu) + np.linalg.slogdet(S)[1]), rel=1e-10)
    Hm = lmod.bearing_jacobian(mean, LM3[:k])
    Sm = Hm @ P @ Hm.T + R
    assert np.allclose(f.P, P - P @ Hm.T @ np.linalg.solve(Sm, Hm @ P), rtol=1e-10, atol=1e-15)
