"""RelativeUKF against filterpy's UnscentedKalmanFilter (the oracle), and on simulated truth."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from agents.estimation import relative_model as rm
from agents.estimation.ukf import RelativeUKF, filterpy_hooks
from protocol.angles import wrap
from protocol.scenario import UKFParams
from world.kinematics import step_exact
from world.sensing import relative_observation


def _oracle(params: UKFParams, s0, P0, model: str):
    fxs = rm.step_exact if model == "exact" else rm.step_euler
    pts = MerweScaledSigmaPoints(3, alpha=params.alpha, beta=params.beta, kappa=params.kappa)
    f = UnscentedKalmanFilter(dim_x=3, dim_z=2, dt=0.01, hx=lambda s: s[1:3].copy(),
                              fx=lambda s, dt, u1, u2: fxs(s, u1, u2, dt), points=pts, **filterpy_hooks())
    f.x = np.array(s0, dtype=float)
    f.P = np.array(P0, dtype=float)
    f.Q = np.diag(params.q)
    f.R = np.diag(params.r)
    return f


def _truth_run(n, seed, dt=0.01):
    """True relative states and inputs of two unicycles; the follower keeps turning (w2 > 0), so
    phi sweeps through +-pi again and again."""
    rng = np.random.default_rng(seed)
    pf, pl = np.array([0.0, 0.0, 0.0]), np.array([-0.3, 0.05, 0.3])
    out = []
    for _ in range(n):
        u1 = (rng.uniform(0.2, 0.6), rng.uniform(-1.0, 1.0))
        u2 = (rng.uniform(0.0, 0.3), rng.uniform(0.3, 1.5))
        s = np.array(relative_observation(pf, pl))
        z = wrap(s[1:] + rng.normal(0, 0.02, 2))
        out.append((s, z, u1, u2))
        pf, pl = step_exact(pf, *u2, dt), step_exact(pl, *u1, dt)
    return out


@pytest.mark.parametrize("model", ["exact", "euler"])
@pytest.mark.parametrize("params", [UKFParams(q=(5e-5, 3e-4, 5e-5), r=(3e-2, 3e-2)),
                                    UKFParams(q=(1e-4, 1e-3, 1e-3), r=(4e-4, 4e-4), alpha=0.5, beta=2.0, kappa=1.0)])
def test_matches_filterpy_over_many_steps(model, params):
    run = _truth_run(600, seed=3)
    s0 = np.array([0.5, run[0][1][0], run[0][1][1]])
    P0 = np.diag([0.01, 0.5, 0.5])
    mine, ref = RelativeUKF(params, s0, P0, model=model), _oracle(params, s0, P0, model)
    worst_x = worst_P = 0.0
    wrapped = False
    for k, (_, z, u1, u2) in enumerate(run):
        if k > 0:
            mine.predict(u1_prev, u2_prev, 0.01)
            ref.predict(dt=0.01, u1=u1_prev, u2=u2_prev)
            dx = mine.x - ref.x
            dx[1:] = wrap(dx[1:])
            worst_x = max(worst_x, np.abs(dx).max())
            worst_P = max(worst_P, np.abs(mine.P - ref.P).max())
        if k % 7 != 3:  # some steps without a measurement
            if k == 0:
                ref.sigmas_f = ref.points_fn.sigma_points(ref.x, ref.P)
            mine.update(z)
            ref.update(z)
            dx = mine.x - ref.x
            dx[1:] = wrap(dx[1:])
            worst_x = max(worst_x, np.abs(dx).max())
            worst_P = max(worst_P, np.abs(mine.P - ref.P).max())
        wrapped |= abs(mine.x[1]) > 3.0
        u1_prev, u2_prev = u1, u2
    print(f"worst |dx| {worst_x:.2e}, |dP| {worst_P:.2e}, phi crossed pi: {wrapped}")
    assert wrapped, "the run should take phi across +-pi"
    assert worst_x < 1e-9 and worst_P < 1e-9, (worst_x, worst_P)


def test_angles_wrap_across_pi():
    """A leader right behind (phi near +-pi): residuals and means must wrap, not average to 0."""
    p = UKFParams(q=(1e-6, 1e-6, 1e-6), r=(1e-4, 1e-4))
    f = RelativeUKF(p, np.array([0.5, np.pi - 0.01, -np.pi + 0.01]), np.diag([1e-4, 1e-2, 1e-2]))
    for _ in range(20):
        f.predict((0.0, 0.0), (0.0, 0.0), 0.01)
        f.update(np.array([-np.pi + 0.02, np.pi - 0.02]))
    assert abs(wrap(f.x[1] - (-np.pi + 0.02))) < 5e-3
    assert abs(wrap(f.x[2] - (np.pi - 0.02))) < 5e-3
    assert -np.pi <= f.x[1] < np.pi and -np.pi <= f.x[2] < np.pi


def test_tracks_truth_and_rho_stays_positive():
    run = _truth_run(1500, seed=5)
    s0 = np.array([0.45, run[0][1][0], run[0][1][1]])
    f = RelativeUKF(UKFParams(q=(1e-6, 1e-5, 1e-5), r=(4e-4, 4e-4)), s0, np.diag([0.02, 1.13, 1.13]))
    errs = []
    for k, (s, z, u1, u2) in enumerate(run):
        if k:
            f.predict(u1_prev, u2_prev, 0.01)
        f.update(z)
        assert f.x[0] > 0
        d = f.x - s
        d[1:] = wrap(d[1:])
        errs.append(d)
        u1_prev, u2_prev = u1, u2
    errs = np.array(errs[-500:])
    assert np.sqrt(np.mean(errs[:, 0] ** 2)) < 0.02  # rho, with relative motion across the LOS
    assert np.sqrt(np.mean(errs[:, 1] ** 2)) < 0.02


def test_bad_shapes():
    p = UKFParams()
    with pytest.raises(ValueError, match=r"s0 must have shape \(3,\), got \(2,\)"):
        RelativeUKF(p, np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match=r"P0 must have shape \(3, 3\) or \(3,\), got \(2, 2\)"):
        RelativeUKF(p, np.ones(3), np.eye(2))
    f = RelativeUKF(p, np.ones(3), np.eye(3))
    with pytest.raises(ValueError, match=r"z must have shape \(2,\), got \(3,\)"):
        f.update(np.zeros(3))
    with pytest.raises(ValueError, match=r"u1 must have shape \(2,\)"):
        f.predict((1.0,), (0.0, 0.0), 0.01)


def test_indefinite_covariance_is_repaired():
    f = RelativeUKF(UKFParams(), np.array([0.45, 0.5, 0.0]), np.diag([0.01, 0.01, 0.01]))
    assert f.repairs == 0
    f._P = np.array([[0.01, 0.02, 0.0], [0.02, 0.01, 0.0], [0.0, 0.0, 0.01]])  # eigenvalue -0.01
    f.predict((0.4, 0.0), (0.4, 0.0), 0.01)
    assert f.repairs >= 1
    assert np.linalg.eigvalsh(f.P).min() > 0 and np.isfinite(f.x).all()
    f._P = np.full((3, 3), np.nan)
    f.predict((0.4, 0.0), (0.4, 0.0), 0.01)
    assert np.isfinite(f.P).all() and np.isfinite(f.x).all()


def _gap_inputs(n, known):
    # leader driving a gentle arc, own robot stopped (the world holds a robot cut off from it)
    return [((0.4, 0.3), (0.0, 0.0), known(j)) for j in range(n)]


def test_predict_gap_with_every_input_known_is_the_plain_predictions():
    p = UKFParams()
    a = RelativeUKF(p, np.array([0.5, 0.7, 0.1]), np.diag(p.p0) * 0.01)
    b = RelativeUKF(p, np.array([0.5, 0.7, 0.1]), np.diag(p.p0) * 0.01)
    assert a.predict_gap(_gap_inputs(50, lambda j: True), 0.01, (0.25, 0.5)) == 0
    for u1, u2, _ in _gap_inputs(50, lambda j: True):
        b.predict(u1, u2, 0.01)
    assert a.x_tuple == b.x_tuple and a.P_tuple == b.P_tuple


def test_predict_gap_grows_p_like_a_constant_unknown_offset():
    """The added covariance matches a Monte Carlo of constant input offsets ~ N(0, sd^2) (the
    range's variance within 0.9-1.4x: never much below, the linearisation is a little wide), far
    above what white noise of the same size would add."""
    p = UKFParams(q=(0.0, 0.0, 0.0))
    s0, n, dt, sd = np.array([0.5, 0.7, 0.1]), 200, 0.01, (0.25, 0.5)
    f = RelativeUKF(p, s0, np.diag([1e-8, 1e-8, 1e-8]))
    assert f.predict_gap(_gap_inputs(n, lambda j: j < 50), dt, sd) == n - 50
    rng = np.random.default_rng(7)
    ends = []
    for dv, dw in rng.normal(0.0, sd, size=(1000, 2)):
        s = tuple(s0)
        for j in range(n):
            u1 = (0.4 + dv, 0.3 + dw) if j >= 50 else (0.4, 0.3)
            s = rm.step_exact_scalar(*s, u1, (0.0, 0.0), dt)
        ends.append(s[0])
    var_mc = float(np.var(ends))
    assert 0.9 * var_mc < f.P[0, 0] < 1.4 * var_mc
    white = (n - 50) * (sd[0] * dt) ** 2  # the same offsets drawn anew each step
    assert f.P[0, 0] > 20 * white


def test_predict_gap_rejects_a_bad_spread():
    f = RelativeUKF(UKFParams(), np.array([0.5, 0.7, 0.1]), np.diag(UKFParams().p0))
    with pytest.raises(ValueError, match="u1_sd"):
        f.predict_gap(_gap_inputs(3, lambda j: False), 0.01, (float("nan"), 0.5))
