"""Waypoint missions (issue 14): the shipped ones pass their verdict in process with the leader's
error near its bound and inside its own 3 sigma; the study's judgement and diagnosis."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deploy.sim import run_in_process
from deploy.waypoints_study import diagnose_leader, follower_region, judge_run, leader_judgement
from protocol import scenario as S

WAYPOINT_SCENARIOS = [n for n in S.shipped() if S.load(n).leader.mode == "waypoints"]


def test_the_waypoint_missions_are_shipped():
    assert {"waypoints_scurve", "waypoints_loop"} <= set(WAYPOINT_SCENARIOS)


@pytest.mark.parametrize("name", WAYPOINT_SCENARIOS)
def test_a_shipped_waypoint_mission_passes_in_process(name):
    """Verdict (followers within 5 cm from 5 s, separation >= rho_min, forward only), the leader's
    RMSE within 1.2x its trajectory-conditional bound and its error inside 3 sigma >= 95 % of steps,
    and the mission flown: the leader ends at its last waypoint."""
    sc = S.load(name)
    run = run_in_process(sc)
    r = judge_run(run)
    assert r["verdict"].passed, r["verdict"].format()
    lead = r["leader"]
    assert lead["ratio"] <= 1.2 and lead["in_3sigma"] >= 0.95, lead
    li = run.ids.index(sc.leader_robot.id)
    assert np.hypot(*(run.poses[-1, li, :2] - sc.leader.waypoints[-1])) < 2 * sc.leader.waypoint_radius_m


def test_leader_judgement_counts_steps_inside_three_sigma():
    sc = S.load("waypoints_scurve")
    n = 100
    true = np.zeros((n, 3))
    true[:, 0] = np.arange(n) * 0.004
    cmds = np.tile([0.4, 0.0], (n, 1))
    cov = np.tile(np.diag([0.01**2, 0.01**2, 0.001**2]), (n, 1, 1))
    mean = true.copy()
    mean[:25, 1] += 0.05  # 5 sd off in y for a quarter of the steps
    r = leader_judgement(sc, true, cmds, mean, cov, np.ones((n, 2), bool))
    assert r["in_3sigma"] == pytest.approx(0.75) and r["first_out_s"] == 0.0
    assert r["rmse_xy_m"] == pytest.approx(0.025) and r["ratio"] == pytest.approx(0.025 / r["bound_xy_m"])


def test_the_paper_pf_noise_breaks_the_mission_through_the_loop():
    """Issue 14's divergence: with the paper's PF process noise (0.05 per step) and the law
    acting on the estimate, the leader's error is metres and outside its 3 sigma; the same filter
    with the law on the true pose stays inside its 3 sigma; the shipped (matched) noise is cm."""
    base = S.load("waypoints_scurve").with_overrides(duration_s=15.0)
    paper = base.replace(pf=dataclasses.replace(base.pf, process_std=(0.05, 0.05, 0.05)),
                         leader=dataclasses.replace(base.leader, waypoint_slow_sigma_m=1e9))
    loop, oracle, shipped = diagnose_leader(paper, False), diagnose_leader(paper, True), diagnose_leader(base, False)
    assert loop["rmse_xy_m"] > 1.0 and loop["in_3sigma"] < 0.9
    assert oracle["in_3sigma"] > 0.99 and oracle["rmse_xy_m"] < 0.5 * loop["rmse_xy_m"]
    assert shipped["rmse_xy_m"] < 0.1 and shipped["in_3sigma"] > 0.95


def test_follower_region_runs_the_grid_and_refuses_the_singular_band():
    rows = follower_region([0.45], [0.785, 1.5], [(-0.2, 0.0)], duration_s=6.0)
    ok, singular = rows
    assert ok["passed"] and not ok["loops"] and ok["settle_s"] < 5.0
    assert "singular" in singular["error"] or "phi_des" in singular["error"]


def test_a_follower_that_starts_ahead_of_its_leader_yields_instead_of_looping():
    """Issue 14: 0.5 m ahead of its leader (in its path, and 0.3 m beside it) a follower used to
    loop at v_max for 8-14 s or be run over (3 mm). It lets its leader pass and settles."""
    rows = follower_region([0.45], [0.785], [(0.5, 0.0), (0.5, 0.3)], duration_s=8.0)
    for r in rows:
        assert not r["loops"] and r["vmax_s"] == 0.0 and r["min_sep_m"] >= 0.15, r
        assert r["settle_s"] < 5.0 and r["passed"], r
