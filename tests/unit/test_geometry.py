"""The agents' relative model (belief) against the world's true unicycle geometry.

Finite differences of the true (rho, phi, alpha) of two unicycles integrated by world.kinematics and
observed by world.sensing, against agents.estimation.relative_model.f_continuous, over random poses
and inputs. The printed Eq. 28 (delta = phi + alpha) must FAIL the same check: that is the sign error.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.estimation import relative_model as rm
from protocol.angles import wrap
from world.kinematics import step_exact
from world.sensing import relative_observation

N_CASES = 300


def _cases(seed: int = 7):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < N_CASES:
        pf = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)])
        pl = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)])
        if np.hypot(*(pl[:2] - pf[:2])) < 0.2:
            continue
        u1 = (rng.uniform(0.0, 2.0), rng.uniform(-3.0, 3.0))
        u2 = (rng.uniform(0.0, 2.0), rng.uniform(-3.0, 3.0))
        out.append((pf, pl, u1, u2))
    return out


def _true_rate(pf, pl, u1, u2, h=1e-6):
    """Central difference of the true relative state over +-h of exact unicycle motion."""
    plus = np.array(relative_observation(step_exact(pf, *u2, h), step_exact(pl, *u1, h)))
    minus = np.array(relative_observation(step_exact(pf, *u2, -h), step_exact(pl, *u1, -h)))
    d = plus - minus
    d[1:] = wrap(d[1:])
    return d / (2 * h)


def _printed_eq28(s, u1, u2):
    """Eq. 28 exactly as printed: delta = phi + alpha."""
    rho, phi, alpha = s
    (v1, w1), (v2, w2) = u1, u2
    d = phi + alpha
    return np.array([v1 * np.cos(d) - v2 * np.cos(phi), (-v1 * np.sin(d) + v2 * np.sin(phi)) / rho - w2, w1 - w2])


def test_model_matches_true_geometry():
    worst = 0.0
    for pf, pl, u1, u2 in _cases():
        s = np.array(relative_observation(pf, pl))
        err = np.abs(rm.f_continuous(s, u1, u2) - _true_rate(pf, pl, u1, u2))
        worst = max(worst, float(err.max()))
    assert worst < 1e-6, f"model vs geometry: worst rate error {worst:.3e}"


def test_printed_eq28_fails_the_same_check():
    """The sign error: with delta = phi + alpha the model is wrong by O(v) whenever alpha != 0."""
    errs = []
    for pf, pl, u1, u2 in _cases():
        s = np.array(relative_observation(pf, pl))
        errs.append(float(np.abs(_printed_eq28(s, u1, u2) - _true_rate(pf, pl, u1, u2)).max()))
    errs = np.array(errs)
    assert np.median(errs) > 0.1, f"printed Eq. 28 unexpectedly consistent: median error {np.median(errs):.3e}"
    assert (errs > 1e-3).mean() > 0.9
    # ...and it agrees exactly when alpha = 0 (delta is the same): the error is the sign of alpha.
    pf, pl, u1, u2 = _cases()[0]
    pl = pl.copy()
    pl[2] = pf[2]
    s = np.array(relative_observation(pf, pl))
    assert np.abs(_printed_eq28(s, u1, u2) - _true_rate(pf, pl, u1, u2)).max() < 1e-6


def test_exact_step_matches_world_integration():
    worst = 0.0
    for dt in (0.01, 0.2, 1.0):
        for pf, pl, u1, u2 in _cases(11)[:100]:
            s = np.array(relative_observation(pf, pl))
            truth = np.array(relative_observation(step_exact(pf, *u2, dt), step_exact(pl, *u1, dt)))
            d = rm.step_exact(s, u1, u2, dt) - truth
            d[1:] = wrap(d[1:])
            worst = max(worst, float(np.abs(d).max()))
    assert worst < 1e-10, worst


def test_euler_step_is_first_order():
    """Eq. 32 (Euler): one-step error shrinks ~dt^2."""
    pf, pl, u1, u2 = _cases(3)[0]
    s = np.array(relative_observation(pf, pl))
    errs = []
    for dt in (0.02, 0.01):
        truth = rm.step_exact(s, u1, u2, dt)
        d = rm.step_euler(s, u1, u2, dt) - truth
        d[1:] = wrap(d[1:])
        errs.append(np.abs(d).max())
    assert 3.0 < errs[0] / errs[1] < 5.0


def test_vectorised_over_states_and_L_M():
    rng = np.random.default_rng(0)
    S = np.column_stack([rng.uniform(0.2, 2, 7), rng.uniform(-np.pi, np.pi, 7), rng.uniform(-np.pi, np.pi, 7)])
    u1, u2 = (0.4, 0.3), (0.5, -0.2)
    F = rm.f_continuous(S, u1, u2)
    for i in range(7):
        np.testing.assert_allclose(F[i], rm.f_continuous(S[i], u1, u2), rtol=0, atol=1e-15)
        # Eq. 33: [rho', phi'] = L U1 + M U2
        zdot = rm.L_matrix(S[i]) @ np.array(u1) + rm.M_matrix(S[i]) @ np.array(u2)
        np.testing.assert_allclose(zdot, F[i, :2], atol=1e-14)
        assert np.isclose(np.linalg.det(rm.M_matrix(S[i])), np.cos(S[i, 1]))
    np.testing.assert_allclose(rm.step_exact(S, u1, u2, 0.1)[3], rm.step_exact(S[3], u1, u2, 0.1), atol=1e-15)


def test_shape_errors_name_expected_and_got():
    with pytest.raises(ValueError, match=r"\(3,\).*got \(4,\)"):
        rm.f_continuous(np.zeros(4), (0, 0), (0, 0))
    with pytest.raises(ValueError, match=r"u2 must have shape \(2,\).*got \(3,\)"):
        rm.step_exact(np.ones(3), (0, 0), (0, 0, 0), 0.1)
