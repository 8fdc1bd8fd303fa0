"""Pure: the TRUE unicycle kinematics (Eq. 1), integrated exactly over a step of constant input.

x' = v cos(theta), y' = v sin(theta), theta' = w. The agents keep their own model (their belief);
tests/unit/test_geometry.py checks that the two agree.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from protocol.angles import wrap, wrap_f

FloatArray = NDArray[np.float64]

__all__ = ["step_exact", "step_exact_many", "step_exact_rows"]


def step_exact_many(poses: FloatArray, v: FloatArray, w: FloatArray, dt_s: float) -> FloatArray:
    """Integrate N unicycles over dt with constant (v, w): the closed-form arc, not Euler.

    poses: (N, 3) [x_m, y_m, theta_rad]; v, w: (N,). Returns a new (N, 3) array, theta wrapped.
    For |w dt| < 1e-9 the straight-line limit is used (no division by w).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3), got {poses.shape}")
    v = np.asarray(v, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    th = poses[:, 2]
    dth = w * dt_s
    small = np.abs(dth) < 1e-9
    safe_w = np.where(small, 1.0, w)
    # sin(th + dth) - sin(th) = 2 cos(th + dth/2) sin(dth/2): well conditioned for small dth.
    chord = np.where(small, v * dt_s, 2.0 * v / safe_w * np.sin(dth / 2.0))
    mid = th + dth / 2.0
    out = np.empty_like(poses)
    out[:, 0] = poses[:, 0] + chord * np.cos(mid)
    out[:, 1] = poses[:, 1] + chord * np.sin(mid)
    out[:, 2] = wrap(th + dth)
    return out


def step_exact(pose: FloatArray, v: float, w: float, dt_s: float) -> FloatArray:
    """One unicycle: pose (3,) -> pose (3,)."""
    return step_exact_many(np.asarray(pose, dtype=np.float64)[None, :], np.array([v]), np.array([w]), dt_s)[0]


def step_exact_rows(
    rows: list[list[float]], v: list[float], w: list[float], noise: list[list[float]],
    noise_std: tuple[float, float, float], dt_s: float,
) -> list[float]:
    """`step_exact_many` on plain floats, then additive noise `noise * noise_std`, theta wrapped again.

    rows, noise: N x [x_m, y_m, theta_rad]; v, w: N. Returns the N x 3 result flat (row-major). Per
    robot the same operations in the same order as `step_exact_many(rows, v, w, dt_s) + noise *
    noise_std` with theta re-wrapped, one float at a time: for the few robots of a formation numpy's
    per-call overhead costs far more than the arithmetic.
    """
    sin, cos = math.sin, math.cos
    sx, sy, st = noise_std
    out: list[float] = []
    for (x, y, th), vi, wi, (nx, ny, nt) in zip(rows, v, w, noise):
        dth = wi * dt_s
        if abs(dth) < 1e-9:
            chord = vi * dt_s
        else:
            chord = 2.0 * vi / wi * sin(dth / 2.0)
        mid = th + dth / 2.0
        t = wrap_f(th + dth)
        out += (x + chord * cos(mid) + nx * sx, y + chord * sin(mid) + ny * sy, wrap_f(t + nt * st))
    return out
