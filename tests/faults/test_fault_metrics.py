"""deploy.faultmetrics on synthetic series: a chain 1 <- 2 <- 3 <- 4 driving straight in formation
(paper_2lm's ids and set points), with faults that are handled (metrics pass) and not (fail)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from deploy.faultmetrics import ModeChange, fault_metrics, set_points
from deploy.verdict import Series
from protocol.scenario import FaultSpec, load

DT = 0.01
N = 1200  # 12 s
V = 0.4


def _sc(heal: bool = False, faults=()):
    sc = load("paper_2lm")
    sc = sc.replace(faults=tuple(faults))
    if heal:
        sc = sc.replace(failsafe=replace(sc.failsafe, orphan_policy="heal"))
    return sc


def _formation():
    """Every robot on the x axis at its set distance behind its leader, heading 0, at V."""
    t = np.arange(N) * DT
    ids = (1, 2, 3, 4)
    offset = {1: 0.0, 2: -0.45, 3: -0.90, 4: -1.65}
    poses = np.zeros((N, 4, 3))
    for c, rid in enumerate(ids):
        poses[:, c, 0] = V * t + offset[rid]
    cmds = np.zeros((N, 4, 2))
    cmds[:, :, 0] = V
    return t, ids, poses, cmds


def _ev(action, rid, t_s, phase="start", idx=0, target="robot", wall=None):
    k = int(round(t_s / DT))
    return {"fault_index": idx, "target_system": rid, "sim_time_s": t_s, "step": k, "phase": phase,
            "action": action, "target": target, "sent_ns": wall if wall is not None else int(1e18 + t_s * 1e9)}


def _stand_still(poses, cmds, col, k0, zero_cmd=True, nan_cmd=False):
    poses[k0:, col] = poses[k0, col]
    if nan_cmd:
        cmds[k0:, col] = np.nan
    elif zero_cmd:
        cmds[k0:, col] = 0.0


def test_a_killed_middle_follower_is_detected_safe_and_the_rest_recovered():
    t, ids, poses, cmds = _formation()
    k0 = 400
    _stand_still(poses, cmds, 2, k0, nan_cmd=True)  # robot 3 dies where it is
    _stand_still(poses, cmds, 3, k0 + 3)  # robot 4 holds 3 steps later
    sc = _sc()
    fs = [{"kind": "gone", "sysid": 3, "step": k0, "detail": "token"}]
    modes = [ModeChange(4, k0 + 2, "FAILSAFE", int(1e18 + 4.02e9))]
    lost = [(int(1e18 + 4.5e9), 3), (int(1e18 + 1e9), 7)]  # the second one is before the fault
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, [_ev("kill", 3, 4.0)], fs, modes, lost)
    assert m["affected"] == [3, 4]
    assert m["detected_after_s"] == pytest.approx(0.0)
    assert m["safe_after_s"] == pytest.approx(0.03)  # robot 4's first (0, 0); robot 3 gone at once
    assert m["safe_limit_s"] == pytest.approx(sc.failsafe.leader_timeout_s + DT)
    assert m["judged_followers"] == [2]  # robot 3 is down, robot 4 holds by design
    assert m["recovered_after_s"] == pytest.approx(0.0)
    assert m["min_separation_m"] == pytest.approx(0.45, abs=1e-9)  # at the fault's start
    assert m["max_rho_error_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["frames_lost"] == 3


def test_an_orphan_that_drives_on_is_never_safe_and_comes_too_close():
    t, ids, poses, cmds = _formation()
    k0 = 400
    _stand_still(poses, cmds, 2, k0, nan_cmd=True)
    # robot 4 ignores the loss: it drives on into the dead robot 3
    sc = _sc()
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, [_ev("kill", 3, 4.0)],
                        [{"kind": "gone", "sysid": 3, "step": k0, "detail": ""}])
    assert m["safe_after_s"] is None  # robot 4 never commands (0, 0)
    assert m["min_separation_m"] < sc.control.rho_min_m


def test_a_hang_whose_robot_never_catches_up_does_not_recover():
    t, ids, poses, cmds = _formation()
    k0, k1 = 400, 700
    # robot 2 stopped for 3 s (the world holds it), then goes on at V: 1.2 m behind for good
    poses[k0:k1, 1] = poses[k0, 1]
    poses[k1:, 1, 0] = poses[k0, 1, 0] + V * (t[k1:] - t[k1])
    cmds[k0:k1, 1] = np.nan
    sc = _sc(faults=[FaultSpec(4.0, "stop", "robot:2", 3.0)])
    ev = [_ev("stop", 2, 4.0), _ev("stop", 2, 7.0, phase="end")]
    fs = [{"kind": "lost", "sysid": 2, "step": k0 + 2, "detail": ""}]
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, ev, fs)
    assert m["detected_after_s"] == pytest.approx(0.02)
    assert m["recovered_after_s"] is None
    assert m["max_rho_error_m"] == pytest.approx(1.2, abs=0.01)
    assert m["back_after_s"] == pytest.approx(0.0)


def test_a_hang_caught_up_recovers_when_the_error_is_back_within_tolerance():
    t, ids, poses, cmds = _formation()
    k0, k1 = 400, 700
    gap = np.zeros(N)
    gap[k0:k1] = V * (t[k0:k1] - t[k0])  # falls behind while stopped
    catch = np.clip(1.2 - 0.6 * (t - 7.0), 0.0, None)  # then closes at 0.6 m/s more than V: 2 s
    gap[k1:] = catch[k1:]
    poses[:, 1, 0] -= gap
    # its followers keep their distance to it
    poses[:, 2, 0] -= gap
    poses[:, 3, 0] -= gap
    sc = _sc(faults=[FaultSpec(4.0, "stop", "robot:2", 3.0)])
    ev = [_ev("stop", 2, 4.0), _ev("stop", 2, 7.0, phase="end")]
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, ev, [{"kind": "lost", "sysid": 2, "step": k0, "detail": ""}])
    # within 5 cm once the gap is below 0.05 m: 7 s + (1.2 - 0.05) / 0.6
    assert m["recovered_after_s"] == pytest.approx((1.2 - 0.05) / 0.6, abs=2 * DT)


def test_heal_judges_the_orphan_against_its_healed_set_point():
    t, ids, poses, cmds = _formation()
    k0 = 400
    _stand_still(poses, cmds, 2, k0, nan_cmd=True)  # robot 3 dies
    # robot 4 takes robot 3's place behind robot 2 (0.45 m) over 1 s, then stays there
    target = poses[:, 1, 0] - 0.45
    start = poses[k0, 3, 0]
    frac = np.clip((t - 4.0) / 1.0, 0.0, 1.0)
    poses[k0:, 3, 0] = start + frac[k0:] * (target[k0:] - start)
    sc = _sc(heal=True)
    fs = [{"kind": "gone", "sysid": 3, "step": k0, "detail": ""},
          {"kind": "retarget", "sysid": 4, "step": k0, "detail": "leader 2"}]
    sp = set_points(sc, ids, N, DT, fs)
    assert sp[4][0][k0 - 1] == 3 and sp[4][0][k0] == 2 and sp[4][1][k0] == pytest.approx(0.45)
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, [_ev("kill", 3, 4.0)], fs)
    assert m["affected"] == [3]  # the orphan is retargeted, not held
    assert m["judged_followers"] == [2, 4]
    assert 0.8 < m["recovered_after_s"] <= 1.0 + DT
    # without the retarget event robot 4 is judged against robot 3: never back
    [m2] = fault_metrics(Series(t, ids, poses, cmds), sc, [_ev("kill", 3, 4.0)], fs[:1])
    assert m2["recovered_after_s"] is None


def test_a_stopped_world_is_timed_on_the_wall_clock_in_realtime():
    t, ids, poses, cmds = _formation()
    sc = _sc(faults=[FaultSpec(4.0, "stop", "world", 3.0)]).with_overrides(clock="realtime")
    w0 = int(1.7e18)
    ev = [_ev("stop", 0, 4.0, target="world", wall=w0), _ev("stop", 0, 4.0, phase="end", target="world",
                                                             wall=w0 + int(3e9))]
    modes = [ModeChange(r, 400, "FAILSAFE", w0 + int((0.30 + 0.01 * r) * 1e9)) for r in ids]
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, ev, [], modes)
    assert m["detected_after_s"] == pytest.approx(0.31)
    assert m["safe_after_s"] == pytest.approx(0.34)
    assert m["safe_limit_s"] == pytest.approx(sc.failsafe.world_timeout_s + DT)
    # one robot never holds: not safe
    [m] = fault_metrics(Series(t, ids, poses, cmds), sc, ev, [], modes[:3])
    assert m["safe_after_s"] is None
    assert not math.isnan(m["min_separation_m"])
