"""WorldCore's float hot path against the plain numpy formulation of the same model.

The reference below is the world step written with the array functions of world/kinematics.py and
world/sensing.py (what WorldCore did before its hot path went to plain floats). Both must draw the
same random numbers in the same order and agree to rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.angles import wrap
from protocol.scenario import SensorSpec, load
from world.core import BearingReading, Observations, RelativeReading, WorldCore
from world.kinematics import step_exact_many, step_exact_rows
from world.sensing import bearing_range, bearings_to_landmarks, relative_observation, relative_xyt


def in_view(bearing_rad, range_m, fov_rad, max_range_m) -> bool:
    """The sensor's validity rule, spelled out: a full field of view centred on the heading, a range."""
    return not ((fov_rad is not None and abs(bearing_rad) > fov_rad / 2.0)
                or (max_range_m is not None and range_m > max_range_m))


class _Reference:
    def __init__(self, sc):
        self.sc = sc
        self.ids = tuple(sorted(r.id for r in sc.robots))
        self.index = {rid: i for i, rid in enumerate(self.ids)}
        self.poses = np.array([[sc.robot(i).initial.x_m, sc.robot(i).initial.y_m, wrap(sc.robot(i).initial.theta_rad)]
                               for i in self.ids]).reshape(-1, 3)
        lms = sorted(sc.landmarks, key=lambda l: l.id)
        self.lm_ids = tuple(lm.id for lm in lms)
        self.lm_xy = np.array([[lm.x_m, lm.y_m] for lm in lms]).reshape(-1, 2)
        self.std = np.asarray(sc.world.process_std)
        self.rs, self.rp = sc.rng("world.sensor"), sc.rng("world.process")

    def observe(self):
        sens = self.sc.sensors
        bearings, relative = {}, {}
        for rid in self.ids:
            spec, pose = self.sc.robot(rid), self.poses[self.index[rid]]
            if spec.role == "leader":
                if not self.lm_ids:
                    bearings[rid] = ()
                    continue
                tb = bearings_to_landmarks(pose, self.lm_xy)
                noise = self.rs.normal(0.0, sens.bearing_std_rad, size=len(self.lm_ids))
                rng_ = np.hypot(self.lm_xy[:, 0] - pose[0], self.lm_xy[:, 1] - pose[1])
                bearings[rid] = [(lm, float(wrap(tb[j] + noise[j])),
                                  in_view(float(tb[j]), float(rng_[j]), sens.fov_rad, sens.range_m))
                                 for j, lm in enumerate(self.lm_ids)]
            else:
                rho, phi, alpha = relative_observation(pose, self.poses[self.index[spec.leader_id]])
                n1, n2 = self.rs.normal(0.0, 1.0, size=2)
                relative[rid] = (spec.leader_id, float(wrap(phi + sens.phi_std_rad * n1)),
                                 float(wrap(alpha + sens.alpha_std_rad * n2)), in_view(phi, rho, sens.fov_rad, sens.range_m))
        return bearings, relative

    def advance(self, commands):
        v, w = np.zeros(len(self.ids)), np.zeros(len(self.ids))
        for rid, (vi, wi) in commands.items():
            v[self.index[rid]], w[self.index[rid]] = vi, wi
        nxt = step_exact_many(self.poses, v, w, self.sc.clock.dt_s)
        nxt += self.rp.normal(0.0, 1.0, size=self.poses.shape) * self.std
        nxt[:, 2] = wrap(nxt[:, 2])
        self.poses = nxt


def _adiff(a, b):
    d = abs(a - b)
    return min(d, 2 * math.pi - d)


def _limited(sc):
    s = sc.sensors
    return sc.replace(sensors=SensorSpec(bearing_std_rad=s.bearing_std_rad, phi_std_rad=s.phi_std_rad,
                                         alpha_std_rad=s.alpha_std_rad, fov_rad=math.radians(100), range_m=6.0))


