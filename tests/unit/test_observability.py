"""Observability (Lemmas 1-2): Lie-derivative rank, collinear loss, windowed index, CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from agents.estimation import leader_model as lmod
from agents.observability import (
    lie_observability_matrix,
    observability_rank,
    windowed_observability_matrix,
    windowed_observability_sv,
)
from protocol.angles import wrap_f

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])
POSE = np.array([0.3, -0.2, 0.4])


def rank(pose, lm, **kw):
    return observability_rank(lie_observability_matrix(pose, lm, **kw))[0]


def test_lie_derivatives_are_exact():
    # Closed forms: L_fv h = sin h / r, L_fv L_fv h = sin 2h / r^2, L_fw L_fv h = -cos h / r. Each is
    # checked as a directional derivative of the previous one, and the matrix rows as their gradients.
    g = np.random.default_rng(0)
    lm = LM2[:1]

    def hr(x):
        d = lm[0] - x[:2]
        return math.atan2(d[1], d[0]) - x[2], math.hypot(*d)

    h = lambda x: hr(x)[0]  # noqa: E731
    Lv = lambda x: math.sin(hr(x)[0]) / hr(x)[1]  # noqa: E731
    Lvv = lambda x: math.sin(2 * hr(x)[0]) / hr(x)[1] ** 2  # noqa: E731
    Lvw = lambda x: -math.cos(hr(x)[0]) / hr(x)[1]  # noqa: E731
    for _ in range(20):
        s = g.uniform([-3, -3, -3], [3, 3, 3])
        fv = np.array([math.cos(s[2]), math.sin(s[2]), 0.0])
        fw = np.array([0.0, 0.0, 1.0])
        assert np.dot(_grad(h, s, 1e-6), fv) == pytest.approx(Lv(s), abs=1e-8)
        assert np.dot(_grad(h, s, 1e-6), fw) == pytest.approx(-1.0, abs=1e-8)
        assert np.dot(_grad(Lv, s, 1e-6), fv) == pytest.approx(Lvv(s), abs=1e-8)
        assert np.dot(_grad(Lv, s, 1e-6), fw) == pytest.approx(Lvw(s), abs=1e-8)
        v, w = 0.7, -0.3
        M = lie_observability_matrix(s, lm, v=v, w=w, order=2)
        assert M.shape == (5, 3)
        for row, fn, scale in ((0, h, 1.0), (1, Lv, v), (3, Lvv, v * v), (4, Lvw, v * w)):
            assert np.allclose(M[row], scale * _grad(fn, s, 1e-6), atol=1e-7)
        assert np.allclose(M[2], 0.0)


def _grad(fn, x, e):
    out = np.zeros(3)
    for j in range(3):
        d = np.zeros(3)
        d[j] = e
        out[j] = wrap_f(fn(x + d) - fn(x - d)) / (2 * e)
    return out


def test_no_landmark_rank_0():
    assert rank(POSE, np.zeros((0, 2))) == 0


def test_one_landmark_standing_rank_1():
    assert rank(POSE, LM2[:1], v=0.0, w=0.5) == 1  # Lemma 1 needs v > 0


@pytest.mark.parametrize("v,w", [(0.4, 0.0), (0.4, 0.6), (1.0, -2.0)])
def test_lemma1_one_landmark_rank_2(v, w):
    M = lie_observability_matrix(POSE, LM2[:1], v=v, w=w)
    r, smin = observability_rank(M)
    assert r == 2 and smin < 1e-12
    # the unobservable direction: a rotation about the landmark
    d = np.array([-(POSE[1] - LM2[0, 1]), POSE[0] - LM2[0, 0], 1.0])
    assert np.allclose(M @ d, 0.0, atol=1e-12)


@pytest.mark.parametrize("w", [0.0, 0.3, -0.6283])
def test_lemma2_two_landmarks_rank_3_while_moving(w):
    assert rank(POSE, LM2, v=0.4, w=w) == 3
    assert rank(POSE, LM2, v=0.4, w=w, order=1) == 3
    assert rank(np.array([2.0, 7.0, -1.0]), LM2, v=0.4, w=w) == 3


def test_two_landmarks_standing_still_rank_2():
    assert rank(POSE, LM2, v=0.0, w=0.0) == 2
    assert rank(POSE, LM2, order=0) == 2


def test_collinear_robot_and_landmarks_moving_along_the_line_loses_rank():
    # Robot on the line through both landmarks, heading along it (gamma_1 = gamma_2 = 0), straight.
    d = (LM2[1] - LM2[0]) / np.linalg.norm(LM2[1] - LM2[0])
    p = LM2[0] - 3.0 * d
    pose = np.array([p[0], p[1], math.atan2(d[1], d[0])])
    g = lmod.bearings(pose, LM2)
    assert abs(g[0] - g[1]) < 1e-12
    assert rank(pose, LM2, v=0.4, w=0.0) == 2
    # Off the line (a 0.5 m offset) the rank comes back, and with it a clear smallest singular value.
    off = pose + np.array([-d[1] * 0.5, d[0] * 0.5, 0.0])
    r, smin = observability_rank(lie_observability_matrix(off, LM2, v=0.4, w=0.0))
    assert r == 3 and smin > 1e-4
    # On the line but driving across it (heading 1 rad off the line): rank 3 at that instant.
    across = pose + np.array([0.0, 0.0, 1.0])
    assert rank(across, LM2, v=0.4, w=0.0) == 3
    # Turning (w != 0) excites L_fw L_fv h, which restores rank even on the line.
    assert rank(pose, LM2, v=0.4, w=0.3) == 3


def test_windowed_index():
    dt = 0.01
    u = np.tile([0.4, 0.0], (50, 1))
    x = np.zeros((50, 3))
    for k in range(1, 50):
        x[k] = lmod.step(x[k - 1], 0.4, 0.0, dt)
    moving = windowed_observability_sv(x, u, dt, LM2)
    standing = windowed_observability_sv(np.zeros((50, 3)), np.zeros((50, 2)), dt, LM2)
    one = windowed_observability_sv(x, u, dt, LM2[:1])
    assert moving > 1e-4 and standing < 1e-12 and one < 1e-9
    assert windowed_observability_sv(x, u, dt, np.zeros((0, 2))) == 0.0
    # longer window, more information
    u2 = np.tile([0.4, 0.0], (100, 1))
    x2 = np.zeros((100, 3))
    for k in range(1, 100):
        x2[k] = lmod.step(x2[k - 1], 0.4, 0.0, dt)
    assert windowed_observability_sv(x2, u2, dt, LM2) > moving
    # O matches the explicit product of Jacobians
    O = windowed_observability_matrix(x[:5], u[:5], dt, LM2)
    Phi = np.eye(3)
    for j in range(5):
        assert np.allclose(O[2 * j: 2 * j + 2], lmod.bearing_jacobian(x[j], LM2) @ Phi)
        Phi = lmod.motion_jacobian(x[j], *u[j], dt) @ Phi
    with pytest.raises(ValueError, match=r"inputs must have shape \(5, 2\), got \(4, 2\)"):
        windowed_observability_matrix(x[:5], u[:4], dt, LM2)


@pytest.mark.parametrize("k,expected", [(0, 0), (1, 2), (2, 3), (3, 3)])
def test_cli_json(k, expected):
    out = subprocess.run([sys.executable, "-m", "agents.observability", "--landmarks", str(k), "--json"],
                         capture_output=True, text=True, check=True).stdout
    d = json.loads(out)
    assert set(d) == {"landmarks", "rank", "min_singular_value"}
    assert d["landmarks"] == k and d["rank"] == expected
    assert (d["min_singular_value"] > 1e-4) == (expected == 3)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"pose must have shape \(3,\), got \(2,\)"):
        lie_observability_matrix(np.zeros(2), LM2)
    with pytest.raises(ValueError, match=r"landmarks_xy must have shape \(N, 2\), got \(2, 3\)"):
        lie_observability_matrix(POSE, np.zeros((2, 3)))
