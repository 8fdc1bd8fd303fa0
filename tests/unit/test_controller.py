"""Feedback-linearising controller: exact linearisation in the model, saturation, guards."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agents.control.feedback_linearization import K_YIELD, YIELD_ANGLE, FormationController, linearizing_input
from agents.estimation.relative_model import f_continuous
from protocol.angles import wrap_f
from protocol.scenario import ControlParams

WIDE = ControlParams(k1=0.85, k2=0.15, v_min_mps=-1e9, v_max_mps=1e9, w_max_radps=1e9, cos_phi_min=1e-6,
                     rho_min_m=0.0)


def _random_states(n, seed, cos_min=0.2):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        s = np.array([rng.uniform(0.2, 2.0), rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi)])
        if abs(math.cos(s[1])) > cos_min:
            out.append((s, (rng.uniform(0.0, 1.0), rng.uniform(-1.0, 1.0))))
    return out


def test_exact_linearisation_z_dot_equals_C():
    """Without active limits: [rho', phi'] = C = K (z_des - z) in the model, and U2 = M^-1 (C - L U1)."""
    for s, u1 in _random_states(300, 1):
        phi_des = 0.3 if math.cos(s[1]) > 0 else math.pi - 0.3  # same side as s: no guard
        ctl = FormationController(WIDE, rho_des_m=0.6, phi_des_rad=phi_des)
        t = ctl.terms(s, u1)
        assert not (t.singular or t.saturated or t.collision_hold)
        zdot = f_continuous(s, u1, (t.v_mps, t.w_radps))[:2]
        np.testing.assert_allclose(zdot, t.c, atol=1e-12)
        assert t.c[0] == pytest.approx(0.85 * (0.6 - s[0]))
        e = wrap_f(phi_des - s[1])
        assert t.c[1] == pytest.approx(0.15 * e)  # sign: C drives z to z_des
        np.testing.assert_allclose(linearizing_input(s, u1, t.c), [t.v_mps, t.w_radps], atol=1e-10)


def test_set_point_is_an_equilibrium_behind_the_leader():
    """At z = z_des with alpha = 0 and a straight leader: U2 = U1 (v2 = v1 > 0, w2 = 0), and the
    internal dynamics alpha' = w1 - w2 pull alpha back to 0 (phi_des = pi/4, follower frame)."""
    p = ControlParams()
    ctl = FormationController(p, 0.45, math.pi / 4)
    v, w = ctl.command(np.array([0.45, math.pi / 4, 0.0]), (0.4, 0.0))
    assert v == pytest.approx(0.4) and w == pytest.approx(0.0, abs=1e-12)
    for a in (-0.05, 0.05):
        _, w = ctl.command(np.array([0.45, math.pi / 4, a]), (0.4, 0.0))
        assert (0.0 - w) * a < 0, "alpha = 0 must be stable behind the leader"
    # The paper's 5pi/4 read in the follower frame (leader behind-right): alpha = 0 is unstable and
    # the stable point alpha = pi needs v2 = -v1 (driving backwards), which v >= 0 forbids.
    ctl2 = FormationController(dataclasses.replace(p, v_min_mps=-1.0), 0.45, 5 * math.pi / 4)
    for a in (-0.05, 0.05):
        _, w = ctl2.command(np.array([0.45, 5 * math.pi / 4, a]), (0.4, 0.0))
        assert (0.0 - w) * a > 0
    assert ctl2.terms(np.array([0.45, 5 * math.pi / 4, math.pi]), (0.4, 0.0)).v_unsat_mps == pytest.approx(-0.4)


def test_saturation_and_forward_only():
    p = ControlParams(v_min_mps=0.0, v_max_mps=0.5, w_max_radps=1.0, cos_phi_min=0.1, rho_min_m=0.15)
    rng = np.random.default_rng(2)
    for _ in range(2000):
        s = np.array([rng.uniform(0.01, 3.0), rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi)])
        ctl = FormationController(p, rng.uniform(0.3, 1.0), rng.uniform(-1.2, 1.2))
        v, w = ctl.command(s, (rng.uniform(0, 2), rng.uniform(-2, 2)))
        assert 0.0 <= v <= 0.5 and abs(w) <= 1.0 and math.isfinite(v) and math.isfinite(w)
    # far behind: wants to go fast, clipped at v_max; the phi channel stays exact with the applied v
    ctl = FormationController(p, 0.45, math.pi / 4)
    s = np.array([3.0, math.pi / 4, 0.0])
    t = ctl.terms(s, (0.4, 0.0))
    assert t.v_unsat_mps > 0.5 and t.v_mps == 0.5 and t.saturated
    assert f_continuous(s, (0.4, 0.0), (t.v_mps, t.w_radps))[1] == pytest.approx(t.c[1], abs=1e-12)