@pytest.mark.parametrize("name, steps, limited", [("paper_2lm", 1500, False), ("paper_2lm", 1500, True),
                                                  ("echelon_16", 200, False), ("echelon_16", 200, True)])
def test_float_hot_path_matches_numpy_reference(name, steps, limited):
    sc = load(name)
    if limited:
        sc = _limited(sc)
    ref, core = _Reference(sc), WorldCore(sc)
    rng = np.random.default_rng(7)
    flags = set()
    for k in range(steps):
        rb, rr = ref.observe()
        o = core.observe()
        assert isinstance(o, Observations) and o.step == k and o.time_s == k * sc.clock.dt_s
        assert sorted(o.bearings) == sorted(rb) and sorted(o.relative) == sorted(rr)
        for rid, readings in o.bearings.items():
            assert isinstance(readings, tuple) and len(readings) == len(rb[rid])
            for got, (lm, b, valid) in zip(readings, rb[rid]):
                assert isinstance(got, BearingReading) and type(got.bearing_rad) is float
                assert got.landmark_id == lm and got.valid == valid and _adiff(got.bearing_rad, b) < 1e-12
                flags.add(valid)
        for rid, got in o.relative.items():
            lid, phi, alpha, valid = rr[rid]
            assert isinstance(got, RelativeReading) and type(got.phi_rad) is float
            assert got.leader_id == lid and got.valid == valid
            flags.add(valid)
            assert _adiff(got.phi_rad, phi) < 1e-12 and _adiff(got.alpha_rad, alpha) < 1e-12
        cmds = {r: (0.4 + 0.1 * rng.standard_normal(), 0.6 * rng.standard_normal()) for r in core.ids[::2]}
        if k % 50 == 0:
            cmds = {r: (0.3, 0.0) for r in core.ids}  # the straight-line limit
        ref.advance(cmds)
        core.advance(cmds)
        assert isinstance(core.poses, np.ndarray) and core.poses.shape == (len(core.ids), 3)
        assert core.poses.dtype == np.float64
        np.testing.assert_allclose(core.poses, ref.poses, rtol=0, atol=1e-12)
    assert core._rng_sensor.bit_generator.state == ref.rs.bit_generator.state
    assert core._rng_process.bit_generator.state == ref.rp.bit_generator.state
    if limited:
        assert flags == {True, False}  # the field of view and range limit did cut readings


def test_poses_is_a_new_array_each_step_and_pose_copies():
    w = WorldCore(load("paper_2lm"))
    before = w.poses
    snap = before.copy()
    w.advance({1: (0.4, 0.0)})
    assert w.poses is not before and np.array_equal(before, snap)
    p = w.pose(1)
    p[0] = 99.0
    assert w.poses[0, 0] != 99.0


def test_scalar_helpers_match_array_functions():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = float(rng.uniform(-20, 20))
        pose, lm = rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 2)
        b, r = bearing_range(*pose.tolist(), *lm.tolist())
        assert _adiff(b, float(bearings_to_landmarks(pose, lm[None, :])[0])) < 1e-14
        assert math.isclose(r, float(np.hypot(*(lm - pose[:2]))), rel_tol=1e-15)
        leader = rng.uniform(-5, 5, 3)
        assert relative_xyt(*pose.tolist(), *leader.tolist()) == relative_observation(pose, leader)
    rows = rng.uniform(-3, 3, (5, 3))
    v, w = rng.uniform(0, 1, 5), np.array([0.5, 0.0, -1.0, 1e-12, 2.0])
    noise = rng.standard_normal((5, 3))
    std = (0.1, 0.2, 0.3)
    want = step_exact_many(rows, v, w, 0.1) + noise * np.array(std)
    want[:, 2] = wrap(want[:, 2])
    got = np.array(step_exact_rows(rows.tolist(), v.tolist(), w.tolist(), noise.tolist(), std, 0.1)).reshape(-1, 3)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
