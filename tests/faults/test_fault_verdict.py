"""The verdict of a run with a fault plan (deploy/verdict.py): planned losses and their orphans are
not judged, a robot's outage is excused until it is back, and settling is judged outside faults."""

from __future__ import annotations

import math

import numpy as np

from deploy.verdict import Series, evaluate, outage_ends
from protocol import scenario as S

DT = 0.1
T = np.arange(100) * DT  # 10 s


def _scenario():
    pose = {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0}
    return S.from_dict({
        "name": "chain", "clock": {"dt_s": DT, "duration_s": 10.0},
        "robots": [{"id": 1, "role": "leader", "initial": pose},
                   {"id": 2, "role": "follower", "leader_id": 1, "rho_des_m": 0.5, "initial": pose},
                   {"id": 3, "role": "follower", "leader_id": 2, "rho_des_m": 0.5, "initial": pose}],
    })


def _series(err3=None, gap3=None):
    """Three robots in a line along x at 0.4 m/s, each 0.5 m behind the one before (+ err3 for R3);
    R3 sends no command in the steps of gap3."""
    poses = np.zeros((len(T), 3, 3))
    for i in range(3):
        poses[:, i, 0] = 0.4 * T - 0.5 * i
    if err3 is not None:
        poses[:, 2, 0] -= err3
    cmds = np.zeros((len(T), 3, 2))
    cmds[:, :, 0] = 0.4
    if gap3 is not None:
        cmds[gap3, 2] = np.nan
    return Series(T, (1, 2, 3), poses, cmds, 0)


def _check(v, name):
    return next(c for c in v.checks if c.name == name)


def test_a_killed_robot_and_its_orphans_are_planned_losses():
    gap = T >= 2.0
    err = np.where(T >= 2.0, 0.4 * (T - 2.0), 0.0)  # R3 stopped by the world, R2 drives away
    assert not evaluate(_series(err, gap), _scenario()).passed  # unplanned: lost and unsettled
    v = evaluate(_series(err, gap), _scenario(), planned_losses={3}, fault_spans=[(2.0, 2.0)])
    assert v.passed, v.format()
    assert "planned losses [3]" in _check(v, "robots_lost").detail
    v2 = evaluate(_series(err, gap), _scenario(), planned_losses={2}, fault_spans=[(2.0, 2.0)])
    assert "orphans not judged: R3" in _check(v2, "settle_rho").detail


def test_an_outage_is_excused_until_the_robot_is_back():
    gap = (T >= 3.0) & (T < 4.5)  # restarted at 3.5 s, back (first command) at 4.5 s
    err = np.where(gap, 0.2, 0.0)
    s = _series(err, gap)
    assert outage_ends(s, {3: [(3.0, 3.5)]}) == {3: [(3.0, 4.5)]}
    v = evaluate(s, _scenario(), outages={3: [(3.0, 3.5)]})
    assert v.passed, v.format()
    assert _check(v, "robots_lost").value == 0 and "15 steps of planned outages" in _check(v, "robots_lost").detail
    rec = _check(v, "recovery")
    assert rec.value == 0.0 and "fault 3-4.5 s" in rec.detail  # the span ends when it is back
    # not back by the end: the gap after the outage is a loss, and it never recovers
    gap2 = T >= 3.0
    v = evaluate(_series(np.where(gap2, 0.2, 0.0), gap2), _scenario(), outages={3: [(3.0, 3.5)]})
    assert _check(v, "recovery").value == math.inf and not v.passed


def test_settling_is_judged_outside_fault_spans_and_their_recovery():
    err = np.where((T >= 6.0) & (T < 8.0), 0.2, 0.0)  # off while a link fault lasts, then back
    v = evaluate(_series(err), _scenario(), fault_spans=[(6.0, 7.5)])
    assert v.passed, v.format()
    assert _check(v, "settle_rho").judged is True and _check(v, "recovery").value == 0.5
    assert not evaluate(_series(err), _scenario()).passed  # without the plan it is a failure


def test_the_verdicts_inputs_from_the_executed_events():
    from deploy.verdict import faults_from_events

    sc = S.load("paper_2lm").with_faults({"faults": [
        {"at_s": 1.0, "action": "kill", "target": "robot:4"},
        {"at_s": 2.0, "action": "restart", "target": "robot:3", "duration_s": 1.0},
        {"at_s": 3.0, "action": "stop", "target": "robot:2", "duration_s": 5.0},  # the run ends first
        {"at_s": 4.0, "action": "drop", "duration_s": 2.0},
        {"at_s": 5.0, "action": "clone", "target": "robot:2"}]})

    def ev(i, phase, t, rid, action, target="robot"):
        return {"fault_index": i, "phase": phase, "sim_time_s": t, "target_system": rid, "action": action,
                "target": target}

    events = [ev(0, "start", 1.01, 4, "kill"), ev(1, "start", 2.0, 3, "restart"), ev(1, "end", 3.02, 3, "restart"),
              ev(2, "start", 3.0, 2, "stop"), ev(3, "start", 4.0, 0, "drop", "link"), ev(3, "end", 6.0, 0, "drop", "link"),
              ev(4, "start", 5.0, 2, "clone")]
    fo = faults_from_events(events, sc)
    assert fo.planned_losses == {4, 2}
    # the link fault (no src/dst: every robot's frames) is an outage of every robot in its window
    assert fo.outages == {3: [(2.0, 3.02), (4.0, 6.0)], 1: [(4.0, 6.0)], 2: [(4.0, 6.0)], 4: [(4.0, 6.0)]}
    assert fo.fault_spans == ((1.01, 1.01), (3.0, 3.0), (4.0, 6.0), (5.0, 5.0))


