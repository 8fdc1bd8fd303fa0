"""Pure: input-output feedback-linearising formation controller (Eq. 33-36), reading 1.

Output z = [rho, phi] (m, rad) of the relative state s = [rho, phi, alpha]; model
(agents/estimation/relative_model.py):

    z' = L(s) U1 + M(s) U2,   L = [[cos d, 0], [-sin d / rho, 0]],  M = [[-cos phi, 0], [sin phi / rho, -1]]

with d = phi - alpha, U1 = (v1, w1) the leader's input, U2 = (v2, w2) the follower's. The law

    U2 = M^-1 (C - L U1),   C = K (z_des - z) = [k1 (rho_des - rho), k2 wrap(phi_des - phi)]

gives z' = C: each output decays to its set point (rho with rate k1, phi with rate k2). The paper's
C = -K (s - s_des) is the same thing. Written out (det M = cos phi):

    v2 = (v1 cos d - C1) / cos phi
    w2 = (v2 sin phi - v1 sin d) / rho - C2

The second line is the phi row of M solved for w2 given v2; with v2 as in the first line it *is*
the second row of M^-1 (C - L U1). It is evaluated with the v2 actually applied (after the guards
below), so phi' = C2 holds exactly in the model even while v2 saturates: the bearing channel has
priority, which is what turns a follower out of the singularity.

Internal dynamics (alpha' = w1 - w2): at z = z_des and straight leader motion,
w2 = v1 sin(alpha) / (rho cos phi), so alpha = 0 is stable iff v1 cos(phi_des) > 0, i.e. the
follower is behind its leader (phi_des = pi/4 in the follower's frame; the paper's 5pi/4 is the
follower's bearing in the leader's frame, see docs/follower.md).

Guards (ControlParams):

* singularity: cos phi is replaced by c = sgn * max(sgn cos phi, cos_phi_min) with
  sgn = sign(cos phi_des): near cos phi = 0, and on the wrong side of it, v2 is computed as if the
  follower were at the edge of the band on the desired side (finite, and usually saturated to 0);
* forward only: v2 clipped to [v_min, v_max]; |w2| <= w_max;
* collision: if rho < rho_min and the leader is ahead (cos phi > 0), v2 <= 0 (clipped to v_min);
* yield: if the leader is beyond the singular band on the wrong side (sgn cos phi < -cos_phi_min:
  behind a follower that should be behind it, e.g. one that starts ahead), the law is not used.
  There the guard above would divide by the far edge of the band, flipping the range channel's
  sign: rho > rho_des sent the follower away at v_max and it looped for 8-14 s (measured,
  docs/follower.md). Instead w2 = w1 + K_YIELD wrap(alpha + beta) (the leader's heading, turned
  by beta) and, while the follower is in its leader's way (lateral offset -rho sin(phi - alpha)
  in the leader's frame within 2 rho_min of its path), v2 = v1 and beta = +-YIELD_ANGLE towards
  the side it is on (the set point's side when on the line): it clears the path without being
  caught up; beside the path beta = 0 and v2 = yield_speed_ratio v1: slower than its leader,
  which passes it. Once the leader is ahead again the law takes over.

Units: m, rad, s, m/s, rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.estimation.relative_model import RHO_FLOOR_M
from protocol.angles import wrap, wrap_f
from protocol.scenario import ControlParams

FloatArray = NDArray[np.float64]

__all__ = ["ControlTerms", "FormationController", "linearizing_input", "K_YIELD", "YIELD_ANGLE"]

K_YIELD = 2.0  # 1/s: how fast a yielding follower turns to its leader's heading (+ beta)
YIELD_ANGLE = 0.8  # rad: how far from its leader's heading it turns to clear its leader's path


@dataclass(frozen=True, slots=True)
class ControlTerms:
    """One evaluation of the law: the applied command and what went into it."""

    v_mps: float
    w_radps: float
    c: tuple[float, float]  # C = K (z_des - z): (m/s, rad/s)
    v_unsat_mps: float  # (v1 cos d - C1) / c_guarded, before clipping
    singular: bool  # the singularity guard replaced cos(phi)
    saturated: bool  # v or w was clipped
    collision_hold: bool  # the collision guard stopped forward motion
    yielding: bool = False  # the leader is behind: the yield rule, not the law, gave the command


def linearizing_input(s: FloatArray, u1: tuple[float, float], c: tuple[float, float]) -> FloatArray:
    """Unguarded U2 = M(s)^-1 (C - L(s) U1), (2,): the reference the guarded law reduces to."""
    s = np.asarray(s, dtype=np.float64)
    if s.shape != (3,):
        raise ValueError(f"s must have shape (3,), got {s.shape}")
    rho, phi, alpha = max(float(s[0]), RHO_FLOOR_M), float(s[1]), float(s[2])
    d = phi - alpha
    L = np.array([[math.cos(d), 0.0], [-math.sin(d) / rho, 0.0]])
    M = np.array([[-math.cos(phi), 0.0], [math.sin(phi) / rho, -1.0]])
    return np.linalg.solve(M, np.asarray(c, dtype=np.float64) - L @ np.asarray(u1, dtype=np.float64))


class FormationController:
    """Guarded feedback-linearising law for one follower with set point (rho_des_m, phi_des_rad)."""

    def __init__(self, params: ControlParams, rho_des_m: float, phi_des_rad: float) -> None:
        if not rho_des_m > 0:
            raise ValueError(f"rho_des_m must be > 0, got {rho_des_m}")
        if not 0 < params.cos_phi_min < 1:
            raise ValueError(f"cos_phi_min must be in (0, 1), got {params.cos_phi_min}")
        if params.w_max_radps <= 0 or params.v_max_mps < params.v_min_mps:
            raise ValueError("need w_max_radps > 0 and v_max_mps >= v_min_mps")
        self.params = params
        self.rho_des = float(rho_des_m)
        self.phi_des = float(wrap(phi_des_rad))
        cd = math.cos(self.phi_des)
        if abs(cd) < params.cos_phi_min:
            raise ValueError(
                f"phi_des = {phi_des_rad} rad lies in the singular band |cos phi| < {params.cos_phi_min}"
            )
        self.side = 1.0 if cd > 0 else -1.0
        self.k1 = params.k1  # the range gain in use (the follower raises it while it recovers)

    def terms(self, s: FloatArray, u1: tuple[float, float], rho_margin_m: float = 0.0) -> ControlTerms:
        """Evaluate the law at estimate s = [rho, phi, alpha] (3,) with leader input u1 = (v1, w1).

        s and u1 may be arrays or tuples of floats (the follower core passes tuples).
        ``rho_margin_m``: the range estimate's uncertainty (k standard deviations); the collision
        guard acts when rho - rho_margin_m < rho_min_m, not on the mean alone."""
        # (np.shape would cost more than the law itself; tuples of the right length skip it)
        if not (type(s) is tuple and len(s) == 3) and np.shape(s) != (3,):
            raise ValueError(f"s must have shape (3,), got {np.shape(s)}")
        if not (type(u1) is tuple and len(u1) == 2) and np.shape(u1) != (2,):
            raise ValueError(f"u1 must have shape (2,) (v1, w1), got {np.shape(u1)}")
        p = self.params
        rho = float(s[0])
        phi = float(s[1])
        alpha = float(s[2])
        v1 = float(u1[0])
        rho = rho if rho > RHO_FLOOR_M else RHO_FLOOR_M
        c1 = self.k1 * (self.rho_des - rho)
        c2 = p.k2 * wrap_f(self.phi_des - phi)
        d = phi - alpha
        cphi, sphi = math.cos(phi), math.sin(phi)
        cd, sd = math.cos(d), math.sin(d)
        sgn = self.side
        if sgn * cphi < -p.cos_phi_min:
            return self._yield(rho, phi, alpha, v1, float(u1[1]), c1, c2)
        singular = sgn * cphi < p.cos_phi_min
        cg = sgn * p.cos_phi_min if singular else cphi
        v_unsat = (v1 * cd - c1) / cg
        v = min(max(v_unsat, p.v_min_mps), p.v_max_mps)
        sat = v != v_unsat
        hold = False
        if rho - rho_margin_m < p.rho_min_m and cphi > 0.0 and v > 0.0:
            v = max(0.0, p.v_min_mps)  # stop (or the slowest allowed forward speed)
            hold = True
        w_raw = (v * sphi - v1 * sd) / rho - c2
        w = min(max(w_raw, -p.w_max_radps), p.w_max_radps)
        sat = sat or (w != w_raw)
        return ControlTerms(v_mps=v, w_radps=w, c=(c1, c2), v_unsat_mps=v_unsat, singular=singular,
                            saturated=sat, collision_hold=hold)

    def _yield(self, rho: float, phi: float, alpha: float, v1: float, w1: float, c1: float,
               c2: float) -> ControlTerms:
        """The leader is behind: drive slower than it, on its heading, out of its path (module docstring)."""
        p = self.params
        lateral = -rho * math.sin(phi - alpha)  # the follower's offset left of its leader's path
        if abs(lateral) < 2.0 * p.rho_min_m:  # in its leader's way: keep its speed, turn out of the path
            side = lateral if lateral != 0.0 else (-math.sin(self.phi_des) or -1.0)
            beta = YIELD_ANGLE if side > 0 else -YIELD_ANGLE
            v_raw = max(v1, 0.0)
        else:  # beside the path: on its leader's heading, slower, so that the leader passes
            beta = 0.0
            v_raw = p.yield_speed_ratio * max(v1, 0.0)
        v = min(max(v_raw, p.v_min_mps), p.v_max_mps)
        w_raw = w1 + K_YIELD * wrap_f(alpha + beta)
        w = min(max(w_raw, -p.w_max_radps), p.w_max_radps)
        return ControlTerms(v_mps=v, w_radps=w, c=(c1, c2), v_unsat_mps=v_raw, singular=True,
                            saturated=(v != v_raw) or (w != w_raw), collision_hold=False, yielding=True)

    def command(self, s: FloatArray, u1: tuple[float, float], rho_margin_m: float = 0.0) -> tuple[float, float]:
        """(v2, w2) in (m/s, rad/s) for estimate s (3,) and leader input u1 = (v1, w1)."""
        t = self.terms(s, u1, rho_margin_m)
        return t.v_mps, t.w_radps
