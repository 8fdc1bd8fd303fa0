"""The plain-float hot path (scalar process model, RelativeUKF internals, tuple fast paths) against
the numpy forms it replaces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.control.feedback_linearization import FormationController
from agents.estimation import relative_model as rm
from agents.estimation.ukf import RelativeUKF
from protocol.angles import wrap
from protocol.scenario import ControlParams, UKFParams


def _states(n, seed):
    rng = np.random.default_rng(seed)
    S = np.column_stack([rng.uniform(0.0, 2.0, n), rng.uniform(-7.0, 7.0, n), rng.uniform(-7.0, 7.0, n)])
    S[:5, 0] = [0.0, 0.01, rm.RHO_FLOOR_M, 0.049, 0.051]  # at and around the floor
    return S


_INPUTS = [((0.4, 0.3), (0.35, -0.2)), ((0.4, 0.0), (0.0, 0.0)), ((0.0, 2.0), (0.6, 1e-12)),
           ((-0.2, -1.0), (0.5, 3.0))]


def _close(a, b, atol):
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., 1:] = wrap(d[..., 1:])
    return np.abs(d).max() <= atol


@pytest.mark.parametrize("u1,u2", _INPUTS)
@pytest.mark.parametrize("dt", [0.01, 0.2])
def test_scalar_steps_match_numpy_steps(u1, u2, dt):
    S = _states(200, seed=1)
    pts = [tuple(s) for s in S.tolist()]
    for vec, many, one in ((rm.step_exact, rm.step_exact_points, rm.step_exact_scalar),
                           (rm.step_euler, rm.step_euler_points, rm.step_euler_scalar)):
        ref = vec(S, u1, u2, dt)
        got = np.array(many(pts, u1, u2, dt))
        assert got.shape == ref.shape
        assert _close(got, ref, 1e-14)
        assert (got[:, 0] >= rm.RHO_FLOOR_M).all()
        assert ((got[:, 1:] >= -math.pi) & (got[:, 1:] < math.pi)).all()
        for i in (0, 3, 17):
            r = one(*pts[i], u1, u2, dt)
            assert type(r) is tuple and all(type(v) is float for v in r)
            assert r == tuple(got[i])


def test_scalar_steps_accept_arrays_and_name_bad_inputs():
    s = (0.5, 0.3, -0.1)
    a = rm.step_exact_scalar(*s, np.array([0.4, 0.1]), [0.3, 0], 0.01)
    assert a == rm.step_exact_scalar(*s, (0.4, 0.1), (0.3, 0.0), 0.01)
    with pytest.raises(ValueError, match=r"u1 must have shape \(2,\)"):
        rm.step_exact_scalar(*s, (0.4,), (0.3, 0.0), 0.01)
    with pytest.raises(ValueError, match=r"u2 must have shape \(2,\)"):
        rm.step_euler_scalar(*s, (0.4, 0.0), (0.3, 0.0, 1.0), 0.01)


@pytest.mark.parametrize("model", ["exact", "euler"])
def test_ukf_public_arrays_follow_the_float_state(model):
    f = RelativeUKF(UKFParams(), np.array([0.45, 0.7, 0.1]), np.diag([0.05, 0.02, 0.02]), model=model)
    with pytest.raises(AttributeError):
        f.innovation
    for k in range(30):
        f.predict((0.4, 0.1), (0.38, 0.05 * k), 0.01)
        sig = f.sigmas_f
        assert sig.shape == (7, 3)
        np.testing.assert_allclose(sig, f.sigma_points(f.x, f.P), rtol=0, atol=1e-15)
        f.update(np.array([0.7 + 0.01 * math.sin(k), 0.1]))
        x, P = f.x, f.P
        assert x.shape == (3,) and P.shape == (3, 3) and f.innovation.shape == (2,) and f.S.shape == (2, 2)
        assert tuple(x.tolist()) == f.x_tuple and tuple(P.ravel().tolist()) == f.P_tuple
        np.testing.assert_array_equal(P, P.T)
        np.testing.assert_array_equal(f.S, f.S.T)
        assert np.linalg.eigvalsh(P).min() > 0
        for arr in (x, P, f.sigmas_f, f.innovation, f.S):
            assert arr.dtype == np.float64 and not arr.flags.writeable
    assert f.repairs == 0


def test_ukf_update_takes_tuples_lists_and_arrays_alike():
    mk = lambda: RelativeUKF(UKFParams(), np.array([0.45, 0.7, 0.1]), np.diag([0.05, 0.02, 0.02]))
    outs = []
    for z in ((0.71, 0.09), [0.71, 0.09], np.array([0.71, 0.09]), (np.float64(0.71), np.float64(0.09))):
        f = mk()
        f.predict((0.4, 0.1), (0.38, 0.0), 0.01)
        f.update(z)
        outs.append((f.x_tuple, f.P_tuple))
    assert all(o == outs[0] for o in outs)
    f = mk()
    with pytest.raises(ValueError, match="z must be finite"):
        f.update((float("nan"), 0.0))
    with pytest.raises(ValueError, match=r"z must have shape \(2,\), got \(3,\)"):
        f.update((0.1, 0.2, 0.3))


def test_ukf_predict_rejects_bad_dt():
    f = RelativeUKF(UKFParams(), np.array([0.45, 0.7, 0.1]), np.eye(3) * 0.01)
    for dt in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="dt_s must be finite"):
            f.predict((0.4, 0.0), (0.4, 0.0), dt)


def test_controller_tuple_and_array_states_give_the_same_command():
    c = FormationController(ControlParams(), 0.45, math.pi / 4)
    rng = np.random.default_rng(2)
    for _ in range(200):
        s = (float(rng.uniform(0.0, 1.0)), float(rng.uniform(-4, 4)), float(rng.uniform(-4, 4)))
        u1 = (float(rng.uniform(-0.2, 0.8)), float(rng.uniform(-1, 1)))
        assert c.command(s, u1) == c.command(np.array(s), np.array(u1))
    with pytest.raises(ValueError, match=r"s must have shape \(3,\)"):
        c.command((0.4, 0.1), (0.4, 0.0))
    with pytest.raises(ValueError, match=r"u1 must have shape \(2,\)"):
        c.command((0.4, 0.1, 0.0), (0.4,))