def test_a_partition_is_an_outage_of_the_robots_cut_from_the_world():
    from deploy.verdict import _link_robots

    sc = S.load("paper_2lm")
    part = S.FaultSpec(at_s=4.0, action="partition", duration_s=3.0, groups=((3, 4), (1, 2, 250)))
    assert _link_robots(part, sc) == {3, 4}
    assert _link_robots(S.FaultSpec(at_s=1.0, action="drop", duration_s=1.0, src=(3,)), sc) == {3}
    assert _link_robots(S.FaultSpec(at_s=1.0, action="drop", duration_s=1.0, src=(250,)), sc) == {1, 2, 3, 4}


def test_touching_spans_are_judged_as_one():
    """A link fault that ends when a kill happens: recovery is judged after both, not in between."""
    gap = T >= 2.0
    v = evaluate(_series(None, gap), _scenario(), planned_losses={3}, fault_spans=[(1.0, 2.0), (2.0, 2.0)])
    rec = _check(v, "recovery")
    assert rec.passed and "fault 1-2 s: 0.00 s" in rec.detail and rec.detail.count("fault") == 1


def test_a_killed_world_ends_the_run_without_a_recovery_to_judge():
    from deploy.verdict import faults_from_events

    sc = _scenario().replace(faults=(S.FaultSpec(4.0, "kill", "world"),))
    ev = [{"fault_index": 0, "target_system": 0, "sim_time_s": 4.0, "phase": "start", "action": "kill",
           "target": "world"}]
    fo = faults_from_events(ev, sc)
    assert fo.fault_spans == () and not fo.planned_losses
    n = 40  # the truth ends at the kill
    s = Series(T[:n], (1, 2, 3), _series().poses[:n], _series().commands[:n], 0)
    v = evaluate(s, sc, fo.planned_losses, fo.fault_spans, fo.outages)
    assert v.passed and "recovery" not in [c.name for c in v.checks], v.format()
    # a stopped world is a span like any other
    ev2 = ev + [dict(ev[0], phase="end", sim_time_s=4.0)]
    sc2 = sc.replace(faults=(S.FaultSpec(4.0, "stop", "world", 1.0),))
    assert faults_from_events([dict(e, action="stop") for e in ev2], sc2).fault_spans == ((4.0, 4.0),)


def test_a_robot_is_back_when_it_commands_steadily_again():
    """Back from a hang, a robot may answer one stale step and then skip some while it catches up
    with a world that did not wait for it: it is back at the first command that starts `steady`
    consecutive ones."""
    gap = ((T >= 3.0) & (T < 4.5)) | ((T > 4.55) & (T < 5.0))  # one command at 4.5 s, then steady from 5.0
    s = _series(np.zeros(len(T)), gap)
    assert outage_ends(s, {3: [(3.0, 3.5)]}) == {3: [(3.0, 4.5)]}
    assert outage_ends(s, {3: [(3.0, 3.5)]}, steady=3) == {3: [(3.0, 5.0)]}
    assert outage_ends(s, {3: [(3.0, 3.5)]}, steady=10**6) == {3: [(3.0, 5.0)]}  # a run to the end counts


def test_the_outages_the_world_detected_are_read_from_its_failsafe_events():
    from deploy.verdict import detected_outages

    events = [{"kind": "admitted", "sysid": 3, "step": 0}, {"kind": "stopped", "sysid": 3, "step": 32},
              {"kind": "gone", "sysid": 3, "step": 40}, {"kind": "admitted", "sysid": 3, "step": 45},
              {"kind": "back", "sysid": 3, "step": 46},
              {"kind": "gone", "sysid": 2, "step": 50}, {"kind": "admitted", "sysid": 2, "step": 60},
              {"kind": "stopped", "sysid": 2, "step": 70}, {"kind": "back", "sysid": 2, "step": 72},  # late, token up
              {"kind": "lost", "sysid": 1, "step": 80}, {"kind": "gone", "sysid": 1, "step": 90},  # never back
              {"kind": "gone", "sysid": 250, "step": 10}, {"kind": "admitted", "sysid": 250, "step": 12},
              {"kind": "retarget", "sysid": 3, "step": 33, "detail": "leader 1"}]
    got = detected_outages(events, DT, (1, 2, 3))
    assert {r: [(round(a, 6), round(b, 6)) for a, b in v] for r, v in got.items()} == {3: [(3.2, 4.5)], 2: [(5.0, 6.0)]}


def test_an_outage_the_world_detected_is_judged_as_a_fault_not_as_lost_robots():
    gap = (T >= 3.0) & (T < 4.5)  # R3's host cut off from 3.0 s; the world stops R3 at 3.2 s, back at 4.5 s
    s = _series(np.where(gap, 0.2, 0.0), gap)
    detected = {3: [(3.2, 4.5)]}
    assert "robots_lost" in evaluate(s, _scenario()).failed  # not judged: lost
    v = evaluate(s, _scenario(), detected=detected)
    assert v.passed, v.format()
    d = _check(v, "detected_outages")
    assert d.value == 1 and not d.judged and "R3 3.00-4.50 s" in d.detail  # from its first missing command
    assert "planned and detected outages not counted" in _check(v, "robots_lost").detail
    rec = _check(v, "recovery")
    assert rec.value == 0.0 and "fault 3-4.5 s" in rec.detail
    # ... and judged: a formation that does not recover after the robot is back fails
    off = np.where(T >= 3.0, 0.2, 0.0)
    v = evaluate(_series(off, gap), _scenario(), detected=detected)
    assert "recovery" in v.failed, v.format()
    # an outage the fault plan explains is not listed again
    v = evaluate(s, _scenario(), outages={3: [(3.0, 3.5)]}, detected=detected)
    assert v.passed and _check(v, "detected_outages").value == 0
