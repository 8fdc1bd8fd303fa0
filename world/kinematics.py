"""Pure: the TRUE unicycle kinematics (Eq. 1), integrated exactly over a step of constant input.

x' = v cos(theta), y' = v sin(theta), theta' = w. The agents keep their own model (their belief);
tests/unit/test_geometry.py checks that the two agree.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["wrap", "step_exact", "step_exact_many"]


def wrap(a: FloatArray | float) -> FloatArray | float:
    """Wrap angle(s) to [-pi, pi)."""
    if isinstance(a, np.ndarray):
        return (a + np.pi) % (2.0 * np.pi) - np.pi
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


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
