"""Posterior Cramer-Rao bound (PCRB) for the leader pose (Tichavsky, Muravchik, Nehorai 1998).

Model (leader_model.py): x_{k+1} = f(x_k, u_k) + q_k, q_k ~ N(0, Q); z_k = h(x_k) + r_k, r_k ~ N(0, R).
The Fisher information J_k of the posterior obeys (Tichavsky et al. 1998, Eq. 21)

    J_{k+1} = D22_k - D21_k (J_k + D11_k)^-1 D12_k,     J_0 = P_0^-1 + E[H_0^T R^-1 H_0]

with, for additive Gaussian noise,

    D11_k = E[F_k^T Q^-1 F_k],  D12_k = D21_k^T = -E[F_k^T] Q^-1,  D22_k = Q^-1 + E[H_{k+1}^T R^-1 H_{k+1}]

where F_k = df/dx(x_k, u_k), H_k = dh/dx(x_k) (only the valid bearings). Then any estimator has
E[(xhat_k - x_k)(xhat_k - x_k)^T] >= J_k^-1. Two versions:

* ``pcrb_averaged``: the expectations taken over R Monte Carlo true trajectories (the classic PCRB).
  It is loose here: averaging F over trajectories credits heading information no estimator can use.
* ``pcrb_trajectory``: the same recursion with the expectations dropped, evaluated along each true
  trajectory (equivalently the Riccati recursion J_{k+1} = (Q + F_k J_k^-1 F_k^T)^-1 + H^T R^-1 H
  of an EKF linearised at the truth). The RMSE bound is computed per run and then averaged: that is
  the comparison limit used for the PF (tight with two landmarks).

Shapes: poses (T, 3) or (R, T, 3) [m, m, rad]; inputs (T, 2) or (R, T, 2) [(v m/s, w rad/s)], input k
drives x_k -> x_{k+1} (the last one is unused); valid (T, K) or (R, T, K) bool. Returns J^-1, (T, 3, 3)
or (R, T, 3, 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.estimation.leader_model import check_shape

FloatArray = NDArray[np.float64]

__all__ = ["pcrb_trajectory", "pcrb_averaged", "rmse_bound_xy", "rmse_bound_theta"]


def _batch(poses, inputs, valid, landmarks_xy):
    p = np.asarray(poses, dtype=np.float64)
    single = p.ndim == 2
    if single:
        p = p[None]
    p = check_shape("poses", p, (None, None, 3))
    r, t, _ = p.shape
    u = np.asarray(inputs, dtype=np.float64)
    if single:
        u = u[None]
    if u.shape != (r, t, 2):
        raise ValueError(f"inputs must have shape {(t, 2) if single else (r, t, 2)}, got {np.asarray(inputs).shape}")
    lm = np.asarray(landmarks_xy, dtype=np.float64)
    lm = check_shape("landmarks_xy", lm.reshape(0, 2) if lm.size == 0 else lm, (None, 2))
    k = lm.shape[0]
    if valid is None:
        m = np.ones((r, t, k), dtype=bool)
    else:
        m = np.asarray(valid, dtype=bool)
        if single:
            m = m[None]
        if m.shape != (r, t, k):
            raise ValueError(f"valid must have shape {(t, k) if single else (r, t, k)}, got {np.asarray(valid).shape}")
    return p, u, m, lm, single


def _F(p: FloatArray, u: FloatArray, dt_s: float) -> FloatArray:
    """F for a batch: p (R, 3), u (R, 2) -> (R, 3, 3)."""
    v, w = u[:, 0], u[:, 1]
    dth = w * dt_s
    small = np.abs(dth) < 1e-9
    chord = np.where(small, v * dt_s, 2.0 * v / np.where(small, 1.0, w) * np.sin(dth / 2.0))
    mid = p[:, 2] + dth / 2.0
    F = np.broadcast_to(np.eye(3), (p.shape[0], 3, 3)).copy()
    F[:, 0, 2] = -chord * np.sin(mid)
    F[:, 1, 2] = chord * np.cos(mid)
    return F


def _HtRH(p: FloatArray, lm: FloatArray, mask: FloatArray, r_var: float) -> FloatArray:
    """sum over valid landmarks of H_j^T H_j / r_var, batch p (R, 3), mask (R, K) -> (R, 3, 3)."""
    out = np.zeros((p.shape[0], 3, 3))
    if lm.shape[0] == 0:
        return out
    dx = lm[None, :, 0] - p[:, 0:1]
    dy = lm[None, :, 1] - p[:, 1:2]
    r2 = dx * dx + dy * dy
    H = np.stack((dy / r2, -dx / r2, -np.ones_like(r2)), axis=2) * mask[:, :, None]  # (R, K, 3)
    return np.einsum("rki,rkj->rij", H, H) / r_var


def pcrb_trajectory(
    poses: FloatArray,
    inputs: FloatArray,
    dt_s: float,
    landmarks_xy: FloatArray,
    process_std: FloatArray,
    bearing_std_rad: float,
    P0: FloatArray,
    valid=None,
) -> FloatArray:
    """Trajectory-conditional bound J_k^-1 along each true trajectory: (T,3,3) or (R,T,3,3)."""
    p, u, m, lm, single = _batch(poses, inputs, valid, landmarks_xy)
    r, t, _ = p.shape
    Q = np.diag(check_shape("process_std", process_std, (3,)) ** 2)
    r_var = float(bearing_std_rad) ** 2
    out = np.empty((r, t, 3, 3))
    J = np.linalg.inv(check_shape("P0", P0, (3, 3)))[None] + _HtRH(p[:, 0], lm, m[:, 0], r_var)
    Jinv = np.linalg.inv(J)
    out[:, 0] = Jinv
    for k in range(t - 1):
        F = _F(p[:, k], u[:, k], dt_s)
        Ppred = F @ Jinv @ np.swapaxes(F, 1, 2) + Q
        J = np.linalg.inv(Ppred) + _HtRH(p[:, k + 1], lm, m[:, k + 1], r_var)
        Jinv = np.linalg.inv(J)
        out[:, k + 1] = Jinv
    return out[0] if single else out


def pcrb_averaged(
    poses: FloatArray,
    inputs: FloatArray,
    dt_s: float,
    landmarks_xy: FloatArray,
    process_std: FloatArray,
    bearing_std_rad: float,
    P0: FloatArray,
    valid=None,
) -> FloatArray:
    """Classic PCRB with the D-terms averaged over the R trajectories given: (T, 3, 3)."""
    p, u, m, lm, _ = _batch(poses, inputs, valid, landmarks_xy)
    r, t, _ = p.shape
    Q = np.diag(check_shape("process_std", process_std, (3,)) ** 2)
    Qi = np.linalg.inv(Q)
    r_var = float(bearing_std_rad) ** 2
    out = np.empty((t, 3, 3))
    J = np.linalg.inv(check_shape("P0", P0, (3, 3))) + _HtRH(p[:, 0], lm, m[:, 0], r_var).mean(axis=0)
    out[0] = np.linalg.inv(J)
    for k in range(t - 1):
        F = _F(p[:, k], u[:, k], dt_s)
        D11 = np.einsum("rji,jk,rkl->il", F, Qi, F) / r
        D12 = -np.mean(np.swapaxes(F, 1, 2), axis=0) @ Qi
        D22 = Qi + _HtRH(p[:, k + 1], lm, m[:, k + 1], r_var).mean(axis=0)
        J = D22 - D12.T @ np.linalg.solve(J + D11, D12)
        J = 0.5 * (J + J.T)
        out[k + 1] = np.linalg.inv(J)
    return out


def rmse_bound_xy(bound_cov: FloatArray) -> FloatArray:
    """Position RMSE bound sqrt(J^-1_xx + J^-1_yy) (m), shape (..., 3, 3) -> (...)."""
    return np.sqrt(bound_cov[..., 0, 0] + bound_cov[..., 1, 1])


def rmse_bound_theta(bound_cov: FloatArray) -> FloatArray:
    """Heading RMSE bound sqrt(J^-1_thth) (rad), shape (..., 3, 3) -> (...)."""
    return np.sqrt(bound_cov[..., 2, 2])
