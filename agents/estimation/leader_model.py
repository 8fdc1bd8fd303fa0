"""The leader's own model (its belief) of its unicycle and its landmark bearings, with Jacobians.

State x = [p_x, p_y, theta] (m, m, rad); input u = (v, w) (m/s, rad/s), held over a step dt (s).

Motion (Eq. 1, integrated exactly over a step of constant input, the closed-form arc):

    dtheta = w dt,   c = 2 v / w sin(dtheta / 2)   (c = v dt when |w dt| < 1e-9),
    mid    = theta + dtheta / 2,
    f(x, u) = [p_x + c cos(mid),  p_y + c sin(mid),  wrap(theta + dtheta)].

Discrete model used by every filter and by the bound:  x_{k+1} = f(x_k, u_k) + q_k,
q_k ~ N(0, Q), Q = diag(sigma_x^2, sigma_y^2, sigma_theta^2) per step (additive, per-step std).

Bearing to landmark j at (l_x, l_y) (Eq. 2):

    h_j(x) = wrap(atan2(l_y - p_y, l_x - p_x) - theta),   z_j = h_j(x) + r_j,  r_j ~ N(0, sigma_b^2).

Jacobians:

    F = df/dx = [[1, 0, -c sin(mid)], [0, 1, c cos(mid)], [0, 0, 1]]
    H_j = dh_j/dx = [ dy_j / r_j^2,  -dx_j / r_j^2,  -1 ],   dx_j = l_x - p_x, dy_j = l_y - p_y,
                                                         r_j^2 = dx_j^2 + dy_j^2.

F is a shear (identity plus entries in column 2 only), so a product of F's is the identity plus the
sum of those entries: used by the windowed observability index.

The world keeps its own copy of the truth (world/kinematics.py); agents never import world/, and a
unit test checks that both agree.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from protocol.angles import wrap

FloatArray = NDArray[np.float64]

__all__ = [
    "circular_mean",
    "step_many",
    "step",
    "motion_jacobian",
    "bearings_many",
    "bearings",
    "bearing_jacobian",
    "check_shape",
]


def check_shape(name: str, a: FloatArray, shape: tuple[int | None, ...]) -> FloatArray:
    """Return `a` as float64, or raise ValueError naming the expected and received shapes.

    `None` in `shape` matches any length on that axis.
    """
    arr = np.asarray(a, dtype=np.float64)
    ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def circular_mean(angles: FloatArray, weights: FloatArray | None = None) -> float:
    """Weighted circular mean atan2(sum w sin a, sum w cos a) of angles (N,), in [-pi, pi)."""
    a = np.asarray(angles, dtype=np.float64)
    if weights is None:
        s, c = np.sin(a).sum(), np.cos(a).sum()
    else:
        s, c = weights @ np.sin(a), weights @ np.cos(a)
    return float(wrap(np.arctan2(s, c)))


def _arc(theta: FloatArray, v: FloatArray | float, w: FloatArray | float, dt_s: float):
    dth = np.asarray(w, dtype=np.float64) * dt_s
    small = np.abs(dth) < 1e-9
    safe_w = np.where(small, 1.0, w)
    chord = np.where(small, np.asarray(v, dtype=np.float64) * dt_s, 2.0 * v / safe_w * np.sin(dth / 2.0))
    return chord, theta + dth / 2.0, dth


def step_many(x: FloatArray, v: FloatArray | float, w: FloatArray | float, dt_s: float,
              out: FloatArray | None = None) -> FloatArray:
    """f(x, u) for N poses at once: x (N, 3) -> (N, 3), theta wrapped. v, w scalars or (N,)."""
    x = check_shape("x", x, (None, 3))
    chord, mid, dth = _arc(x[:, 2], v, w, dt_s)
    if out is None:
        out = np.empty_like(x)
    th_new = wrap(x[:, 2] + dth)
    out[:, 0] = x[:, 0] + chord * np.cos(mid)
    out[:, 1] = x[:, 1] + chord * np.sin(mid)
    out[:, 2] = th_new
    return out


def step(x: FloatArray, v: float, w: float, dt_s: float) -> FloatArray:
    """f(x, u) for one pose (3,) -> (3,)."""
    x = check_shape("x", x, (3,))
    return step_many(x[None, :], v, w, dt_s)[0]


def motion_jacobian(x: FloatArray, v: float, w: float, dt_s: float) -> FloatArray:
    """F = df/dx (3, 3) at pose x (3,) for input (v, w) over dt."""
    x = check_shape("x", x, (3,))
    dth = w * dt_s
    chord = v * dt_s if abs(dth) < 1e-9 else 2.0 * v / w * np.sin(dth / 2.0)
    mid = x[2] + dth / 2.0
    F = np.eye(3)
    F[0, 2] = -chord * np.sin(mid)
    F[1, 2] = chord * np.cos(mid)
    return F


def bearings_many(x: FloatArray, landmarks_xy: FloatArray) -> FloatArray:
    """h(x) for N poses (N, 3) and K landmarks (K, 2) -> (N, K) bearings (rad), wrapped."""
    x = check_shape("x", x, (None, 3))
    lm = check_shape("landmarks_xy", landmarks_xy, (None, 2))
    ang = np.arctan2(lm[None, :, 1] - x[:, 1:2], lm[None, :, 0] - x[:, 0:1]) - x[:, 2:3]
    return wrap(ang)


def bearings(x: FloatArray, landmarks_xy: FloatArray) -> FloatArray:
    """h(x) for one pose (3,) -> (K,)."""
    x = check_shape("x", x, (3,))
    return bearings_many(x[None, :], landmarks_xy)[0]


def bearing_jacobian(x: FloatArray, landmarks_xy: FloatArray) -> FloatArray:
    """H = dh/dx (K, 3) at pose x (3,): rows [dy/r^2, -dx/r^2, -1], dx = l_x - p_x, dy = l_y - p_y."""
    x = check_shape("x", x, (3,))
    lm = check_shape("landmarks_xy", landmarks_xy, (None, 2))
    dx = lm[:, 0] - x[0]
    dy = lm[:, 1] - x[1]
    r2 = dx * dx + dy * dy
    H = np.empty((lm.shape[0], 3))
    H[:, 0] = dy / r2
    H[:, 1] = -dx / r2
    H[:, 2] = -1.0
    return H
