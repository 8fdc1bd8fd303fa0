"""Closed loop, in process, no bus: the world core, a profile leader and every FollowerCore.

Step k: obs = world.observe(); leader command = scenario.leader_input(k dt) (the real LeaderCore is
not used here); followers in chain order get the leader's command of step k-1; world.advance(all
commands of step k). Run as a script for the figures quoted in docs/follower.md:

    .venv/bin/python tests/unit/test_follower_closed_loop.py
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from agents.follower.core import FollowerCore
from protocol.scenario import Scenario, WorldNoise, load
from world.core import WorldCore
from protocol.angles import wrap
from world.sensing import relative_observation


def chain_order(sc: Scenario) -> list[int]:
    order, frontier = [], [sc.leader_robot.id]
    while frontier:
        kids = [r.id for lid in frontier for r in sorted(sc.followers, key=lambda r: r.id) if r.leader_id == lid]
        order += kids
        frontier = kids
    return order


@dataclass
class Loop:
    t: np.ndarray  # (n,) s
    fids: list[int]
    true: np.ndarray  # (n, F, 3) true [rho, phi, alpha] at step k
    est: np.ndarray  # (n, F, 3) UKF estimate after the step-k update
    cmd: np.ndarray  # (n, F, 2) follower commands
    poses: np.ndarray  # (n, R, 3) true poses at step k
    ids: tuple[int, ...]
    behind: np.ndarray  # (n, F) follower position along its leader's heading (m), < 0 = behind


def run_closed_loop(sc: Scenario, n_steps: int | None = None) -> Loop:
    n = sc.n_steps if n_steps is None else n_steps
    world = WorldCore(sc)
    lead = sc.leader_robot.id
    fids = chain_order(sc)
    cores = {f: FollowerCore(sc, f) for f in fids}
    prev = {rid: (0.0, 0.0) for rid in world.ids}
    F = len(fids)
    out = Loop(t=np.arange(n) * sc.clock.dt_s, fids=fids, true=np.empty((n, F, 3)), est=np.empty((n, F, 3)),
               cmd=np.empty((n, F, 2)), poses=np.empty((n, len(world.ids), 3)), ids=world.ids,
               behind=np.empty((n, F)))
    for k in range(n):
        out.poses[k] = world.poses
        obs = world.observe()
        cmds = {lead: sc.leader_input(k * sc.clock.dt_s)}
        for j, f in enumerate(fids):
            rel = obs.relative[f]
            fo = cores[f].step(k, rel.phi_rad, rel.alpha_rad, rel.valid, prev[rel.leader_id])
            cmds[f] = fo.command
            pf, pl = world.pose(f), world.pose(rel.leader_id)
            out.true[k, j] = relative_observation(pf, pl)
            out.est[k, j] = fo.s
            out.cmd[k, j] = fo.command
            out.behind[k, j] = (pf[0] - pl[0]) * np.cos(pl[2]) + (pf[1] - pl[1]) * np.sin(pl[2])
        world.advance(cmds)
        prev = cmds
    return out


def figures(sc: Scenario, loop: Loop, t_settle: float = 5.0) -> dict[int, dict[str, float]]:
    m = loop.t >= t_settle
    res = {}
    for j, f in enumerate(loop.fids):
        r = sc.robot(f)
        erho = loop.true[:, j, 0] - r.rho_des_m
        ephi = wrap(loop.true[:, j, 1] - r.phi_des_rad)
        est_rho = loop.est[:, j, 0] - loop.true[:, j, 0]
        inside = np.abs(erho) <= 0.05
        # first time after which rho stays within 5 cm (NaN if never)
        bad = np.nonzero(~inside)[0]
        t_in = 0.0 if bad.size == 0 else (loop.t[bad[-1] + 1] if bad[-1] + 1 < len(loop.t) else np.nan)
        res[f] = dict(rho_rmse=float(np.sqrt(np.mean(erho[m] ** 2))), rho_maxerr=float(np.abs(erho[m]).max()),
                      phi_rmse=float(np.sqrt(np.mean(ephi[m] ** 2))), t_within_5cm=float(t_in),
                      est_rho_rmse=float(np.sqrt(np.mean(est_rho[m] ** 2))),
                      min_v=float(loop.cmd[:, j, 0].min()), max_v=float(loop.cmd[:, j, 0].max()),
                      max_abs_w=float(np.abs(loop.cmd[:, j, 1]).max()),
                      min_rho=float(loop.true[:, j, 0].min()), max_behind=float(loop.behind[m, j].max()))
    return res


def _noise_free(sc: Scenario) -> Scenario:
    """The paper gives no true process noise: the world integrates exactly; sensor noise stays."""
    return sc.replace(world=WorldNoise((0.0, 0.0, 0.0)))


@pytest.fixture(scope="module")
def paper_loop():
    """The shipped paper scenario, world process noise (0.0002 per step) and sensor noise on."""
    sc = load("paper_2lm")
    assert sc.world.process_std != (0.0, 0.0, 0.0)
    return sc, run_closed_loop(sc)


def test_rho_within_5cm_within_5s(paper_loop):
    sc, lp = paper_loop
    after = lp.t >= 5.0
    for j, f in enumerate(lp.fids):
        err = np.abs(lp.true[after, j, 0] - sc.robot(f).rho_des_m)
        assert err.max() <= 0.05, f"robot {f}: |rho - rho_des| up to {err.max():.3f} m after 5 s"


def test_paper_rho0_guesses_miss_the_5s_target():
    """Documents the observability limit: with the paper's s(0) ranges (0.4474, 0.4360, 0.4126 m
    against true 0.18, 0.35, 0.20 m) and the paper's P = 1.13, some follower's range error does not
    settle within 5 s, because the formation moves rigidly on the straight run (little motion across
    the line of sight). The shipped scenario therefore starts the filter from the Eq. 38 placement."""
    import dataclasses
    sc = _noise_free(load("paper_2lm"))
    guesses = {2: 0.4474, 3: 0.4360, 4: 0.4126}
    robots = tuple(dataclasses.replace(r, rho0_guess_m=guesses.get(r.id, r.rho0_guess_m)) for r in sc.robots)
    sc = sc.replace(robots=robots, ukf=dataclasses.replace(sc.ukf, p0=(1.13, 1.13, 1.13)))
    lp = run_closed_loop(sc)
    settle = []
    for j, f in enumerate(lp.fids):
        err = np.abs(lp.true[:, j, 0] - sc.robot(f).rho_des_m)
        bad = np.nonzero(err > 0.05)[0]
        settle.append(lp.t[bad[-1] + 1] if bad.size and bad[-1] + 1 < len(lp.t) else (0.0 if not bad.size else np.inf))
    assert max(settle) > 5.0, f"settle times {settle}: the paper's guesses now meet 5 s (update the docs)"


def test_forward_only_and_within_limits(paper_loop):
    sc, lp = paper_loop
    c = sc.control
    assert lp.cmd[..., 0].min() >= 0.0
    assert lp.cmd[..., 0].max() <= c.v_max_mps and np.abs(lp.cmd[..., 1]).max() <= c.w_max_radps
    assert np.isfinite(lp.cmd).all()


def test_followers_end_up_behind_their_leaders(paper_loop):
    sc, lp = paper_loop
    after = lp.t >= 5.0
    assert (lp.behind[after] < 0.0).all(), lp.behind[after].max(axis=0)
    # and on the desired side of the singularity: cos(phi) > 0 (leader ahead)
    assert (np.cos(lp.true[after, :, 1]) > 0.0).all()


def test_r3_r4_leave_the_singularity():
    """Eq. 38: R3 and R4 start exactly at phi = -pi/2 from their leaders (cos phi = 0)."""
    sc = _noise_free(load("paper_2lm"))
    lp = run_closed_loop(sc, n_steps=300)
    for f in (3, 4):
        j = lp.fids.index(f)
        assert abs(np.cos(lp.true[0, j, 1])) < 1e-12
        assert np.cos(lp.true[-1, j, 1]) > 0.3


def test_seeded_runs_are_bit_identical():
    sc = load("paper_2lm")  # with the world's process and sensor noise
    a, b = run_closed_loop(sc, n_steps=400), run_closed_loop(sc, n_steps=400)
    for name in ("true", "est", "cmd", "poses"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = run_closed_loop(sc.replace(seed=sc.seed + 1), n_steps=400)
    assert not np.array_equal(a.est, c.est)


def test_noisy_world_stays_safe_and_forward():
    """Shipped world noise (0.005 m per step on each robot's x, y): rho is unobservable while the
    formation moves rigidly, so the 5 cm figure is out of reach (docs/follower.md); still, no
    follower may drive backwards, leave its limits or touch its leader."""
    sc = load("paper_2lm")
    for seed in (1, 2, 3):
        lp = run_closed_loop(sc.replace(seed=seed))
        assert lp.cmd[..., 0].min() >= 0.0 and np.isfinite(lp.est).all()
        assert lp.true[..., 0].min() > 0.05


# ---- FollowerCore semantics ------------------------------------------------------------------------


def test_core_initialises_from_first_measurement_and_guess():
    sc = load("paper_2lm")
    core = FollowerCore(sc, 2)
    out = core.step(0, 0.9, 0.05, True, (0.0, 0.0))
    assert out.s[0] == pytest.approx(sc.robot(2).rho0_guess_m, abs=1e-3)
    assert out.s[1] == pytest.approx(0.9, abs=1e-6) and out.s[2] == pytest.approx(0.05, abs=1e-6)
    assert out.P.shape == (3, 3) and out.s.shape == (3,)
    assert out.P[1, 1] < sc.ukf.r[0]  # the update brought the measurement in
    # leader's command (0, 0) at k = 0: the follower does not need to move forward
    assert out.command[0] >= 0.0


def test_core_predicts_with_leader_cmd_and_own_previous_command():
    sc = load("paper_2lm")
    core = FollowerCore(sc, 2)
    o0 = core.step(0, 0.9, 0.0, True, (0.0, 0.0))
    o1 = core.step(1, 0.9, 0.0, False, (0.4, 0.1))  # no update: pure prediction
    from agents.estimation.relative_model import step_exact
    expect = step_exact(o0.s, (0.4, 0.1), o0.command, sc.clock.dt_s)
    np.testing.assert_allclose(o1.s, expect, atol=2e-4)  # UT mean of a near-linear map
    assert o1.P[0, 0] > o0.P[0, 0]
    o3 = core.step(3, 0.9, 0.0, False, (0.4, 0.1))  # a gap of two steps: two predictions
    assert o3.P[0, 0] > o1.P[0, 0] + sc.ukf.q[0]


def test_core_rejects_bad_input():
    sc = load("paper_2lm")
    with pytest.raises(ValueError, match="not a follower"):
        FollowerCore(sc, 1)
    core = FollowerCore(sc, 3)
    with pytest.raises(ValueError, match="steps are >= 0"):
        core.step(-1, 0.0, 0.0, True, (0.0, 0.0))
    core.step(0, 0.0, 0.0, True, (0.0, 0.0))
    with pytest.raises(ValueError, match=r"leader_cmd must have shape \(2,\)"):
        core.step(1, 0.0, 0.0, True, (0.0,))
    core.step(1, 0.0, 0.0, True, (0.0, 0.0))
    with pytest.raises(ValueError, match="steps must increase"):
        core.step(1, 0.0, 0.0, True, (0.0, 0.0))
    assert core.step(0, 0.1, 0.0, True, (0.0, 0.0)).s[1] == pytest.approx(0.1, abs=1e-6)  # 0 restarts


def test_a_joining_core_starts_from_the_step_it_joins_at():
    """A restarted follower joins at the current step: the filter starts there from that step's
    measurement (no prediction from step 0); retarget() starts it again at its range guess."""
    sc = load("paper_2lm")
    spec = sc.robot(3)
    core = FollowerCore(sc, 3)
    o = core.step(700, 0.4, 0.1, True, (0.4, 0.0))
    assert o.s[0] == pytest.approx(spec.rho0_guess_m, abs=0.05) and o.s[1] == pytest.approx(0.4, abs=0.05)
    assert np.all(np.diag(o.P) <= np.array(sc.ukf.p0) + 1e-12)  # started, not predicted for 700 steps
    for k in range(701, 720):
        o = core.step(k, 0.4, 0.1, True, (0.4, 0.0))
    core.retarget(0.7, -0.3)
    o2 = core.step(900, -0.3, 0.0, True, (0.4, 0.0))
    assert o2.s[0] == pytest.approx(0.7, abs=0.05)
    assert o2.s[1] == pytest.approx(-0.3, abs=0.05)


def test_resume_predicts_across_the_gap_as_stopped():
    """A warm restart: the saved estimate of step 390, then step 690 with the leader driving on at
    0.4 m/s and this robot stopped: the range grows by about 0.4 * 3 m (bearing-only range is not
    observable on a straight line, so the prediction is what keeps it)."""
    sc = load("paper_2lm")
    core = FollowerCore(sc, 3)
    core.resume(390, np.array([0.45, 0.0, 0.0]), np.diag([0.01, 0.01, 0.01]))
    o = core.step(690, 0.0, 0.0, True, (0.4, 0.0))
    assert o.s[0] == pytest.approx(0.45 + 0.4 * 3.0, abs=0.1)


def test_hold_commands_zero_and_the_filter_predicts_with_it():
    sc = load("paper_2lm")
    core = FollowerCore(sc, 2)
    core.step(0, 0.5, 0.0, True, (0.0, 0.0))
    o = core.step(1, 0.5, 0.0, True, (0.4, 0.3), hold=True)
    assert o.command == (0.0, 0.0)
    ref = FollowerCore(sc, 2)
    ref.step(0, 0.5, 0.0, True, (0.0, 0.0))
    moving = ref.step(1, 0.5, 0.0, True, (0.4, 0.3))
    assert moving.command != (0.0, 0.0)
    # the next prediction uses the held (0, 0), not what the controller would have said
    a = core.step(2, float("nan"), float("nan"), False, (0.4, 0.3))
    b = ref.step(2, float("nan"), float("nan"), False, (0.4, 0.3))
    assert not np.allclose(a.s, b.s)


def test_separation_guard_uses_the_range_uncertainty():
    """Below rho_min + k sigma the follower stops closing in; with sigma 0 only the mean counts."""
    import dataclasses
    from agents.control.feedback_linearization import FormationController
    sc = load("paper_2lm")
    c = FormationController(sc.control, 0.16, 0.0)
    s = (sc.control.rho_min_m + 0.05, 0.0, 0.0)  # leader straight ahead, just outside rho_min
    assert c.command(s, (0.0, 0.0))[0] > 0.0  # farther than its set point of 0.16 m: closes in...
    assert c.command(s, (0.0, 0.0), rho_margin_m=0.1)[0] == 0.0  # ...unless rho - margin < rho_min
    core = FollowerCore(sc.replace(failsafe=dataclasses.replace(sc.failsafe, rho_sigmas=3.0)), 2)
    assert core._rho_sd((0.01, 0, 0, 0, 0, 0, 0, 0, 0)) == pytest.approx(0.3)



def test_recover_raises_the_range_gain_until_within_tolerance():
    """After recover() the range channel closes at failsafe.recover_k1, and control.k1 is back
    once the estimate is within recover_within_m of the set point."""
    from agents.control.feedback_linearization import FormationController
    sc = load("paper_2lm")
    fs = sc.failsafe
    assert fs.recover_k1 > sc.control.k1
    core = FollowerCore(sc, 2)
    spec = sc.robot(2)
    core.step(0, spec.phi_des_rad, 0.0, True, (0.0, 0.0))
    core.recover()
    assert core.recovering and core.controller.k1 == fs.recover_k1
    s = (spec.rho_des_m + 0.3, spec.phi_des_rad, 0.0)
    slow = FormationController(sc.control, spec.rho_des_m, spec.phi_des_rad).terms(s, (0.0, 0.0))
    fast = core.controller.terms(s, (0.0, 0.0))
    assert fast.c[0] == pytest.approx(slow.c[0] * fs.recover_k1 / sc.control.k1)
    # an estimate at the set point ends it once it has stayed there recover_dwell_s: control.k1 again
    core.resume(0, np.array([spec.rho_des_m, spec.phi_des_rad, 0.0]), np.diag([1e-4, 1e-4, 1e-4]))
    core.recover()
    dwell = round(fs.recover_dwell_s / sc.clock.dt_s)
    assert dwell > 1
    for k in range(1, dwell):
        core.step(k, spec.phi_des_rad, 0.0, True, (0.0, 0.0))
        core.hold()  # stopped, and so is its leader: the estimate stays at the set point
    assert core.recovering and core.controller.k1 == fs.recover_k1
    core.step(dwell, spec.phi_des_rad, 0.0, True, (0.0, 0.0))
    assert not core.recovering and core.controller.k1 == sc.control.k1


def test_a_recovering_chain_closes_a_gap_faster():
    """Closed loop, no bus: robot 2 of paper_2lm held for 3 s while its leader drives on, then
    released: with recover() its true range is within 5 cm of the set point sooner than with
    control.k1 alone, never above v_max."""
    sc = load("paper_2lm").replace(world=WorldNoise((0.0, 0.0, 0.0)))
    dt = sc.clock.dt_s

    def run(recover: bool) -> float:
        world = WorldCore(sc)
        core = FollowerCore(sc, 2)
        lead = sc.leader_robot.id
        prev_lead = (0.0, 0.0)
        back = None
        for k in range(1400):
            obs = world.observe()
            o = obs.relative[2]
            held = 400 <= k < 700
            if k == 700 and recover:
                core.recover()
            out = core.step(k, o.phi_rad, o.alpha_rad, o.valid, prev_lead, hold=held)
            u_lead = sc.leader_input(k * dt)
            cmds = {r: (0.0, 0.0) for r in world.ids}
            cmds[lead], cmds[2] = u_lead, out.command
            assert out.command[0] <= sc.control.v_max_mps + 1e-12
            world.advance(cmds)
            prev_lead = u_lead
            true_rho = relative_observation(world.poses[world.ids.index(2)], world.poses[world.ids.index(lead)])[0]
            err = abs(true_rho - sc.robot(2).rho_des_m)
            if k > 700 and err < 0.05 and back is None:
                back = (k - 700) * dt
            elif err >= 0.05:
                back = None
        assert back is not None
        return back

    fast, slow = run(True), run(False)
    assert fast < 0.6 * slow, (fast, slow)


def test_own_applied_inputs_drive_the_prediction():
    """own_cmds(j): what the world applied from j to j + 1 (its odometry); with it a gap in which
    the robot was stopped is predicted as stopped even though its last command was not (0, 0)."""
    sc = load("paper_2lm")
    a, b = FollowerCore(sc, 2), FollowerCore(sc, 2)
    for c in (a, b):
        c.step(0, 0.9, 0.0, True, (0.0, 0.0))
        c.step(1, 0.9, 0.0, False, (0.4, 0.0))
    moved = a.step(9, float("nan"), float("nan"), False, (0.4, 0.0))
    stopped = b.step(9, float("nan"), float("nan"), False, (0.4, 0.0), own_cmds=lambda j: (0.0, 0.0))
    assert stopped.s[0] > moved.s[0]  # stopped while the leader drove on: farther behind
    # None: not known, the last command stands in (the same as no own_cmds)
    c = FollowerCore(sc, 2)
    c.step(0, 0.9, 0.0, True, (0.0, 0.0))
    c.step(1, 0.9, 0.0, False, (0.4, 0.0))
    same = c.step(9, float("nan"), float("nan"), False, (0.4, 0.0), own_cmds=lambda j: None)
    np.testing.assert_allclose(same.s, moved.s, atol=1e-12)


def test_heal_guess_composes_the_lost_leaders_estimate():
    """retarget() with a hop (rho, phi, alpha): the range guess is our estimate composed with
    the lost robot's estimate, rotated by our relative orientation."""
    sc = load("paper_2lm")
    core = FollowerCore(sc, 4)
    core.resume(0, np.array([0.5, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-4]))  # leader 0.5 m ahead, same heading
    core.retarget(0.3, 0.0, via=((0.4, math.pi / 2, 0.0),))  # its leader 0.4 m to its left
    assert core._rho_guess == pytest.approx(math.hypot(0.5, 0.4))
    assert core.recovering


if __name__ == "__main__":
    import sys
    names = sys.argv[1:] or ["paper_2lm"]
    for name in names:
        sc = load(name)
        for label, s in (("world noise", sc), ("noise-free world", sc.replace(world=WorldNoise((0.0, 0.0, 0.0))))):
            lp = run_closed_loop(s)
            print(f"== {name} ({label})")
            for f, d in figures(s, lp).items():
                print(f, " ".join(f"{k}={v:.4f}" for k, v in d.items()))


def _gap_rho_z(sc: Scenario, g0: int, n: int) -> np.ndarray:
    """Follower 2 hears nothing on steps [g0, g0 + n) (the world stops it) while its leader turns;
    then it predicts across the gap with its leader's inputs unknown. Returns |rho^ - rho| / sd
    for the 3 s after the gap."""
    world = WorldCore(sc)
    lead, fids = sc.leader_robot.id, chain_order(sc)
    f2 = fids[0]
    cores = {f: FollowerCore(sc, f) for f in fids}
    prev = {rid: (0.0, 0.0) for rid in world.ids}
    z = []
    for k in range(g0 + n + 300):
        obs = world.observe()
        cmds = {lead: sc.leader_input(k * sc.clock.dt_s)}
        for f in fids:
            rel = obs.relative[f]
            if f == f2 and g0 <= k < g0 + n:
                cmds[f] = (0.0, 0.0)
                continue
            kw = {}
            if f == f2 and k == g0 + n:
                kw = dict(gap_leader_cmds=lambda j: None, own_cmds=lambda j: (0.0, 0.0) if j >= g0 else None)
            fo = cores[f].step(k, rel.phi_rad, rel.alpha_rad, rel.valid, prev[rel.leader_id], **kw)
            cmds[f] = fo.command
            if f == f2 and k >= g0 + n:
                assert k > g0 + n or cores[f].unknown_steps == n
                true_rho = relative_observation(world.pose(f), world.pose(rel.leader_id))[0]
                z.append(abs(fo.s[0] - true_rho) / math.sqrt(fo.P[0, 0]))
        world.advance(cmds)
        prev = cmds
    return np.array(z)


def test_a_gap_with_unknown_leader_inputs_reports_its_uncertainty():
    """3 s unheard while the leader starts to turn (9 s): the estimate stays within 3 sd of the true
    range; without the grown covariance (unknown_input_sd 0) it claims 0.04 m and is 0.2 m off."""
    sc = load("paper_2lm")
    z = _gap_rho_z(sc, 800, 300)
    assert z.max() < 3.0
    blind = replace(sc, ukf=replace(sc.ukf, unknown_input_sd=(0.0, 0.0)))
    assert _gap_rho_z(blind, 800, 300).max() > 4.0
