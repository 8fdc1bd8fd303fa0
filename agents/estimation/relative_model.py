"""Pure: the follower's model (its belief) of the relative state to its leader, reading 1.

State s = [rho, phi, alpha] (m, rad, rad):

    rho   = |p_l - p_f|                                 range to the leader
    phi   = atan2(y_l - y_f, x_l - x_f) - theta_f      bearing of the leader in the follower's
                                                        frame, counter-clockwise from its heading
    alpha = theta_l - theta_f                           relative heading

Inputs u1 = (v1, w1) of the leader and u2 = (v2, w2) of the follower (m/s, rad/s). With
delta = phi - alpha (reading 1 of docs/follower.md; the paper's Eq. 28 prints delta = phi + alpha,
which no geometry satisfies -- tests/unit/test_geometry.py shows the printed form failing):

    rho'   = v1 cos(delta) - v2 cos(phi)
    phi'   = (-v1 sin(delta) + v2 sin(phi)) / rho - w2
    alpha' = w1 - w2

Derivation: with beta = phi + theta_f the world bearing of the line of sight and e_r, e_t its unit
radial/tangential vectors, rho' = (p_l' - p_f') . e_r and beta' = (p_l' - p_f') . e_t / rho, where
theta_l - beta = alpha - phi = -delta and theta_f - beta = -phi.

Reduced output z = [rho, phi] (Eq. 33): z' = L(s) U1 + M(s) U2 with

    L(s) = [[cos delta, 0], [-sin delta / rho, 0]]
    M(s) = [[-cos phi, 0], [sin phi / rho, -1]],   det M = cos(phi)

Discrete step used by the UKF. Two are offered:

* ``step_exact`` (default): both robots move on the closed-form arc of a unicycle with constant
  input over dt (the same arc the world integrates), expressed in the follower's frame at step k.
  Exact for piecewise-constant inputs; no Euler error at any dt.
* ``step_euler``: s + dt f(s, u1, u2), the paper's Eq. 32. Its one-step error is O(dt^2) (about
  1e-5 m at dt = 0.01 s, 0.4 m/s, rho = 0.45 m), and it fails at Tc = 0.2 s near rho_des.

All functions broadcast over a leading axis of states: s has shape (3,) or (N, 3).
Every output angle is wrapped to [-pi, pi).

Scalar twins for the UKF's hot path (plain floats and ``math``, no numpy: at 7 sigma points numpy's
per-call overhead is most of the cost): ``step_exact_scalar`` / ``step_euler_scalar`` take one state
as three floats and return a tuple, ``step_exact_points`` / ``step_euler_points`` map a sequence of
(rho, phi, alpha) tuples with the input-only terms computed once. Same formulas and order of
operations as the numpy versions, so they agree to rounding (tests/unit/test_scalar_hot_path.py).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from protocol.angles import wrap, wrap_f

FloatArray = NDArray[np.float64]

__all__ = [
    "RHO_FLOOR_M",
    "f_continuous",
    "step_euler",
    "step_exact",
    "step_euler_scalar",
    "step_exact_scalar",
    "step_euler_points",
    "step_exact_points",
    "measure",
    "L_matrix",
    "M_matrix",
    "chord",
]

# Smallest range the belief allows (m). Two robot bodies cannot be closer than this, and a belief of
# rho -> 0 makes phi' = (...)/rho blow up: sigma points and estimates are held at this floor.
RHO_FLOOR_M = 0.05

def _states(s: FloatArray) -> FloatArray:
    s = np.asarray(s, dtype=np.float64)
    if s.shape[-1:] != (3,) or s.ndim > 2:
        raise ValueError(f"state s must have shape (3,) or (N, 3) [rho, phi, alpha], got {s.shape}")
    return s


def _input(u: tuple[float, float] | FloatArray, name: str) -> tuple[float, float]:
    a = np.asarray(u, dtype=np.float64)
    if a.shape != (2,):
        raise ValueError(f"{name} must have shape (2,) (v_mps, w_radps), got {a.shape}")
    return float(a[0]), float(a[1])


def f_continuous(s: FloatArray, u1: tuple[float, float], u2: tuple[float, float]) -> FloatArray:
    """Continuous-time model s' = f(s, u1, u2), shape like s: [rho' (m/s), phi', alpha' (rad/s)].

    rho is held at RHO_FLOOR_M before dividing.
    """
    s = _states(s)
    v1, w1 = _input(u1, "u1")
    v2, w2 = _input(u2, "u2")
    rho = np.maximum(s[..., 0], RHO_FLOOR_M)
    phi, alpha = s[..., 1], s[..., 2]
    delta = phi - alpha
    out = np.empty_like(s)
    out[..., 0] = v1 * np.cos(delta) - v2 * np.cos(phi)
    out[..., 1] = (-v1 * np.sin(delta) + v2 * np.sin(phi)) / rho - w2
    out[..., 2] = w1 - w2
    return out


def step_euler(s: FloatArray, u1: tuple[float, float], u2: tuple[float, float], dt_s: float) -> FloatArray:
    """Eq. 32: s(k+1) = s(k) + dt f(s(k), u(k)); angles wrapped, rho held >= RHO_FLOOR_M."""
    s = _states(s)
    out = s + dt_s * f_continuous(s, u1, u2)
    out[..., 0] = np.maximum(out[..., 0], RHO_FLOOR_M)
    out[..., 1:] = wrap(out[..., 1:])
    return out


def chord(v_mps: float, w_radps: float, dt_s: float) -> float:
    """Length (m) of the chord of a unicycle arc over dt: 2 v/w sin(w dt / 2), -> v dt as w -> 0.

    The chord points along theta + w dt / 2 (the mid-arc heading).
    """
    half = 0.5 * w_radps * dt_s
    if abs(half) < 1e-9:
        return v_mps * dt_s
    return v_mps * dt_s * math.sin(half) / half


def step_exact(s: FloatArray, u1: tuple[float, float], u2: tuple[float, float], dt_s: float) -> FloatArray:
    """Exact one-step map for inputs held constant over dt (both robots on closed-form arcs).

    In the follower's frame at step k the follower is at the origin with heading 0 and the leader at
    rho (cos phi, sin phi) with heading alpha. After dt the follower has moved by chord c2 along
    w2 dt / 2 and turned by w2 dt; the leader has moved by chord c1 along alpha + w1 dt / 2. Then

        r = rho (cos phi, sin phi) + c1 (cos(alpha + w1 dt/2), sin(...)) - c2 (cos(w2 dt/2), sin(...))
        rho+ = |r|,  phi+ = atan2(r) - w2 dt,  alpha+ = alpha + (w1 - w2) dt.

    s: (3,) or (N, 3); returns the same shape, angles wrapped, rho held >= RHO_FLOOR_M.
    """
    s = _states(s)
    v1, w1 = _input(u1, "u1")
    v2, w2 = _input(u2, "u2")
    rho, phi, alpha = s[..., 0], s[..., 1], s[..., 2]
    c1, c2 = chord(v1, w1, dt_s), chord(v2, w2, dt_s)
    h1, h2 = 0.5 * w1 * dt_s, 0.5 * w2 * dt_s
    # r as a complex number: one exp per angle instead of a cos and a sin.
    r = rho * np.exp(1j * phi) + (c1 * np.exp(1j * (alpha + h1)) - complex(c2 * math.cos(h2), c2 * math.sin(h2)))
    out = np.empty_like(s)
    out[..., 0] = np.maximum(np.abs(r), RHO_FLOOR_M)
    out[..., 1] = wrap(np.angle(r) - 2.0 * h2)
    out[..., 2] = wrap(alpha + (w1 - w2) * dt_s)
    return out


def _pair(u, name: str) -> tuple[float, float]:
    """(v, w) as two floats; a tuple of two floats passes as is, anything else goes through _input."""
    if type(u) is tuple and len(u) == 2 and type(u[0]) is float and type(u[1]) is float:
        return u
    return _input(u, name)


State3 = tuple[float, float, float]


def step_exact_points(states, u1: tuple[float, float], u2: tuple[float, float], dt_s: float) -> list[State3]:
    """step_exact over a sequence of states given as (rho, phi, alpha) float tuples; returns a list.

    Plain floats: r = (rx, ry) as in step_exact (rho cos phi + (c1 cos(alpha + h1) - c2 cos h2), ...),
    rho+ = hypot, phi+ = wrap(atan2 - 2 h2), alpha+ = wrap(alpha + (w1 - w2) dt), rho+ >= RHO_FLOOR_M.
    """
    v1, w1 = _pair(u1, "u1")
    v2, w2 = _pair(u2, "u2")
    c1, c2 = chord(v1, w1, dt_s), chord(v2, w2, dt_s)
    h1, h2 = 0.5 * w1 * dt_s, 0.5 * w2 * dt_s
    kx, ky = c2 * math.cos(h2), c2 * math.sin(h2)
    turn = 2.0 * h2
    dal = (w1 - w2) * dt_s
    cos, sin, atan2, hypot = math.cos, math.sin, math.atan2, math.hypot
    floor = RHO_FLOOR_M
    out = []
    for rho, phi, alpha in states:
        a = alpha + h1
        rx = rho * cos(phi) + (c1 * cos(a) - kx)
        ry = rho * sin(phi) + (c1 * sin(a) - ky)
        r = hypot(rx, ry)
        out.append((floor if r < floor else r,
                    wrap_f(atan2(ry, rx) - turn),
                    wrap_f(alpha + dal)))
    return out


def step_exact_scalar(rho: float, phi: float, alpha: float, u1: tuple[float, float],
                      u2: tuple[float, float], dt_s: float) -> State3:
    """step_exact for one state in plain floats: returns (rho+, phi+, alpha+)."""
    return step_exact_points(((rho, phi, alpha),), u1, u2, dt_s)[0]


def step_euler_points(states, u1: tuple[float, float], u2: tuple[float, float], dt_s: float) -> list[State3]:
    """step_euler over a sequence of (rho, phi, alpha) float tuples; returns a list of tuples."""
    v1, w1 = _pair(u1, "u1")
    v2, w2 = _pair(u2, "u2")
    cos, sin = math.cos, math.sin
    floor = RHO_FLOOR_M
    da = dt_s * (w1 - w2)
    out = []
    for rho, phi, alpha in states:
        rg = floor if rho < floor else rho
        delta = phi - alpha
        r = rho + dt_s * (v1 * cos(delta) - v2 * cos(phi))
        p = phi + dt_s * ((-v1 * sin(delta) + v2 * sin(phi)) / rg - w2)
        out.append((floor if r < floor else r, wrap_f(p), wrap_f(alpha + da)))
    return out


def step_euler_scalar(rho: float, phi: float, alpha: float, u1: tuple[float, float],
                      u2: tuple[float, float], dt_s: float) -> State3:
    """step_euler for one state in plain floats: returns (rho+, phi+, alpha+)."""
    return step_euler_points(((rho, phi, alpha),), u1, u2, dt_s)[0]


def measure(s: FloatArray) -> FloatArray:
    """Output y = h(s) = [phi, alpha] (rad): shape (2,) or (N, 2)."""
    s = _states(s)
    return s[..., 1:3].copy()


def L_matrix(s: FloatArray) -> FloatArray:
    """L(s) of Eq. 33 under reading 1, (2, 2): [[cos delta, 0], [-sin delta / rho, 0]]."""
    s = _states(s)
    if s.ndim != 1:
        raise ValueError(f"L_matrix takes one state of shape (3,), got {s.shape}")
    rho = max(float(s[0]), RHO_FLOOR_M)
    delta = float(s[1] - s[2])
    return np.array([[math.cos(delta), 0.0], [-math.sin(delta) / rho, 0.0]])


def M_matrix(s: FloatArray) -> FloatArray:
    """M(s) of Eq. 33 under reading 1, (2, 2): [[-cos phi, 0], [sin phi / rho, -1]]; det = cos phi."""
    s = _states(s)
    if s.ndim != 1:
        raise ValueError(f"M_matrix takes one state of shape (3,), got {s.shape}")
    rho = max(float(s[0]), RHO_FLOOR_M)
    phi = float(s[1])
    return np.array([[-math.cos(phi), 0.0], [math.sin(phi) / rho, -1.0]])
