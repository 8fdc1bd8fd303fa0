"""LeaderCore: step semantics, commands (profile and waypoints), outputs, seeding, errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agents.leader.core import LeaderCore, LeaderOutput, waypoint_command
from protocol.scenario import LeaderSpec, load
from world.core import WorldCore


def _bearings(world: WorldCore, rid: int):
    return [(r.landmark_id, r.bearing_rad, r.valid) for r in world.observe().bearings[rid]]


def _closed_loop(sc, steps, **kw):
    lid = sc.leader_robot.id
    world = WorldCore(sc)
    core = LeaderCore(sc, lid, sc.rng("agent", lid), **kw)
    outs, truth = [], []
    for k in range(steps):
        b = _bearings(world, lid)
        truth.append(world.pose(lid))
        out = core.step(k, b)
        outs.append(out)
        world.advance({lid: out.command})
    return core, outs, np.array(truth)


def test_profile_mode_outputs_and_commands():
    sc = load("paper_2lm")
    core, outs, truth = _closed_loop(sc, 300)
    for k, o in enumerate(outs):
        assert isinstance(o, LeaderOutput)
        assert o.command == sc.leader_input(k * sc.clock.dt_s)
        assert o.mean.shape == (3,) and o.cov.shape == (3, 3)
        assert 1.0 <= o.n_eff <= sc.pf.n_particles
    assert outs[0].obs_sv < 1e-9  # one pose: a snapshot is rank 2
    assert outs[-1].obs_sv > 1e-4  # moving with two landmarks: observable
    assert np.hypot(*(outs[-1].mean[:2] - truth[-1, :2])) < 0.5


def test_planned_command_is_the_steps_command_in_profile_mode_only():
    # The process publishes planned_command(k) before the filter runs: it must be step(k)'s command
    # exactly (bit for bit), and absent in waypoints mode, where the command needs the estimate.
    sc = load("paper_2lm")
    lid = sc.leader_robot.id
    world = WorldCore(sc)
    core = LeaderCore(sc, lid, sc.rng("agent", lid))
    for k in range(400):  # the first 4 s in closed loop; the segment edges below
        planned = core.planned_command(k)
        out = core.step(k, _bearings(world, lid))
        assert planned == out.command and all(type(c) is float for c in planned)
        world.advance({lid: out.command})
    for t_s in (8.995, 9.0, 11.995, 12.0, 15.99):  # segment edges of Eq. 37
        k = round(t_s / sc.clock.dt_s)
        assert LeaderCore(sc, lid, sc.rng("agent", lid)).planned_command(k) == tuple(
            float(c) for c in sc.leader_input(k * sc.clock.dt_s))
    wsc = sc.replace(leader=LeaderSpec(mode="waypoints", waypoints=((1.0, 0.0),), waypoint_speed_mps=0.4,
                                       waypoint_radius_m=0.2, waypoint_gain=1.5))
    assert LeaderCore(wsc, lid, wsc.rng("agent", lid)).planned_command(0) is None


def test_step_semantics_predict_with_own_previous_command():
    # With K = 0 the filter only predicts; after step 1 it has moved by exactly u_0 dt (noise aside).
    sc = load("paper_0lm").replace(pf=dataclasses.replace(load("paper_0lm").pf, process_std=(0.0, 0.0, 0.0)))
    core = LeaderCore(sc, 1, sc.rng("agent", 1), filter_kind="ekf")
    o0 = core.step(0, [])
    assert np.allclose(o0.mean, sc.pf.init_mean)  # no predict at step 0
    o1 = core.step(1, [])
    v, w = sc.leader_input(0.0)
    assert o1.mean[0] == pytest.approx(sc.pf.init_mean[0] + v * sc.clock.dt_s)


def test_seeded_runs_repeat_bit_for_bit():
    sc = load("paper_2lm")
    _, a, _ = _closed_loop(sc, 100)
    _, b, _ = _closed_loop(sc, 100)
    assert all(np.array_equal(x.mean, y.mean) and x.n_eff == y.n_eff and x.command == y.command for x, y in zip(a, b))
    _, c, _ = _closed_loop(sc.replace(seed=sc.seed + 1), 100)
    assert not np.array_equal(a[-1].mean, c[-1].mean)


def test_waypoints_mode_reaches_every_waypoint_and_stops():
    base = load("accuracy_2lm")
    wps = ((1.5, 0.0), (2.5, 1.0), (2.0, 2.0))
    sc = base.replace(leader=LeaderSpec(mode="waypoints", waypoints=wps, waypoint_speed_mps=0.4,
                                        waypoint_radius_m=0.2, waypoint_gain=1.5))
    core, outs, truth = _closed_loop(sc, 2500)
    assert core.waypoint_index == len(wps)
    assert outs[-1].command == (0.0, 0.0)
    assert all(o.command[0] >= 0.0 for o in outs)  # forward only
    for wx, wy in wps:
        assert np.min(np.hypot(truth[:, 0] - wx, truth[:, 1] - wy)) < 0.5


def test_waypoint_command_law():
    (v, w), i = waypoint_command(np.array([0.0, 0.0, 0.0]), [(1.0, 1.0)], 0, 0.4, 0.2, 1.5, 3.0)
    assert i == 0 and v == pytest.approx(0.4 * math.cos(math.pi / 4)) and w == pytest.approx(1.5 * math.pi / 4)
    (v, w), i = waypoint_command(np.array([0.0, 0.0, 0.0]), [(-1.0, 0.01)], 0, 0.4, 0.2, 1.5, 3.0)
    assert v == 0.0 and w == pytest.approx(3.0)  # behind: turn on the spot, saturated
    (v, w), i = waypoint_command(np.array([1.0, 1.0, 0.0]), [(1.05, 1.0)], 0, 0.4, 0.2, 1.5, 3.0)
    assert i == 1 and (v, w) == (0.0, 0.0)


def test_waypoint_command_slows_on_the_same_path_while_uncertain():
    """Above slow_sigma_m of position sd, v and w scale by slow_sigma / sd (down to the floor):
    the curvature w / v is the one the estimate asks for; at or below it nothing changes."""
    pose, wp = np.array([0.0, 0.0, 0.0]), [(1.0, 1.0)]
    (v0, w0), _ = waypoint_command(pose, wp, 0, 0.4, 0.2, 1.5, 3.0)
    (v1, w1), _ = waypoint_command(pose, wp, 0, 0.4, 0.2, 1.5, 3.0, sigma_xy_m=0.3, slow_sigma_m=0.3)
    assert (v1, w1) == (v0, w0)
    (v2, w2), _ = waypoint_command(pose, wp, 0, 0.4, 0.2, 1.5, 3.0, sigma_xy_m=0.6, slow_sigma_m=0.3)
    assert v2 == pytest.approx(0.5 * v0) and w2 == pytest.approx(0.5 * w0) and w2 / v2 == pytest.approx(w0 / v0)
    (v3, w3), _ = waypoint_command(pose, wp, 0, 0.4, 0.2, 1.5, 3.0, sigma_xy_m=30.0, slow_sigma_m=0.3,
                                   min_speed_ratio=0.25)
    assert v3 == pytest.approx(0.25 * v0) and w3 == pytest.approx(0.25 * w0)


def test_a_waypoint_leader_with_a_wide_filter_drives_slower():
    """LeaderCore feeds its own covariance to the law: with the paper's PF noise (0.05 per step)
    the position sd is above 0.6 m after 2 s and the leader drives at most 0.3 / sd of its speed;
    a slow_sigma above that sd lets it drive at full speed on the same filter."""
    base = load("paper_2lm")
    lead = LeaderSpec(mode="waypoints", waypoints=((8.0, 0.0),), waypoint_speed_mps=0.4,
                      waypoint_slow_sigma_m=0.3, waypoint_min_speed_ratio=0.25)
    _, outs, _ = _closed_loop(base.replace(leader=lead), 400)
    sd = [math.sqrt(o.cov[0, 0] + o.cov[1, 1]) for o in outs[200:]]
    assert min(sd) > 0.6  # the filter is wide
    assert all(o.command[0] <= 0.4 * max(0.25, 0.3 / s) + 1e-12 for o, s in zip(outs[200:], sd))
    assert np.mean([o.command[0] for o in outs[200:]]) < 0.2
    _, fast, _ = _closed_loop(base.replace(leader=dataclasses.replace(lead, waypoint_slow_sigma_m=50.0)), 400)
    assert np.mean([o.command[0] for o in fast[200:]]) > 0.3


def test_errors():
    sc = load("paper_2lm")
    core = LeaderCore(sc, 1, sc.rng("agent", 1))
    with pytest.raises(ValueError, match="expected step 0, got 1"):
        core.step(1, [])
    with pytest.raises(ValueError, match="unknown landmark id 9"):
        core.step(0, [(9, 0.1, True)])
    core.step(0, [(1, 0.7, True), (2, -0.4, False)])
    with pytest.raises(ValueError, match="expected step 1, got 3"):
        core.step(3, [])
    with pytest.raises(ValueError, match="unknown leader filter 'ukf'; known: 'pf', 'ekf', 'eif'"):
        LeaderCore(sc, 1, sc.rng("agent", 1), filter_kind="ukf")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(landmark_id, bearing_rad, valid\)"):
        core.step(1, [(1, 0.1)])  # type: ignore[list-item]


@pytest.mark.parametrize("kind", ["ekf", "eif"])
def test_other_filters_in_the_core(kind):
    sc = load("paper_2lm")
    _, outs, truth = _closed_loop(sc, 300, filter_kind=kind)
    assert np.hypot(*(outs[-1].mean[:2] - truth[-1, :2])) < 0.5
