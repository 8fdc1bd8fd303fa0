"""PCRB: trajectory-conditional and averaged recursions (Tichavsky et al. 1998)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.estimation import leader_model as lmod
from agents.estimation.bounds import pcrb_averaged, pcrb_trajectory, rmse_bound_theta, rmse_bound_xy
from agents.estimation.ekf import BearingEKF
from protocol.angles import wrap

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])
Q = np.array([0.005, 0.005, 0.005])
P0 = np.diag([0.1, 0.1, 0.05]) ** 2


def _traj(t=400, dt=0.01, seed=0, v=0.4, w=0.3, x0=None):
    g = np.random.default_rng(seed)
    x = np.zeros((t, 3))
    if x0 is not None:
        x[0] = x0
    u = np.tile([v, w], (t, 1))
    for k in range(1, t):
        x[k] = lmod.step(x[k - 1], v, w, dt) + Q * g.standard_normal(3)
    return x, u


def test_trajectory_bound_is_ekf_riccati_at_the_truth():
    x, u = _traj()
    B = pcrb_trajectory(x, u, 0.01, LM2, Q, 0.05, P0)
    assert B.shape == (400, 3, 3)
    # The same recursion by hand: an EKF whose linearisation points are the true states.
    P = np.linalg.inv(np.linalg.inv(P0) + sum(np.outer(h, h) for h in lmod.bearing_jacobian(x[0], LM2)) / 0.05**2)
    assert np.allclose(B[0], P, rtol=1e-10)
    for k in range(1, 400):
        F = lmod.motion_jacobian(x[k - 1], *u[k - 1], 0.01)
        H = lmod.bearing_jacobian(x[k], LM2)
        P = np.linalg.inv(np.linalg.inv(F @ P @ F.T + np.diag(Q**2)) + H.T @ H / 0.05**2)
        assert np.allclose(B[k], P, rtol=1e-8, atol=1e-14)


def test_averaged_bound_of_one_trajectory_equals_trajectory_bound():
    x, u = _traj(t=200)
    a = pcrb_averaged(x[None], u[None], 0.01, LM2, Q, 0.05, P0)
    b = pcrb_trajectory(x, u, 0.01, LM2, Q, 0.05, P0)
    assert np.allclose(a, b, rtol=1e-7, atol=1e-14)


def test_more_landmarks_tighter_bound_and_no_landmark_grows():
    x, u = _traj()
    b0 = rmse_bound_xy(pcrb_trajectory(x, u, 0.01, np.zeros((0, 2)), Q, 0.05, P0))
    b1 = rmse_bound_xy(pcrb_trajectory(x, u, 0.01, LM2[:1], Q, 0.05, P0))
    b2 = rmse_bound_xy(pcrb_trajectory(x, u, 0.01, LM2, Q, 0.05, P0))
    assert np.all(b2 <= b1 + 1e-12) and np.all(b1 <= b0 + 1e-12)
    assert b2[-1] < 0.8 * b0[-1]
    assert np.all(np.diff(b0) > 0)  # dead reckoning: the bound only grows
    th0 = rmse_bound_theta(pcrb_trajectory(x, u, 0.01, np.zeros((0, 2)), Q, 0.05, P0))
    assert th0[-1] == pytest.approx(np.sqrt(0.05**2 + 399 * 0.005**2), rel=1e-9)  # heading: random walk


def test_batch_matches_single_runs_and_masks():
    xs, us = zip(*(_traj(t=100, seed=s) for s in range(3)))
    X, U = np.array(xs), np.array(us)
    valid = np.ones((3, 100, 2), dtype=bool)
    valid[:, 50:, 1] = False
    B = pcrb_trajectory(X, U, 0.01, LM2, Q, 0.05, P0, valid)
    for r in range(3):
        assert np.allclose(B[r], pcrb_trajectory(X[r], U[r], 0.01, LM2, Q, 0.05, P0, valid[r]))
    full = pcrb_trajectory(X, U, 0.01, LM2, Q, 0.05, P0)
    assert np.all(rmse_bound_xy(B[:, 60:]) > rmse_bound_xy(full[:, 60:]))


def test_ekf_with_true_noise_is_not_below_the_bound_on_average():
    # 40 runs of a well-tuned EKF: mean squared position error >= bound (to MC tolerance).
    err2, bnd2 = [], []
    for s in range(40):
        g = np.random.default_rng(s)
        x, u = _traj(t=300, seed=100 + s, x0=np.array([0.1, 0.1, 0.05]) * g.standard_normal(3))
        ekf = BearingEKF(LM2, np.zeros(3), P0, Q, 0.05)
        for k in range(300):
            if k:
                ekf.predict(*u[k - 1], 0.01)
            ekf.update(wrap(lmod.bearings(x[k], LM2) + 0.05 * g.standard_normal(2)))
        err2.append(np.sum((ekf.x[:2] - x[-1, :2]) ** 2))
        B = pcrb_trajectory(x, u, 0.01, LM2, Q, 0.05, P0)
        bnd2.append(B[-1, 0, 0] + B[-1, 1, 1])
    assert np.mean(err2) > 0.6 * np.mean(bnd2)
    assert np.mean(err2) < 3.0 * np.mean(bnd2)


def test_shape_errors():
    x, u = _traj(t=10)
    with pytest.raises(ValueError, match=r"inputs must have shape \(10, 2\), got \(9, 2\)"):
        pcrb_trajectory(x, u[:9], 0.01, LM2, Q, 0.05, P0)
    with pytest.raises(ValueError, match=r"valid must have shape \(10, 2\)"):
        pcrb_trajectory(x, u, 0.01, LM2, Q, 0.05, P0, np.ones((10, 3), dtype=bool))
    with pytest.raises(ValueError, match=r"P0 must have shape \(3, 3\)"):
        pcrb_trajectory(x, u, 0.01, LM2, Q, 0.05, np.eye(2))
