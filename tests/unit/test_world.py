"""World core: exact unicycle integration, bearings (Eq. 2), seeded noise, field of view."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.scenario import SensorSpec, load
from world.core import WorldCore
from protocol.angles import wrap
from world.kinematics import step_exact, step_exact_many
from world.sensing import bearings_to_landmarks, relative_observation


def test_exact_arc_matches_fine_euler():
    rng = np.random.default_rng(0)
    for _ in range(50):
        pose = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        v, w, dt = rng.uniform(0, 2), rng.uniform(-3, 3), 0.2
        p = pose.copy()
        n = 20000
        for _ in range(n):
            p = p + dt / n * np.array([v * math.cos(p[2]), v * math.sin(p[2]), w])
        got = step_exact(pose, v, w, dt)
        assert np.allclose(got[:2], p[:2], atol=1e-4)
        assert abs(wrap(got[2] - p[2])) < 1e-9


def test_straight_line_limit_and_shape_error():
    out = step_exact(np.array([1.0, 2.0, 0.5]), 1.0, 0.0, 0.1)
    assert np.allclose(out, [1 + 0.1 * math.cos(0.5), 2 + 0.1 * math.sin(0.5), 0.5])
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        step_exact_many(np.zeros((2, 2)), np.zeros(2), np.zeros(2), 0.1)


def test_bearing_and_relative_geometry():
    b = bearings_to_landmarks(np.array([0.0, 0.0, math.pi / 2]), np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert np.allclose(b, [-math.pi / 2, 0.0])
    rho, phi, alpha = relative_observation(np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.3]))
    assert math.isclose(rho, math.sqrt(2)) and math.isclose(phi, math.pi / 4) and math.isclose(alpha, 0.3)


def test_world_is_seeded_and_bit_identical():
    sc = load("paper_2lm")

    def run(s):
        w = WorldCore(s)
        out = []
        for k in range(200):
            o = w.observe()
            out.append([o.bearings[1][0].bearing_rad, o.relative[2].phi_rad])
            w.advance({r: (0.4, 0.1 * r) for r in w.ids})
        return np.array(out), w.poses

    a, pa = run(sc)
    b, pb = run(sc)
    c, _ = run(sc.replace(seed=sc.seed + 1))
    assert np.array_equal(a, b) and np.array_equal(pa, pb)
    assert not np.array_equal(a, c)


def test_noise_statistics_match_the_scenario():
    sc = load("paper_2lm")
    w = WorldCore(sc)
    errs = []
    for _ in range(3000):
        o = w.observe()
        true_b = bearings_to_landmarks(w.pose(1), np.array([[5.0, 5.0], [10.0, -5.0]]))
        errs.append(wrap(np.array([r.bearing_rad for r in o.bearings[1]]) - true_b))
    assert abs(np.std(errs) - sc.sensors.bearing_std_rad) < 0.003


def test_invisible_landmark_is_flagged_not_dropped():
    sc = load("paper_2lm")
    sc = sc.replace(sensors=SensorSpec(fov_rad=math.radians(60)))
    o = WorldCore(sc).observe()
    # From (0, 0) heading 0, landmark (5, 5) is at 45 deg (outside +-30), (10, -5) at -26.6 deg.
    assert [r.valid for r in o.bearings[1]] == [False, True]


def test_bad_commands_are_named():
    w = WorldCore(load("paper_2lm"))
    with pytest.raises(KeyError, match="unknown robot id 9"):
        w.advance({9: (0.1, 0.0)})
    with pytest.raises(ValueError, match="non-finite command for robot 2"):
        w.advance({2: (float("nan"), 0.0)})
