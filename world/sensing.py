"""Pure: what each robot's sensors would see, from true poses.

Leader to landmark k (Eq. 2): gamma_k = atan2(y_k - y, x_k - x) - theta, wrapped to [-pi, pi).
Follower to its leader: phi = atan2(y_l - y_f, x_l - x_f) - theta_f (bearing of the leader in the
follower's frame, counter-clockwise from its heading) and alpha = theta_l - theta_f, both wrapped.
This is reading 1 of docs/conventions.md, under which the relative model is exact.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from protocol.angles import wrap, wrap_f

FloatArray = NDArray[np.float64]

__all__ = ["bearings_to_landmarks", "relative_observation", "relative_xyt", "bearing_range"]


def bearings_to_landmarks(pose: FloatArray, landmarks_xy: FloatArray) -> FloatArray:
    """Noise-free bearings (K,) from pose (3,) to landmarks (K, 2)."""
    lm = np.asarray(landmarks_xy, dtype=np.float64).reshape(-1, 2)
    return wrap(np.arctan2(lm[:, 1] - pose[1], lm[:, 0] - pose[0]) - pose[2])


def relative_observation(follower: FloatArray, leader: FloatArray) -> tuple[float, float, float]:
    """Noise-free (rho, phi, alpha) of `leader` seen from `follower`."""
    return relative_xyt(float(follower[0]), float(follower[1]), float(follower[2]),
                        float(leader[0]), float(leader[1]), float(leader[2]))


def relative_xyt(fx: float, fy: float, fth: float, lx: float, ly: float, lth: float) -> tuple[float, float, float]:
    """`relative_observation` on plain floats: (rho, phi, alpha) of leader (lx, ly, lth) from (fx, fy, fth)."""
    dx, dy = lx - fx, ly - fy
    return math.hypot(dx, dy), wrap_f(math.atan2(dy, dx) - fth), wrap_f(lth - fth)


def bearing_range(x: float, y: float, th: float, lx: float, ly: float) -> tuple[float, float]:
    """Noise-free (bearing, range) of one landmark (lx, ly) from pose (x, y, th), plain floats (Eq. 2)."""
    dx, dy = lx - x, ly - y
    return wrap_f(math.atan2(dy, dx) - th), math.hypot(dx, dy)