def test_singularity_guard_gets_out_of_cos_phi_zero():
    """Eq. 38 puts R3 and R4 at phi = -pi/2 (cos phi = 0) from their leaders. The guard keeps v finite
    and the phi channel turns the follower towards phi_des (phi' = C2 > 0 in the model)."""
    p = ControlParams()
    ctl = FormationController(p, 0.45, math.pi / 4)
    for phi in (-math.pi / 2, -math.pi / 2 + 1e-12, -math.pi / 2 - 0.05, math.pi / 2):
        s = np.array([0.35, phi, 0.0])
        for u1 in ((0.0, 0.0), (0.4, 0.0)):
            t = ctl.terms(s, u1)
            assert t.singular
            assert math.isfinite(t.v_unsat_mps) and abs(t.v_unsat_mps) <= (0.4 + p.k1) / p.cos_phi_min + 1e-9
            assert 0.0 <= t.v_mps <= p.v_max_mps
            phidot = f_continuous(s, u1, (t.v_mps, t.w_radps))[1]
            e = wrap_f(math.pi / 4 - phi)
            assert phidot * e > 0, "must rotate towards phi_des"
    # without the guard the same state gives an unbounded v2
    assert abs(linearizing_input(np.array([0.35, -math.pi / 2, 0.0]), (0.4, 0.0), (0.1, 0.1))[0]) > 1e12


def test_guard_keeps_desired_side_sign():
    p = ControlParams(v_min_mps=-10, v_max_mps=10, w_max_radps=100, cos_phi_min=0.2, rho_min_m=0.0)
    front = FormationController(p, 0.45, math.pi / 4)  # leader ahead: cos phi_des > 0
    back = FormationController(p, 0.45, 3 * math.pi / 4)  # leader behind
    s = np.array([0.45, math.pi / 2 + 0.1, 0.0])  # cos phi < 0, inside the band
    tf, tb = front.terms(s, (0.4, 0.0)), back.terms(s, (0.4, 0.0))
    assert tf.singular and tb.singular and not tf.yielding
    assert np.sign(tf.v_unsat_mps) == np.sign(0.4 * math.cos(s[1] - s[2]) - tf.c[0])  # divided by +0.2
    s2 = np.array([0.45, math.pi / 2 + 0.3, 0.0])  # cos phi = -0.30: past the band on front's wrong side
    assert front.terms(s2, (0.4, 0.0)).yielding and not back.terms(s2, (0.4, 0.0)).singular


def test_a_follower_whose_leader_is_behind_yields():
    """Past the singular band on the wrong side the law would divide by the band's far edge and
    send a follower with rho > rho_des away at v_max (it looped, docs/follower.md). It yields: in
    its leader's path it keeps its leader's speed and turns out of the path; beside the path it
    takes its leader's heading at yield_speed_ratio of its speed."""
    p = ControlParams()
    ctl = FormationController(p, 0.45, math.pi / 4)
    s = np.array([0.5, math.pi - 0.05, 0.0])  # leader 0.5 m behind, 2.5 cm left of the path
    t = ctl.terms(s, (0.4, 0.1))
    assert t.yielding and t.v_mps == pytest.approx(0.4) and not t.collision_hold
    assert t.w_radps == pytest.approx(0.1 + K_YIELD * (0.0 - YIELD_ANGLE))  # out to the right
    s_left = np.array([0.5, -math.pi + 0.05, 0.0])  # the follower left of its leader's path
    assert ctl.terms(s_left, (0.4, 0.1)).w_radps == pytest.approx(0.1 + K_YIELD * YIELD_ANGLE)
    beside = np.array([0.6, math.pi - 0.8, 0.2])  # lateral -0.6 sin(pi - 1.0) = -0.50 m: beside
    t = ctl.terms(beside, (0.4, -0.1))
    assert t.yielding and t.v_mps == pytest.approx(p.yield_speed_ratio * 0.4)
    assert t.w_radps == pytest.approx(-0.1 + K_YIELD * 0.2)  # to its leader's heading
    assert ctl.terms(beside, (0.0, 0.0)).v_mps == 0.0  # a standing leader: wait
    assert not ctl.terms(np.array([0.5, 0.3, 0.0]), (0.4, 0.0)).yielding  # leader ahead: the law


def test_collision_guard_stops_forward_motion():
    p = ControlParams(rho_min_m=0.15)
    ctl = FormationController(p, 0.45, math.pi / 4)
    t = ctl.terms(np.array([0.1, 0.2, 0.0]), (1.0, 0.0))  # leader close and ahead, wants v > 0
    assert t.v_unsat_mps > 0 and t.v_mps == 0.0 and t.collision_hold
    t2 = ctl.terms(np.array([0.1, math.pi - 0.2, 0.0]), (0.0, 0.0))  # leader behind: no hold
    assert not t2.collision_hold


def test_rejects_bad_inputs():
    with pytest.raises(ValueError, match="singular band"):
        FormationController(ControlParams(), 0.45, math.pi / 2)
    ctl = FormationController(ControlParams(), 0.45, math.pi / 4)
    with pytest.raises(ValueError, match=r"s must have shape \(3,\)"):
        ctl.command(np.zeros(2), (0.0, 0.0))
    with pytest.raises(ValueError, match=r"u1 must have shape \(2,\)"):
        ctl.command(np.ones(3), (0.0,))
    with pytest.raises(ValueError, match="rho_des_m"):
        FormationController(dataclasses.replace(ControlParams()), 0.0, 0.5)
