"""The world process: serves the scenario, owns the clock, integrates the truth, publishes sensing.

    python -m world --scenario paper_2lm --key-file swarm.key [--clock lockstep|realtime]

Each step k it publishes, in this order: LANDMARK_BEARING per landmark to the leader (every
landmark, flagged invalid when unseen), RELATIVE_OBSERVATION to each follower (every step, flagged
invalid when the leader is unseen), FORMATION_TICK k, then the truth: one TRUE_POSES per group of up
to 10 robots (scenario order) on the truth key of the group's first robot, read only by the recorder
and the report. A robot's step starts when its own sensing of the step has arrived;
tick and truth are sent only while someone subscribes to them. Then it collects every live robot's
UNICYCLE_COMMAND for step k:

- lockstep: waits for each live robot's command of step k until the scenario's deadline; a miss is
  counted and that robot's last command is held; when every robot is lost or gone, the clock
  waits at that step (up to NOBODY_WAIT_S, once per such episode) for one to answer;
- realtime: sleeps to the next wall-clock tick and uses the newest command of each robot
  (zero-order hold); a command older than step k at that moment is counted stale.

A robot whose liveliness token vanishes is no longer waited for and is stopped (v = w = 0): the
world's failsafe for a dead controller. In lockstep with a recorder expected (--wait-for 251), the
clock also holds while the recorder's log is more than --recorder-window steps behind (its 10 Hz
AGENT_STATUS says the newest tick it wrote), so that a recorder at a lower priority never
overflows; a vanished recorder is not waited for.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

from protocol import keys
from protocol.bus import RAW_RING_FRAMES
from protocol.cli import (
    StopRequested,
    add_common_args,
    agent_status,
    die,
    install_link_faults,
    install_stop_handlers,
    open_bus,
    resolve_scenario,
    setup_logging,
    signing_key,
)
from protocol.messages import (
    APPLIED_COMMAND,
    APPLIED_NOTHING,
    AgentStatus,
    FaultAction,
    FaultEvent,
    FaultPhase,
    FaultTarget,
    FormationMode,
    Heartbeat,
    LandmarkBearing,
    RelativeObservation,
    Tick,
    TRUE_POSES_MAX,
    TruePoses,
    UnicycleCommand,
)
from protocol.scenario import Scenario, ScenarioError, to_msgpack
from protocol.signing import unix_ns_from_10us
from world.core import WorldCore
from world.watchdog import Watchdog

log = logging.getLogger("world")

DESCRIPTION = __doc__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m world",
        description="World process: true kinematics, sensor noise, the clock. Serves the scenario on the bus.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=DESCRIPTION,
    )
    p.add_argument("--scenario", default="paper_2lm", help="shipped scenario name or TOML file (default paper_2lm)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="override the scenario's clock mode")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration (s)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--deadline", type=float, metavar="S", help="lockstep: command deadline per step (s)")
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for every robot to come alive before failing (default 120 s)")
    p.add_argument("--wait-for", type=int, action="append", default=[], metavar="SYSID",
                   help="also wait for this process to be alive before starting (e.g. 251, the recorder)")
    p.add_argument("--settle", type=float, metavar="S",
                   help="after everyone is alive, wait this long before step 0 (default 0.5 s as a Zenoh peer, "
                        "whose peers link to each other by gossip after they are seen; 0 as a client of a router)")
    p.add_argument("--recorder-window", type=int, default=None, metavar="STEPS",
                   help="lockstep with --wait-for 251: hold the clock while the recorder's log is more than "
                        "this many steps behind (its AGENT_STATUS, 10 Hz, says the newest tick it wrote), so a "
                        "recorder that runs at a lower priority never overflows its ring and loses at most this "
                        "much if killed (default: 500 steps, fewer if that would be more than half the recorder's "
                        "131,072-frame ring; 0: never wait). Realtime never waits for the recorder")
    p.add_argument("--summary", metavar="FILE", help="write the run's clock and link figures to FILE as JSON")
    p.add_argument("--linger", type=float, default=0.5, metavar="S",
                   help="keep serving after the last step so everyone sees STOPPED (default 0.5 s)")
    add_common_args(p)
    return p


def effective_scenario(args: argparse.Namespace) -> Scenario:
    sc = resolve_scenario(args.scenario)
    assert sc is not None
    try:
        return sc.with_overrides(duration_s=args.duration, clock=args.clock, seed=args.seed, deadline_s=args.deadline)
    except ScenarioError as e:
        die(str(e))


UNVERIFIED_GRACE_S = 3.0
"""How long the world waits, at the start, for a signed frame from a process whose token is up
(heartbeats come every second) before it starts without it."""


def frames_per_step(sc: Scenario) -> int:
    """Frames the bus carries per step of ``sc`` (what a recorder logs): bearings, observations,
    tick, truth, and every robot's command and estimate."""
    n = len(sc.robots)
    return (len(sc.landmarks) * sum(1 for r in sc.robots if r.role == "leader") + len(sc.followers) + 1
            + -(-n // TRUE_POSES_MAX) + 2 * n)


def default_recorder_window(sc: Scenario) -> int:
    """500 steps, or fewer so that the recorder's backlog stays under half its ring."""
    return max(1, min(500, (RAW_RING_FRAMES // 2) // frames_per_step(sc)))


class WorldNode:
    def __init__(self, sc: Scenario, bus, wait_for: list[int], start_timeout_s: float, settle_s: float = 0.0,
                 recorder_window: int = 0) -> None:
        self.settle_s = settle_s
        self.sc = sc
        self.bus = bus
        self.core = WorldCore(sc)
        self.swarm = sc.bus.swarm
        self.robot_ids = list(self.core.ids)
        self.wait_for = wait_for
        self.start_timeout_s = start_timeout_s
        s = self.swarm
        self.payload = to_msgpack(sc)
        bus.serve_bytes(keys.scenario(s), lambda: self.payload)
        self.cmd_sub = bus.inbox(keys.all_of_topic(s, keys.TOPIC_CMD), maxlen=4096, types=(UnicycleCommand,))
        self.alive_sub = bus.watch_alive(keys.all_alive(s))
        # a process is admitted on its token AND a correctly signed frame (watchdog.py)
        self.hb_sub = bus.subscribe(keys.all_of_topic(s, keys.TOPIC_HEARTBEAT), maxlen=256, types=(Heartbeat,))
        # lockstep: a robot the fault plan starts again is waited for (see _await_restarted)
        self.fault_sub = (bus.subscribe(keys.fault(s), maxlen=64, types=(FaultEvent,))
                          if sc.clock.mode == "lockstep" else None)
        self._restarting: dict[int, float] = {}  # robot -> wall deadline of the wait
        self._nobody_waited = False  # lockstep: waited once for anyone since every robot was lost
        fs = sc.failsafe
        self.watch = Watchdog(tuple(self.robot_ids), fs.lost_after_misses,
                              max(1, math.ceil(fs.command_timeout_s / sc.clock.dt_s - 1e-9)))
        self.step_k = -1  # the step being collected (for the log)
        self.heal = fs.orphan_policy == "heal"
        self.fault_clock = None  # a SimClock when link faults apply to the world (fed every step)
        self.stalls = 0
        self.failsafe_events: list[dict] = []
        # tick and truth only when someone listens (a recorder, a leader without landmarks, a test):
        # the robots' clock is their own sensing. Always when a recorder is expected (--wait-for
        # 251, as the launcher says): Zenoh's matching status can lag its first frames.
        lean = keys.RECORDER_ID not in wait_for
        self.pub_tick = bus.publisher(keys.tick(s), only_if_heard=lean)
        # truth: one TRUE_POSES frame per group of up to 10 robots (scenario order), on the key of
        # the group's first robot
        order = [r.id for r in sc.robots]
        groups = [tuple(order[i:i + TRUE_POSES_MAX]) for i in range(0, len(order), TRUE_POSES_MAX)]
        self.pub_truth = [(g, bus.publisher(keys.truth(s, g[0]), express=False, only_if_heard=lean)) for g in groups]
        self.pub_bearing = {r.id: bus.publisher(keys.bearing(s, r.id), express=False) for r in sc.robots if r.role == "leader"}
        self.pub_relobs = {r.id: bus.publisher(keys.relobs(s, r.id), express=False) for r in sc.followers}
        self.pub_status = bus.publisher(keys.status(s, keys.WORLD_ID))
        self.mode = FormationMode.WAITING
        self.held: dict[int, tuple[float, float]] = {r: (0.0, 0.0) for r in self.robot_ids}
        self.cmd_step: dict[int, int] = {r: -1 for r in self.robot_ids}
        # what each robot got from the previous step to this one (its odometry, in its observation)
        self.applied: dict[int, tuple[int, int]] = {r: (APPLIED_NOTHING, 0) for r in self.robot_ids}
        self.missed = 0
        self.stale = 0
        self.recovered_cmds = 0  # lockstep: commands taken from a robot's history (lost on the way)
        self.late_ticks = 0
        self.latency_ns: list[int] = []
        self._tick_ns: dict[int, int] = {}  # when tick k was sent (wall clock, ns), the last 64 steps
        # Flow control towards the recorder (lockstep only): its AGENT_STATUS.last_step is the newest
        # tick it has written; the clock waits while step k is more than the window ahead of it.
        self.recorder_window = recorder_window if (keys.RECORDER_ID in wait_for and sc.clock.mode == "lockstep") else 0
        self.recorder_step = -1
        self.recorder_wait_s = 0.0
        self.nobody_wait_s = 0.0  # lockstep: wall time the clock waited with every robot lost
        self.recorder_waits = 0
        self._rec_status = (bus.subscribe(keys.status(s, keys.RECORDER_ID), maxlen=64, types=(AgentStatus,))
                            if self.recorder_window > 0 else None)
        self.hb = bus.start_heartbeat(keys.heartbeat(s, keys.WORLD_ID), self._heartbeat)
        self.token = bus.alive(keys.alive(s, keys.WORLD_ID))

    def _heartbeat(self) -> Heartbeat:
        return Heartbeat.ground(onboard=True)

    # ---- liveliness and admission (world/watchdog.py) ------------------------------------------
    @property
    def alive(self) -> set[int]:
        """The admitted processes: token up and a correctly signed frame seen."""
        return self.watch.admitted

    def _events(self, events: list) -> None:
        for ev in events:
            name = keys.role_name(ev.sysid)
            self.failsafe_events.append({"kind": ev.kind, "sysid": ev.sysid, "step": ev.step, "detail": ev.detail})
            if ev.kind == "admitted":
                log.info("sees %s alive (now: %s)", name, keys.role_names(self.alive))
            elif ev.kind == "back":
                log.warning("failsafe cleared: %s is back at step %d: %s", name, ev.step, ev.detail)
            else:
                what = {"gone": "is gone", "lost": "is lost", "stopped": "is stopped"}[ev.kind]
                log.warning("failsafe: %s %s at step %d (%s): v = w = 0%s", name, what, ev.step, ev.detail,
                            "" if ev.kind == "gone" else ", not waited for" if self.sc.clock.mode == "lockstep" else "")
            if ev.kind in ("gone", "lost", "stopped") and ev.sysid in self.held:
                self.held[ev.sysid] = (0.0, 0.0)  # a robot without a working controller stops
        if events and self.heal and self.mode == FormationMode.OK:
            self._heal()

    def _heal(self) -> None:
        """orphan_policy = "heal": point each follower's sensor at its nearest ancestor that still
        moves (its own leader when that one does), so an orphan can follow its lost leader's leader."""
        for f in self.sc.followers:
            target = f.leader_id
            while not self.watch.moving(target) and self.sc.robot(target).role == "follower":
                target = self.sc.robot(target).leader_id
            if not self.watch.moving(target):
                target = f.leader_id  # nobody above it moves: nothing to heal towards
            if target != self.core.sensed_leader(f.id):
                self.core.retarget(f.id, target)
                log.warning("failsafe (heal): robot %d's sensor now tracks %s%s", f.id, keys.role_name(target),
                            "" if target == f.leader_id else f" (its leader {f.leader_id} is lost)")
                self.failsafe_events.append({"kind": "retarget", "sysid": f.id, "step": self.step_k,
                                             "detail": f"leader {target}"})

    def _poll_alive(self) -> None:
        # polled on every wake-up of the step loop: skip the locks when nothing happened
        if self.alive_sub.ready():
            for ev in self.alive_sub.drain():
                if ev.sysid is not None:
                    self._events(self.watch.token(ev.sysid, ev.alive, self.step_k))
        if self.hb_sub.ready():
            for rx in self.hb_sub.drain():
                self._events(self.watch.verify(rx.header.sysid, self.step_k))

    RESTART_WAIT_S = 15.0

    def _await_restarted(self, k: int) -> None:
        """Lockstep: when the launcher says it starts a robot again (a FAULT_EVENT restart or
        misconfigure, phase end), wait up to RESTART_WAIT_S for that robot to be admitted before
        the next step: simulated time does not pass while a process starts (in realtime it does,
        as on a real robot), so a planned restart lasts its duration_s in either clock."""
        if self.fault_sub is None:
            return
        if self.fault_sub.ready():
            for rx in self.fault_sub.drain():
                e = rx.msg
                if (e.phase == FaultPhase.END and e.target_kind == FaultTarget.ROBOT and e.target_system in self.held
                        and e.action in (FaultAction.RESTART, FaultAction.MISCONFIGURE)):
                    self._restarting[e.target_system] = time.monotonic() + self.RESTART_WAIT_S
                    log.info("robot %d is started again by the fault plan: step %d waits for it (up to %.0f s)",
                             e.target_system, k, self.RESTART_WAIT_S)
        t0 = time.monotonic()
        while self._restarting:
            self._poll_alive()
            now = time.monotonic()
            for r, until in list(self._restarting.items()):
                if r in self.watch.admitted:
                    del self._restarting[r]
                    log.info("robot %d is back after %.2f s: stepping on at step %d", r, now - t0, k)
                elif now > until:
                    del self._restarting[r]
                    log.warning("robot %d, started again by the fault plan, is not back within %.0f s: stepping on "
                                "without it at step %d", r, self.RESTART_WAIT_S, k)
            if self._restarting:
                self.alive_sub.wait(0.02)
                self.hb_sub.wait(0.02)

    def wait_for_everyone(self) -> None:
        need = set(self.robot_ids) | set(self.wait_for)
        deadline = time.monotonic() + self.start_timeout_s
        last_log = 0.0
        first_unverified: dict[int, float] = {}
        while True:
            self._poll_alive()
            missing = need - self.alive
            if not missing:
                return
            now = time.monotonic()
            unverified = self.watch.unverified() & missing
            for u in unverified:
                first_unverified.setdefault(u, now)
            if unverified == missing and all(now - first_unverified[u] > UNVERIFIED_GRACE_S for u in unverified):
                # everyone else is here; these have a token but none of their frames verifies
                log.warning("starting without %s: alive (token) for %.0f s but no correctly signed frame from it "
                            "(a wrong key, --no-signing, or its host's clock over 60 s behind? its rejected frames are "
                            "logged by sender); it is admitted if a signed frame comes", keys.role_names(unverified), UNVERIFIED_GRACE_S)
                return
            if now > deadline:
                die(f"start timeout: {keys.role_names(missing)} never came alive within {self.start_timeout_s:.0f} s",
                    code=4)
            if now - last_log > 5.0:
                log.info("waiting for %s", keys.role_names(missing))
                last_log = now
            self.alive_sub.wait(0.1)

    # ---- the recorder's pace (lockstep) --------------------------------------------------------
    def _recorder_progress(self) -> None:
        sub = self._rec_status
        if sub is not None and sub.ready():
            for rx in sub.drain():
                if rx.msg.last_step > self.recorder_step:
                    self.recorder_step = rx.msg.last_step

    def _pace_recorder(self, k: int) -> None:
        """Hold step k while the recorder's log is more than the window behind (lockstep with a
        recorder). Stops holding if the recorder is gone: logging must never stop the run."""
        if self.recorder_window <= 0 or k - self.recorder_step <= self.recorder_window:
            return
        self._recorder_progress()
        if k - self.recorder_step <= self.recorder_window:
            return
        t0 = time.monotonic()
        self.recorder_waits += 1
        if self.recorder_waits == 1:
            log.info("step %d: the recorder's log is at step %d, more than %d behind: holding the clock until it "
                     "catches up (--recorder-window)", k, self.recorder_step, self.recorder_window)
        while k - self.recorder_step > self.recorder_window:
            self._poll_alive()
            if keys.RECORDER_ID not in self.alive:
                log.warning("the recorder is gone: no longer waiting for its log")
                self.recorder_window = 0
                break
            self._rec_status.wait(0.1)  # type: ignore[union-attr]
            self._recorder_progress()
        self.recorder_wait_s += time.monotonic() - t0

    # ---- commands ------------------------------------------------------------------------------
    def _take_commands(self, k: int) -> None:
        for rx in self.cmd_sub.drain():
            self._take_command(rx, k)

    def _take_command(self, rx, k: int) -> None:
        c = rx.msg
        rid = rx.header.sysid
        if rid not in self.held or c.target_system != rid:
            return
        if c.step < self.cmd_step[rid]:
            return  # older than what we hold
        if not (math.isfinite(c.v_mps) and math.isfinite(c.w_radps)):
            return
        self._events(self.watch.command(rid, c.step, k))
        if not self.watch.moving(rid):
            return  # lost, or not yet admitted: stopped until it is back
        self.held[rid] = (c.v_mps, c.w_radps)
        self.cmd_step[rid] = c.step
        t_tick = self._tick_ns.get(c.step)
        if t_tick is not None:  # late ones too (realtime: taken at a later tick)
            # when the command was sent (its signing timestamp; the receive time if unsigned)
            ts = rx.header.timestamp_10us
            sent = unix_ns_from_10us(ts) if ts is not None else rx.recv_ns
            self.latency_ns.append(sent - t_tick)

    ASK_AFTER_S = 0.03  # lockstep: a command this late is asked for again (the robot's history)
    HISTORY_TIMEOUT_S = 0.1

    def _ask_history(self, rids: list[int], k: int) -> None:
        """Lockstep: the commands of step ``k`` not here yet may have been lost on the way (a lossy
        link): take them from each robot's command history, if it sent them."""
        for r in rids:
            try:
                got = self.bus.fetch_frames(keys.cmd_history(self.sc.bus.swarm, r), self.HISTORY_TIMEOUT_S,
                                            types=(UnicycleCommand,))
            except TimeoutError:
                continue  # hung or gone: the deadline decides
            for rx in got:
                if rx.msg.step == k:
                    self._take_command(rx, k)
                    self.recovered_cmds += 1

    def _collect_lockstep(self, k: int) -> None:
        start = time.monotonic()
        deadline = start + self.sc.clock.deadline_s
        asked = False
        while True:
            self._take_commands(k)
            self._poll_alive()
            waiting = [r for r in self.robot_ids if self.watch.awaited(r) and self.cmd_step[r] < k]
            if not waiting:
                return
            if not asked and time.monotonic() - start > self.ASK_AFTER_S:
                asked = True
                self._ask_history(waiting, k)
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.missed += len(waiting)
                log.warning("step %d: no command from %s within %.3f s (holding last)", k, keys.role_names(waiting),
                            self.sc.clock.deadline_s)
                self._events(self.watch.deadline_missed(waiting, k))
                return
            # drained above, so each missing command adds one item: sleep until that many arrived
            self.cmd_sub.wait(min(remaining, 0.05 if asked else self.ASK_AFTER_S), min_items=len(waiting))

    NOBODY_WAIT_S = 10.0
    """Lockstep: how long the clock waits at a step where every robot is lost or gone (under the
    robots' 15 s world timeout, so that a robot back from a stall still finds the world)."""

    def _await_anyone(self, k: int) -> None:
        """Lockstep: when every robot is lost or gone (a host whose link stalled or was cut, a
        machine that froze the robots), the clock waits at step k, up to NOBODY_WAIT_S, for one of
        them to answer. Simulated time would otherwise run on at full speed with nobody in it, and
        the robots, back a moment later, would find the run over. Once per such episode: if nobody
        comes back, the world steps on (and does not wait again until a robot was back)."""
        if any(self.watch.awaited(r) for r in self.robot_ids):
            self._nobody_waited = False
            return
        if self._nobody_waited:
            return
        self._nobody_waited = True
        t0 = time.monotonic()
        log.warning("step %d: every robot is lost or gone; the clock waits for one to answer (up to %.0f s)", k,
                    self.NOBODY_WAIT_S)
        while time.monotonic() - t0 < self.NOBODY_WAIT_S:
            self._take_commands(k)
            self._poll_alive()
            back = [r for r in self.robot_ids if self.watch.awaited(r)]
            if back:
                log.info("step %d: %s back after %.2f s: stepping on", k, keys.role_names(back), time.monotonic() - t0)
                self.nobody_wait_s += time.monotonic() - t0
                return
            self.cmd_sub.wait(0.05)
        self.nobody_wait_s += time.monotonic() - t0
        log.warning("step %d: no robot back within %.0f s: stepping on without any", k, self.NOBODY_WAIT_S)

    def _collect_realtime(self, k: int, t_next: float) -> None:
        # Sleep to the next tick, then take the newest command of each robot: waking for every
        # command would only spend the robots' CPU in the busiest part of the step.
        remaining = t_next - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        self._take_commands(k)
        self._poll_alive()
        self.stale += sum(1 for r in self.robot_ids if self.watch.moving(r) and self.cmd_step[r] < k)
        self._events(self.watch.check_age(self.cmd_step, k))

    # ---- publishing ----------------------------------------------------------------------------
    def _publish_truth(self, k: int) -> None:
        pose = self.core.pose
        for group, pub in self.pub_truth:
            if pub.wanted():  # else not even the message is built
                rows = []
                for rid in group:
                    p = pose(rid)
                    rows.append((rid, float(p[0]), float(p[1]), float(p[2])))
                pub.put(TruePoses.of(k, rows))

    def _publish_step(self, k: int) -> None:
        obs = self.core.observe()
        sens = self.sc.sensors
        for rid, readings in obs.bearings.items():
            for b in readings:
                self.pub_bearing[rid].put(LandmarkBearing(k, rid, b.landmark_id, b.bearing_rad,
                                                          sens.bearing_std_rad ** 2, b.valid))
        for fid, r in obs.relative.items():
            a = self.applied[fid]
            la = self.applied.get(r.leader_id, (0, 0))
            self.pub_relobs[fid].put(RelativeObservation(k, fid, r.leader_id, r.phi_rad, r.alpha_rad,
                                                         sens.phi_std_rad ** 2, sens.alpha_std_rad ** 2, r.valid,
                                                         a[0], a[1], la[0], la[1]))
        self._tick_ns[k] = time.time_ns()
        self._tick_ns.pop(k - 64, None)
        if self.pub_tick.wanted():
            self.pub_tick.put(Tick(k, obs.time_s, self.sc.clock.dt_s))
        self._publish_truth(k)  # after the robots' inputs: off the step's critical path

    def status(self, mode: FormationMode) -> AgentStatus:
        return agent_status(self.bus, mode, self.missed, max(self.core.step - 1, 0))

    def run(self) -> int:
        sc = self.sc
        n = sc.n_steps
        log.info("scenario %s: %d robots, %d landmarks, %d steps of %.3f s, clock %s, seed %d",
                 sc.name, len(self.robot_ids), len(sc.landmarks), n, sc.clock.dt_s, sc.clock.mode, sc.seed)
        self.wait_for_everyone()
        if self.settle_s > 0:
            # Peers do not route for each other: a robot's frames reach the recorder (or its
            # follower) only once those two have linked, which gossip does after the world sees
            # them. Without this, the leader's first command could miss the log (test_report).
            time.sleep(self.settle_s)
            self._poll_alive()
        self.mode = FormationMode.OK
        log.info("everyone is alive: starting")
        t_start = t_run = time.monotonic()  # t_start moves on past a stall; t_run does not
        last_status = t_start
        dt = sc.clock.dt_s
        stall_s = max(0.1, 10 * dt)
        for k in range(n):
            self.step_k = k
            if self.fault_clock is not None:
                self.fault_clock.see(k * dt)
            t_tick = t_start + k * dt
            if sc.clock.mode == "realtime":
                lag = time.monotonic() - t_tick
                if lag > stall_s:
                    # stopped (SIGSTOP, a debugger, a frozen VM): go on from here at the real-time
                    # pace; running through the missed steps at full speed would replay stale time
                    self.stalls += 1
                    log.warning("world stalled %.2f s before step %d: resuming without replaying the missed steps",
                                lag, k)
                    t_start += lag
                    t_tick += lag
                elif lag > 0.2 * dt:
                    self.late_ticks += 1
            self._pace_recorder(k)
            self._await_restarted(k)
            self._publish_step(k)
            if sc.clock.mode == "lockstep":
                self._collect_lockstep(k)
                self._await_anyone(k)
            else:
                self._collect_realtime(k, t_tick + dt)
            self.core.advance({r: self.held[r] for r in self.robot_ids})
            for r in self.robot_ids:
                moving = self.watch.moving(r) and self.cmd_step[r] >= 0
                self.applied[r] = (APPLIED_COMMAND, self.cmd_step[r]) if moving else (APPLIED_NOTHING, 0)
            now = time.monotonic()
            if now - last_status >= 1.0:
                self.pub_status.put(self.status(FormationMode.OK))
                last_status = now
        self._publish_truth(n)
        wall = time.monotonic() - t_run
        self.mode = FormationMode.STOPPED
        for _ in range(3):
            self.pub_status.put(self.status(FormationMode.STOPPED))
            time.sleep(0.05)
        lat = sorted(self.latency_ns)
        p = (lambda q: lat[min(len(lat) - 1, int(q * len(lat)))] / 1e3 if lat else float("nan"))
        self.summary = {
            "scenario": sc.name, "clock": sc.clock.mode, "steps": n, "dt_s": dt, "wall_s": wall,
            "speed_x_realtime": n * dt / wall if wall > 0 else float("inf"),
            "missed_deadlines": self.missed, "stale_commands": self.stale, "late_ticks": self.late_ticks,
            "commands_from_history": self.recovered_cmds,
            "late_tick_fraction": self.late_ticks / n if n else 0.0,
            "latency_tick_to_cmd_us": {"p50": p(0.5), "p99": p(0.99), "max": lat[-1] / 1e3 if lat else float("nan"),
                                       "count": len(lat)},
            "recorder_window_steps": self.recorder_window, "recorder_waits": self.recorder_waits,
            "recorder_wait_s": self.recorder_wait_s, "nobody_wait_s": self.nobody_wait_s, "stalls": self.stalls,
            "failsafe_events": self.failsafe_events,
            "codec": self.bus.counters()["codec"],
        }
        log.info(
            "done: %d steps in %.2f s wall (%.1fx real time); missed deadlines %d, stale %d, late ticks %d; "
            "tick->command latency p50 %.0f us p99 %.0f us",
            n, wall, self.summary["speed_x_realtime"], self.missed, self.stale, self.late_ticks, p(0.5), p(0.99),
        )
        return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, "world")
    install_stop_handlers(args.exit_with_parent)
    sc = effective_scenario(args)
    key = signing_key(args, sc)
    try:
        with open_bus(args, keys.WORLD_ID, key) as bus:
            settle = args.settle if args.settle is not None else (0.5 if args.mode == "peer" else 0.0)
            if not settle >= 0:
                die(f"--settle must be >= 0 s, got {args.settle}")
            window = default_recorder_window(sc) if args.recorder_window is None else args.recorder_window
            if window < 0:
                die(f"--recorder-window must be >= 0 steps, got {window}")
            clock = install_link_faults(bus, sc, keys.WORLD_ID, log, extrapolate=False)
            node = WorldNode(sc, bus, args.wait_for, args.start_timeout, settle, window)
            node.fault_clock = clock
            rc = node.run()
            if args.summary:
                Path(args.summary).write_text(json.dumps(node.summary, indent=1, default=str))
            time.sleep(args.linger)
            return rc
    except StopRequested as e:
        log.warning("stopped by %s", e)
        return 130
