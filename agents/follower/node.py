"""A follower process: UKF on (rho, phi, alpha) and the feedback-linearising controller, on board.

    python -m agents.follower --id 2 --key-file swarm.key [--connect tcp/HOST:7447]

Step k starts when its RELATIVE_OBSERVATION of step k arrives (the world sends one every step,
flagged invalid when the leader is out of sight, so it is the follower's clock as well). It then
takes its leader's UNICYCLE_COMMAND of step k-1 (the leader's broadcast, one tick late, is what a
real follower has), runs FollowerCore, and publishes its own UNICYCLE_COMMAND k (read by the world
and by its own followers) and RELATIVE_STATE_ESTIMATE k. In lockstep it waits for the leader's
command up to the deadline; in realtime it uses the newest one it has.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from agents import statefile
from agents.follower.core import FollowerCore
from agents.statefile import StateWriter
from agents.shell import RobotNode, agent_main, upper6
from protocol import keys
from protocol.bus import Bus
from protocol.messages import (APPLIED_COMMAND, APPLIED_NOTHING, APPLIED_UNKNOWN, FormationMode, RelativeObservation,
                               RelativeStateEstimate, UnicycleCommand)
from protocol.scenario import Scenario

__all__ = ["FollowerNode", "main"]


class FollowerNode(RobotNode):
    """A follower: its clock is its RELATIVE_OBSERVATION; it also reads its leader's command.

    State: ``obs[k]`` the observation of step k; ``lead[k]`` the leader's command of step k
    (v, w); ``newest_lead_step`` / ``newest_lead_cmd`` the newest leader command seen (the
    zero-order hold in realtime); ``lead_misses`` lockstep deadlines missed in a row;
    ``orphan`` whether the leader-loss failsafe holds this robot; the core (UKF and controller).

    Leader loss: the leader's token vanished, its newest command is older than
    ``failsafe.leader_timeout_s``, or (lockstep) it missed ``failsafe.lost_after_misses``
    deadlines in a row. Then this robot holds (v = w = 0, no spinning), reports FAILSAFE, stops
    waiting for the leader, and resumes when a fresh command of the leader arrives.
    """

    role = "follower"

    def __init__(self, sc: Scenario, bus: Bus, robot_id: int, log: logging.Logger,
                 world_timeout_s: float = 15.0, state_file: str | None = None) -> None:
        super().__init__(sc, bus, robot_id, log, world_timeout_s)
        spec = sc.robot(robot_id)
        self.leader_id = lid = spec.leader_id
        self.inputs_from = frozenset({lid})
        self.core = FollowerCore(sc, robot_id)
        s = sc.bus.swarm
        self.obs_in = bus.inbox(keys.relobs(s, robot_id), maxlen=256, types=(RelativeObservation,))
        self.lead_in = bus.inbox(keys.cmd(s, lid), maxlen=256, types=(UnicycleCommand,))
        self._lead_inboxes = {lid: self.lead_in}  # per leader followed so far (heal)
        # a leader that is itself a follower: its estimate of its own leader, read only when it is
        # lost and we heal around it (the ring decodes on take: an unread sample costs its delivery)
        self._lead_est_in = None
        if sc.robot(lid).role == "follower" and sc.failsafe.orphan_policy == "heal":
            self._lead_est_in = bus.inbox(keys.estimate(s, lid), maxlen=4, types=(RelativeStateEstimate,))
        self._lead_est_of = lid
        self.no_wait_until = 0  # lockstep: after a retarget, the new leader's older commands never come
        self.obs: dict[int, RelativeObservation] = {}
        self.lead: dict[int, tuple[float, float]] = {}
        self.newest_lead_step = -1
        self.newest_lead_cmd = (0.0, 0.0)
        self.lockstep = sc.clock.mode == "lockstep"
        self.wait_s = sc.clock.deadline_s
        fs = sc.failsafe
        dt = sc.clock.dt_s
        self.lead_timeout_steps = max(1, math.ceil(fs.leader_timeout_s / dt - 1e-9))
        self.long_gap_steps = max(2, math.ceil(fs.world_timeout_s / dt - 1e-9))
        self.lost_after_misses = fs.lost_after_misses
        # steps the world goes on applying our last command when we fall silent (see _own_applied)
        self.hold_steps = (fs.lost_after_misses - 1 if self.lockstep
                           else max(1, math.ceil(fs.command_timeout_s / dt - 1e-9)))
        self.lead_misses = 0
        self.orphan = False
        self.newest_obs_step = -1
        # warm restart: the estimate is saved every SAVE_EVERY steps; a restarted process resumes it
        self.state_file = Path(state_file) if state_file else None
        self.saved = self._load_state()
        self._state_writer: StateWriter | None = None
        self._saved_lead_cmd = (0.0, 0.0)
        self._operator_held = False
        self._orphan_snap = None  # (step, s, P) before the leader-loss hold (see step)
        self.lead_applied: dict[int, tuple[int, int, int]] = {}  # obs step -> (leader, applied, its step), unusual ones
        self.history_answered = False  # did the last _fetch_gap get an answer from the leader
        self.lead_odo: dict[int, tuple[int, int]] = {}  # leader's step -> its odometry (applied, step), unusual ones

    def _take(self) -> None:
        rid, lid = self.id, self.leader_id
        for rx in self.obs_in.drain():
            if rx.msg.target_system == rid and self.fresh(rx.msg.step):
                m = rx.msg
                self.obs[m.step] = m
                # the leader's odometry, kept only where it is not "its command of the step before"
                # (so nothing on the usual step): what a gap's prediction must use for it
                if m.leader_applied and not (m.leader_applied == APPLIED_COMMAND and m.leader_applied_step == m.step - 1):
                    self.lead_applied[m.step] = (m.leader_id, m.leader_applied, m.leader_applied_step)
                    if len(self.lead_applied) > 8192:
                        self.lead_applied.pop(next(iter(self.lead_applied)))
                if rx.msg.leader_id != lid and rx.msg.step >= self.newest_obs_step:
                    self._retarget(rx.msg.leader_id, rx.msg.step)
                    lid = self.leader_id
                self.newest_obs_step = max(self.newest_obs_step, rx.msg.step)
        for rx in self.lead_in.drain():
            c = rx.msg
            if c.target_system == lid and math.isfinite(c.v_mps) and math.isfinite(c.w_radps):
                self.lead[c.step] = (c.v_mps, c.w_radps)
                self._note_lead_odometry(c)
                if c.step > self.newest_lead_step:
                    self.newest_lead_step, self.newest_lead_cmd = c.step, (c.v_mps, c.w_radps)
                    self.lead_misses = 0

    def _note_lead_odometry(self, c: UnicycleCommand) -> None:
        """Keep the leader's own odometry (what the world applied to it from c.step - 1 to c.step,
        as its observation said) where it is not "its command of the step before": a follower
        cut off from the world learns from it which of the commands it heard did not move its
        leader (the world had stopped it: a partition that ended earlier for the leader)."""
        if c.applied and not (c.applied == APPLIED_COMMAND and c.applied_step == c.step - 1):
            self.lead_odo[c.step] = (c.applied, c.applied_step)
            if len(self.lead_odo) > 8192:
                self.lead_odo.pop(next(iter(self.lead_odo)))

    def next_step(self, timeout: float) -> int | None:
        """The oldest step whose observation has arrived (waiting up to `timeout`), or None."""
        self._take()
        if not self.obs:
            self.obs_in.wait(timeout)
            self._take()
        if not self.obs:
            return None
        # The newest: older steps are stale. In lockstep the world sends step k + 1 only once it has
        # every awaited command of k, so more than one is pending only when it went on without
        # this robot (a restart, a hang): commands for those steps would never be applied.
        return max(self.obs)

    def _await_leader(self, k: int) -> None:
        """Lockstep: wait up to the deadline for the leader's command of step k - 1."""
        start = time.monotonic()
        deadline = start + self.wait_s
        asked = False
        # (a leader already past k - 1 skipped it: the world went on without it, nothing to wait for)
        while (k - 1) not in self.lead and self.newest_lead_step < k - 1:
            if not asked and time.monotonic() - start > self.ASK_AFTER_S:
                # lost on the way (a lossy link)? its history has it if it was sent: ask once
                asked = True
                if self._fetch_gap(k - 1, k, quiet=True):
                    break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.missed += 1
                self.lead_misses += 1
                self.log.warning("step %d: leader %d's command late (%d in a row)", k, self.leader_id,
                                 self.lead_misses)
                return
            self.lead_in.wait(min(remaining, self.ASK_AFTER_S) if not asked else remaining)
            self._take()

    def _retarget(self, new_leader: int, k: int) -> None:
        """The world's sensor now reports ``new_leader`` (the heal failsafe, or back to our own
        leader): follow it at the set point of the robot whose place we take, i.e. of the robot
        just below ``new_leader`` on the chain from us to it (our own set point for our leader)."""
        sc = self.sc
        chain, r = [self.id], sc.robot(self.id).leader_id
        while r != new_leader and sc.robot(r).role == "follower":
            chain.append(r)
            r = sc.robot(r).leader_id
        if r != new_leader:
            self.log.error("sensor reports robot %d, which is not above robot %d: ignored", new_leader, self.id)
            return
        place = sc.robot(chain[-1])
        # moving up from our current leader: the robots between it and the new leader
        up = chain[chain.index(self.leader_id):] if self.leader_id in chain else None
        self.log.warning("failsafe (heal): following %s at robot %d's set point (rho %.2f m, phi %.2f rad)",
                         keys.role_name(new_leader), place.id, place.rho_des_m, place.phi_des_rad)
        self.leader_id = new_leader
        self._orphan_snap = None  # an estimate relative to the old leader
        via = None if up is None else tuple(self._hop(r) for r in up)
        self.core.retarget(place.rho_des_m, place.phi_des_rad, via)
        ib = self._lead_inboxes.get(new_leader)
        if ib is None:
            ib = self._lead_inboxes[new_leader] = self.bus.inbox(keys.cmd(self.swarm, new_leader), maxlen=256,
                                                                types=(UnicycleCommand,))
        ib.drain()
        self.lead_in = ib
        self.lead.clear()
        self.lead_odo.clear()
        # the new leader's command is not known yet: (0, 0) stands in until it arrives
        self.newest_lead_step, self.newest_lead_cmd = k - 1, (0.0, 0.0)
        self.lead_misses = 0
        self.no_wait_until = k + 2

    def _hop(self, r: int) -> tuple[float, ...]:
        """Robot ``r``'s place relative to its leader for the heal's range guess: its last estimate
        (rho, phi, alpha) when we read it (it was our leader), else its set point (rho, phi)."""
        spec = self.sc.robot(r)
        if self._lead_est_in is not None and r == self._lead_est_of:
            newest = None
            for rx in self._lead_est_in.drain():
                m = rx.msg
                if m.leader_id == spec.leader_id and (newest is None or m.step > newest.step):
                    newest = m
            if newest is not None and all(map(math.isfinite, (newest.rho_m, newest.phi_rad, newest.alpha_rad))):
                self.log.info("heal: robot %d's last estimate (step %d): rho %.2f m, phi %.2f rad", r, newest.step,
                              newest.rho_m, newest.phi_rad)
                return (newest.rho_m, newest.phi_rad, newest.alpha_rad)
        return (spec.rho_des_m, spec.phi_des_rad)

    SAVE_EVERY = 10

    def _state_id(self) -> dict:
        sc = self.sc
        return {"scenario": sc.name, "seed": sc.seed, "swarm": sc.bus.swarm, "robot": self.id}

    def _load_state(self) -> dict | None:
        """The saved estimate of this robot in this run, if any (a restarted process)."""
        if self.state_file is None:
            return None
        try:
            st = statefile.load(self.state_file)
            if st is None:
                return None
            if {k: st.get(k) for k in self._state_id()} != self._state_id():
                self.log.warning("state file %s is another run's or robot's: cold start", self.state_file)
                return None
            st["s"], st["P"] = np.array(st["s"], float).reshape(3), np.array(st["P"], float).reshape(3, 3)
            return st
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.log.warning("state file %s unreadable (%s): cold start", self.state_file, e)
            return None

    def _save_state(self, k: int, out) -> None:
        st = dict(self._state_id(), step=k, leader_id=self.leader_id, s=out.s.tolist(), P=out.P.tolist(),
                  lead_cmd=list(self.newest_lead_cmd))
        try:
            if self._state_writer is None:
                self._state_writer = StateWriter(self.state_file)
            self._state_writer.save(st)  # in place, torn-write safe (agents/statefile.py): 2 us, not 2 ms
        except (OSError, ValueError) as e:
            self.log.warning("cannot save state to %s: %s", self.state_file, e)
            self.state_file = None

    def _resume(self, k: int) -> int | None:
        """A restarted process's first step: resume the saved estimate; returns its step (None: none)."""
        st, self.saved = self.saved, None
        if st is None or not 0 <= st["step"] < k or st.get("leader_id") != self.leader_id:
            return None
        self.core.resume(st["step"], st["s"], st["P"])
        self._saved_lead_cmd = tuple(st["lead_cmd"])
        self.log.warning("warm restart: resuming the estimate of step %d (rho %.2f m) at step %d", st["step"],
                         st["s"][0], k)
        self._recover(k)
        return int(st["step"])

    HISTORY_TIMEOUT_S = 0.2
    HISTORY_RETRY_S = 1.0
    ASK_AFTER_S = 0.03  # lockstep: a leader command this late is asked for again (its history)

    def _fetch_gap(self, start: int, k: int, quiet: bool = False) -> int:
        """Ask the leader for its commands of steps [start, k - 1) (its cmd_history queryable) and
        add the ones we missed; returns how many. 0 when the leader is gone or does not answer."""
        lid = self.leader_id
        self.history_answered = False
        if lid in self.gone:
            return 0
        try:
            # after a gap (not quiet) a just-started session may not have the route to the leader's
            # queryable yet: retry for a while; the robot is stopped by the world meanwhile
            got = self.bus.fetch_frames(keys.cmd_history(self.swarm, lid), self.HISTORY_TIMEOUT_S,
                                        types=(UnicycleCommand,),
                                        retry_until_s=None if quiet else self.HISTORY_RETRY_S)
        except TimeoutError:
            if quiet:
                return 0
            self.log.warning("leader %d's command history did not answer within %.1f s: predicting the gap "
                             "without it", lid, self.HISTORY_RETRY_S)
            return 0
        self.history_answered = True
        n = 0
        for rx in got:
            c = rx.msg
            if c.target_system != lid or not start <= c.step < k or not (math.isfinite(c.v_mps)
                                                                          and math.isfinite(c.w_radps)):
                continue
            n += c.step not in self.lead
            self.lead[c.step] = (c.v_mps, c.w_radps)
            self._note_lead_odometry(c)
            if c.step > self.newest_lead_step:
                self.newest_lead_step, self.newest_lead_cmd = c.step, (c.v_mps, c.w_radps)
                self.lead_misses = 0
        return n

    def _gap_inputs(self, gap_from: int, k: int, restarted: bool):
        """``gap_leader_cmds`` for a prediction from ``gap_from`` to ``k``: the leader's commands
        as heard, the missing ones fetched from its history; (0, 0) where its history says it sent
        none (stopped by the world, or cut off with us); None (unknown: its last command stands
        in and the filter's covariance grows) where it did not answer."""
        heard = sum(1 for j in self.lead if gap_from <= j < k - 1)
        fetched = self._fetch_gap(gap_from, k)
        if restarted and self.newest_lead_step < k - 1:
            # the leader's newest command stands in for k - 1 (the saved one without a history),
            # and the commands sent before we subscribed are not waited for
            held = self.newest_lead_cmd if fetched else self._saved_lead_cmd
            self.newest_lead_step, self.newest_lead_cmd = k - 1, held
            self.no_wait_until = k + 2
        lead, la, lo, lid = dict(self.lead), dict(self.lead_applied), dict(self.lead_odo), self.leader_id
        answered = self.history_answered
        self.log.warning("no input for %d steps (%d -> %d): predicting across the gap with the leader's commands "
                         "(%d heard, %d from its history, %d %s)", k - gap_from, gap_from, k, heard, fetched,
                         max(0, k - 1 - gap_from - heard - fetched),
                         "not sent" if answered else "unknown: the estimate's covariance grows for them")
        if restarted and not fetched:
            # the leader drove on at some command we do not know: its last one stands in, and the
            # filter's covariance grows for it (FollowerCore.step, ukf.unknown_input_sd)
            return lambda j: None

        def u1(j: int) -> tuple[float, float] | None:
            # what the world did with the leader from j to j + 1 (our observation of j + 1 says
            # when it was not its command of j: stopped, or an older one held)
            a = la.get(j + 1)
            if a is not None and a[0] == lid:
                if a[1] == APPLIED_NOTHING:
                    return (0.0, 0.0)
                c = lead.get(a[2])
                if c is not None:
                    return c
            b = lo.get(j + 1)  # else the leader's own odometry, in its command of j + 1
            if b is not None:
                if b[0] == APPLIED_NOTHING:
                    return (0.0, 0.0)
                c = lead.get(b[1])
                if c is not None:
                    return c
            c = lead.get(j)
            if c is not None:
                return c
            # not heard: its history says it sent nothing (stopped by the world), or it did not
            # answer and the command is unknown
            return (0.0, 0.0) if answered else None

        return u1

    def _own_applied(self, k: int, previous: int, gap_from: int | None):
        """``own_cmds`` for the core: what the world applied to us from j to j + 1, by the
        observation of step j + 1 (its odometry). None (the core's last command stands in) on the
        usual step: one step on, and the world applied our command of the step before."""
        o = self.obs.get(k)
        if gap_from is None and k - previous == 1 and (
                o is None or o.applied == APPLIED_UNKNOWN or (o.applied == APPLIED_COMMAND and o.applied_step == k - 1)):
            return None
        obs, sent = dict(self.obs), self.sent
        # where no observation says (its ring overflowed in a long hang): the world's rule. It holds
        # our last command until it is command_timeout_s old (realtime) or for the deadlines before
        # it declares us lost (lockstep), then stops us
        last = sent.get(previous) if previous >= 0 and gap_from == previous else None
        held_until = previous + (self.hold_steps if last is not None else 0)

        def own(j: int) -> tuple[float, float] | None:
            oj = obs.get(j + 1)
            if oj is None or oj.applied == APPLIED_UNKNOWN:
                if last is not None and gap_from is not None:
                    return last if j <= held_until else (0.0, 0.0)
                return None
            if oj.applied == APPLIED_NOTHING:
                return (0.0, 0.0)
            return sent.get(oj.applied_step)

        return own

    def _recover(self, k: int) -> None:
        fs = self.sc.failsafe
        if not self.core.recovering:
            self.log.info("recovering at step %d: range gain %.2f 1/s until within %.2f m of the set point", k,
                          fs.recover_k1, fs.recover_within_m)
        self.core.recover()

    def leader_lost(self, k: int) -> str | None:
        """Why the leader counts as lost at step ``k`` (None: it is not)."""
        if k == 0:
            return None
        lid = self.leader_id
        if lid in self.gone:
            return f"leader {lid}'s liveliness token vanished"
        if self.lead_misses >= self.lost_after_misses:
            return f"leader {lid} missed {self.lead_misses} deadlines in a row"
        age = k - 1 - self.newest_lead_step
        if age > self.lead_timeout_steps:
            return f"leader {lid}'s newest command is {age} steps old"
        return None

    def step(self, k: int, previous: int) -> None:
        self._take()
        # A gap to predict across: a warm restart's saved step, or the last step before a long gap
        # (a hang, a partition: the world stopped this robot once its commands were older than
        # command_timeout_s, and the leader drove on). Bearing-only range is unobservable while the
        # formation drives straight, so the filter must know what happened in the gap rather than
        # start again: its own motion as the world applied it (the observations' `applied`; (0, 0)
        # where not said), the leader's commands as it sent them (its history; else as heard, and
        # (0, 0) where none was heard: stopped by the world, or cut off with us).
        gap_from = self._resume(k) if self.saved is not None else None
        restarted = gap_from is not None
        if gap_from is None and previous >= 0 and k - previous > self.long_gap_steps:
            gap_from = previous
            self.core.hold()
            self._recover(k)
        gap_u1 = self._gap_inputs(gap_from, k, restarted) if gap_from is not None else None
        lost = self.leader_lost(k)
        if not lost and self.lockstep and k >= self.no_wait_until and k > 0 and (k - 1) not in self.lead:
            self._await_leader(k)
            lost = self.leader_lost(k)
        if lost and not self.orphan:
            self.log.warning("failsafe: %s at step %d: HOLD", lost, k)
            # while held, the leader's motion is not known (it may only be late): keep the estimate of
            # the last step before, to predict the held span again once its commands are known
            ukf = self.core.ukf
            self._orphan_snap = ((previous, ukf.x.copy(), ukf.P.copy()), self.leader_id) \
                if ukf is not None and previous >= 0 else None
        elif not lost and self.orphan:
            self.log.warning("failsafe cleared: leader %d's commands again at step %d: resuming", self.leader_id, k)
            snap, self._orphan_snap = self._orphan_snap, None
            # (not across a heal: the kept estimate is relative to the leader it had then)
            snap = snap[0] if snap is not None and snap[1] == self.leader_id and self.core.ukf is not None else None
            if snap is not None and gap_from is None and snap[0] < k - 1:
                # predict the held span again with the leader's commands as now heard (or from its
                # history) and our own (0, 0): the prediction made while held took it as stopped
                self.core.resume(*snap)
                gap_u1 = self._gap_inputs(snap[0], k, False)
            self._recover(k)
        self.orphan = lost is not None
        if self.orphan:
            self.mode = FormationMode.FAILSAFE
        # the leader's command of k - 1 (held: the newest; lost: stopped, as the world stops it)
        u1 = (0.0, 0.0) if k == 0 or self.orphan else self.lead.get(k - 1, self.newest_lead_cmd)
        o = self.obs.get(k)
        la = self.lead_applied.get(k)
        if la is not None and la[0] == self.leader_id and not self.orphan and k > 0:
            # this step's observation says the world did not apply the leader's command of k - 1
            # (it had stopped the leader, or held an older command): predict with what it did
            if la[1] == APPLIED_NOTHING:
                u1 = (0.0, 0.0)
            elif la[1] == APPLIED_COMMAND and la[2] in self.lead:
                u1 = self.lead[la[2]]
        recovering = self.core.recovering
        own = self._own_applied(k, previous, gap_from)
        hold = self.orphan or self.operator_hold  # the operator's hold: (0, 0), the leader's u1 as heard
        if self._operator_held and not self.operator_hold:
            self._recover(k)  # resumed by the operator: its leader drove on meanwhile
        self._operator_held = self.operator_hold
        if o is None:
            out = self.core.step(k, float("nan"), float("nan"), False, u1, hold=hold, gap_leader_cmds=gap_u1,
                                 own_cmds=own)
        else:
            out = self.core.step(k, o.phi_rad, o.alpha_rad, bool(o.valid), u1, hold=hold,
                                 gap_leader_cmds=gap_u1, own_cmds=own)
        for old in [j for j in self.obs if j <= k]:
            del self.obs[old]
        for old in [j for j in self.lead if j < k - 1]:
            del self.lead[old]
        if recovering and not self.core.recovering:
            self.log.info("recovered: range estimate within %.2f m of the set point for %.2f s at step %d",
                          self.sc.failsafe.recover_within_m, self.sc.failsafe.recover_dwell_s, k)
        v, w = out.command
        self.send_cmd(k, float(v), float(w), (o.applied, o.applied_step) if o is not None else (0, 0))
        if self.state_file is not None and k % self.SAVE_EVERY == 0:
            self._save_state(k, out)
        if k % self.est_every == 0 and self.pub_est.wanted():  # else not even the message is built
            x = out.s.tolist()
            self.pub_est.put(RelativeStateEstimate(k, self.leader_id, x[0], x[1], x[2], upper6(out.P)))


def main(argv: list[str] | None = None) -> int:
    return agent_main(FollowerNode, "Follower robot: UKF on (rho, phi, alpha) and input-output feedback-linearising control.", __doc__, argv)
