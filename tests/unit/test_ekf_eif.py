"""EKF and EIF: the same filter in two forms (equal to 1e-9), masks, shapes, and it tracks."""

from __future__ import annotations

import numpy as np
import pytest

from agents.estimation import leader_model as lmod
from agents.estimation.ekf import BearingEIF, BearingEKF
from protocol.angles import wrap
from protocol.scenario import load

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])


def _pair(params=None, lm=LM2):
    params = params or load("table_2lm").pf
    return BearingEKF.from_pf_params(params, lm), BearingEIF.from_pf_params(params, lm)


@pytest.mark.parametrize("scenario", ["table_2lm", "accuracy_2lm"])
def test_eif_equals_ekf(scenario):
    sc = load(scenario)
    ekf, eif = _pair(sc.pf)
    g = np.random.default_rng(0)
    x = np.array([0.05, -0.03, 0.02])
    dt = sc.clock.dt_s
    worst_x = worst_p = 0.0
    for k in range(sc.n_steps):
        t = k * dt
        v, w = sc.leader_input(t)
        if k > 0:
            x = lmod.step(x, v, w, dt) + 0.005 * g.standard_normal(3)
            ekf.predict(v, w, dt)
            eif.predict(v, w, dt)
        z = wrap(lmod.bearings(x, LM2) + 0.05 * g.standard_normal(2))
        valid = np.array([True, k % 7 != 3])  # sometimes a landmark is not seen
        ekf.update(z, valid)
        eif.update(z, valid)
        (xa, Pa), (xb, Pb) = ekf.estimate(), eif.estimate()
        worst_x = max(worst_x, float(np.max(np.abs(wrap(xa - xb)))))
        worst_p = max(worst_p, float(np.max(np.abs(Pa - Pb))))
    assert worst_x < 1e-9 and worst_p < 1e-9
    assert np.hypot(*(ekf.x[:2] - x[:2])) < 0.5  # and it actually tracked


def test_invalid_and_empty_updates():
    ekf, eif = _pair()
    x0, P0 = ekf.estimate()
    ekf.update(np.array([np.nan, np.nan]), np.array([False, False]))
    eif.update(np.array([np.nan, np.nan]), np.array([False, False]))
    assert np.array_equal(ekf.estimate()[0], x0) and np.array_equal(ekf.estimate()[1], P0)
    assert np.allclose(eif.estimate()[1], P0)
    e0 = BearingEKF.from_pf_params(load("table_2lm").pf, np.zeros((0, 2)))
    e0.predict(0.4, 0.0, 0.2)
    e0.update(np.zeros(0))
    assert e0.x[0] == pytest.approx(0.08)


def test_update_reduces_covariance_along_bearing_gradient():
    ekf, _ = _pair()
    P0 = ekf.P.copy()
    ekf.update(lmod.bearings(ekf.x, LM2))
    assert np.trace(ekf.P) < np.trace(P0)
    assert np.allclose(ekf.x, load("table_2lm").pf.init_mean)  # zero innovation: no move


def test_shape_errors():
    ekf, eif = _pair()
    for f in (ekf, eif):
        with pytest.raises(ValueError, match=r"z_rad must have shape \(2,\), got \(1,\)"):
            f.update(np.zeros(1))
        with pytest.raises(ValueError, match=r"valid must have shape \(2,\), got \(3,\)"):
            f.update(np.zeros(2), np.ones(3, dtype=bool))
        with pytest.raises(ValueError, match="dt_s"):
            f.predict(0.4, 0.0, -0.1)
    with pytest.raises(ValueError, match=r"P0 must have shape \(3, 3\), got \(3,\)"):
        BearingEKF(LM2, np.zeros(3), np.ones(3), np.ones(3) * 0.1, 0.05)
