"""What every robot process shares: start-up, the step loop, liveliness, heartbeats and status.

A robot process is a thin shell over its pure core (agents/leader/core.py, agents/follower/core.py).
:class:`RobotNode` holds what every robot shares; :class:`agents.leader.node.LeaderNode` and
:class:`agents.follower.node.FollowerNode` add their inputs (``next_step``) and their step
(``step``). A node takes any :class:`~protocol.bus.Bus` (Zenoh between processes, the memory hub
in a test) and keeps all its state as attributes:

    start: open the bus, fetch the scenario from the world (or --scenario FILE), declare
           subscriptions and publishers, then the liveliness token (so whoever sees the token
           knows our subscriptions exist);
    loop:  wait until this robot's own sensing of some step k has arrived (the node's
           ``next_step``: a follower's RELATIVE_OBSERVATION k, the leader's LANDMARK_BEARINGs of
           k, or FORMATION_TICK k for a leader without landmarks), gather the other inputs of
           step k (deadline in lockstep; newest in realtime), call the core, publish command,
           estimate, status;
    stop:  on the world's STOPPED status, SIGINT/SIGTERM, or the world gone for too long.

Steps skipped (realtime overload, lost frames) are stepped through with no measurement, so the
filters predict across the gap instead of jumping.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque

from protocol import keys
from protocol.bus import Bus
from protocol.cli import (
    StopRequested,
    add_common_args,
    agent_status,
    die,
    fetch_scenario,
    install_link_faults,
    install_stop_handlers,
    open_bus,
    resolve_scenario,
    setup_logging,
    signing_key,
)
from protocol.messages import AgentStatus, FormationMode, Heartbeat, OperatorHold, UnicycleCommand
from protocol.scenario import Scenario

__all__ = ["RobotNode", "agent_main", "agent_parser", "run_agent", "upper6", "role_problem"]


def upper6(cov) -> tuple[float, ...]:
    """Upper triangle of a 3x3 covariance, row-major (the wire layout of the estimate messages)."""
    c = cov.tolist()  # one conversion instead of six numpy scalar lookups; the same float64 values
    return (c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2])


def role_problem(sc: Scenario, robot_id: int, role: str) -> str | None:
    """None if `robot_id` is a `role` in the scenario, else a one-line reason naming the right command."""
    r = next((r for r in sc.robots if r.id == robot_id), None)
    if r is None:
        return f"robot id {robot_id} is not in scenario {sc.name!r} (ids: {[x.id for x in sc.robots]})"
    if r.role != role:
        other = "agents.follower" if r.role == "follower" else "agents.leader"
        article = "the" if r.role == "leader" else "a"
        return f"robot {robot_id} is {article} {r.role} in scenario {sc.name!r}: start it with python -m {other} --id {robot_id}"
    return None

def agent_parser(prog: str, description: str, epilog: str, id_required: bool) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--id", type=int, required=id_required, default=None if id_required else 1,
                   help="this robot's system id (as in the scenario)" + ("" if id_required else " (default 1)"))
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="load the scenario from a file instead of fetching it from the world")
    p.add_argument("--swarm", default="formation", help="swarm name, when fetching the scenario (default formation)")
    p.add_argument("--fetch-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the world to serve the scenario (default 120 s)")
    p.add_argument("--world-timeout", type=float, default=15.0, metavar="S",
                   help="stop after the world has been gone this long (default 15 s)")
    add_common_args(p)
    return p


class DuplicateRobot(RuntimeError):
    """Another live process already has this robot's id."""


class RobotNode:
    """Bus plumbing around one robot's core. Subclasses supply :meth:`next_step`, :meth:`step`
    and :attr:`inputs_from`; :meth:`run` is the loop."""

    role = ""
    inputs_from: frozenset[int] = frozenset()  # robots whose frames this one reads directly

    def __init__(self, sc: Scenario, bus: Bus, robot_id: int, log: logging.Logger,
                 world_timeout_s: float = 15.0) -> None:
        problem = role_problem(sc, robot_id, self.role)
        if problem:
            raise ValueError(problem)
        self.sc = sc
        self.bus = bus
        self.id = robot_id
        self.log = log
        self.world_timeout_s = world_timeout_s
        s = sc.bus.swarm
        self.swarm = s
        self.world_status = bus.subscribe(keys.status(s, keys.WORLD_ID), maxlen=16, types=(AgentStatus,))
        # an operator's hold/resume (OPERATOR_HOLD from the ground-station bridge, docs/gcs.md)
        self.operator_in = bus.subscribe(keys.operator(s), maxlen=32, types=(OperatorHold,))
        self.operator_hold = False  # held by the operator: v = w = 0 until resumed (mode HOLD)
        self.alive_sub = bus.watch_alive(keys.all_alive(s))
        self.pub_cmd = bus.publisher(keys.cmd(s, robot_id))
        # the frames of our last HISTORY_S of commands, served to a follower back from a gap
        self._history: deque[bytes] = deque(maxlen=max(1, round(self.HISTORY_S / sc.clock.dt_s)))
        self._history_lock = threading.Lock()
        self.sent: dict[int, tuple[float, float]] = {}  # own command per step, the last SENT_KEEP
        bus.serve_bytes(keys.cmd_history(s, robot_id), self._history_bytes)
        # only when someone listens (a recorder, a viewer): in a run without one an estimate costs
        # its encoding, signing and put for nothing
        self.pub_est = bus.publisher(keys.estimate(s, robot_id), express=False, only_if_heard=True)
        self.est_every = sc.bus.estimate_every_steps  # estimates on every this-many-th step
        self.pub_status = bus.publisher(keys.status(s, robot_id))
        self.mode = FormationMode.WAITING
        self.realtime = sc.clock.mode == "realtime"
        self.missed = 0
        self.last_step = -1
        self.last_sensing = time.monotonic()  # when this robot's sensing last arrived
        self.world_hold = False  # holding because the world went silent (realtime)
        self._stop = False
        self.fault_clock = None  # a SimClock when link faults apply to this process (fed every step)
        self.seen: set[int] = set()
        self.gone: set[int] = set()  # seen, then their token vanished (until it is back)
        self.token = None  # our liveliness token, once declared
        self.twin_seen = False  # another process's token with our id seen before we declared ours
        self.world_gone_since: float | None = None
        self.hb = bus.start_heartbeat(keys.heartbeat(s, robot_id), lambda: Heartbeat.robot(self.mode))
        self._last_status = 0.0
        self._sent_mode = self.mode  # the mode of the last AGENT_STATUS sent
        self._restart_warned = False

    SENT_KEEP = 64  # steps of own commands remembered (the world may apply one it held)
    HISTORY_S = 30.0  # seconds of commands kept for cmd_history queries (archived frames pass for 60 s)

    def send_cmd(self, k: int, v: float, w: float, applied: tuple[int, int] = (0, 0)) -> None:
        """Publish this robot's command of step ``k`` and keep its frame for the history.
        ``applied`` = (APPLIED_*, step): its odometry from k-1 to k, as its observation of k said
        (for its followers; (0, 0): not known)."""
        frame = self.pub_cmd.put(UnicycleCommand(k, self.id, v, w, applied[0], applied[1]))
        self.sent[k] = (v, w)
        self.sent.pop(k - self.SENT_KEEP, None)
        if frame is not None:
            with self._history_lock:
                self._history.append(frame)

    def _history_bytes(self) -> bytes:
        with self._history_lock:
            return b"".join(self._history)

    def declare_alive(self) -> None:
        self.token = self.bus.alive(keys.alive(self.swarm, self.id))
        self.hb.beat()  # the world admits us on the token and a signed frame: give it one now

    def await_peers(self, ids: set[int], timeout_s: float = 120.0) -> None:
        """Before declaring our token, wait until the processes we take inputs from directly (a
        follower's leader) are seen alive. Seeing a peer's token means a link (or a route) to it
        exists and our subscriptions have been declared over it; the world starts when it sees our
        token, so the peer's first frame for us is not lost. Without this, Zenoh peers that mesh
        after the world has started lose the leader's command of step 0 (a missed deadline)."""
        deadline = time.monotonic() + timeout_s
        last_log = time.monotonic()
        while not ids <= self.seen:
            now = time.monotonic()
            if now > deadline:
                self.log.warning("%s not seen within %.0f s: joining anyway", keys.role_names(ids - self.seen),
                                 timeout_s)
                return
            if now - last_log > 5.0:
                self.log.info("waiting for %s before joining", keys.role_names(ids - self.seen))
                last_log = now
            self.alive_sub.wait(0.1)
            self._poll_alive()

    def status(self) -> AgentStatus:
        return agent_status(self.bus, self.mode, self.missed, max(self.last_step, 0))

    def fresh(self, k: int) -> bool:
        """True if step `k` is still to come (a node files its inputs only then). Warns once if the
        world has restarted from step 0."""
        if k > self.last_step:
            return True
        if k == 0 and self.last_step > 0 and not self._restart_warned:
            # Once, not at every step of the new run: resuming a restarted world is future work.
            self.log.warning("world restarted from step 0: ignoring its steps (restart support is future work)")
            self._restart_warned = True
        return False

    def _poll_alive(self) -> None:
        if not self.alive_sub.ready():  # every step: skip the lock when nothing happened
            return
        for ev in self.alive_sub.drain():
            if ev.sysid == self.id and ev.alive and self.token is None:
                self.twin_seen = True  # a token with our id before we declared ours: another process
            if ev.sysid is None or ev.sysid == self.id:
                continue
            if ev.alive and ev.sysid not in self.seen:
                self.seen.add(ev.sysid)
                self.gone.discard(ev.sysid)
                self.log.info("sees %s (now: %s)", keys.role_names([ev.sysid]), keys.role_names(self.seen))
                if ev.sysid == keys.WORLD_ID and self.world_gone_since is not None:
                    self.log.warning("world is back")
                    self.world_gone_since = None
                    self.mode = FormationMode.WAITING
            elif not ev.alive and ev.sysid in self.seen:
                self.seen.discard(ev.sysid)
                self.gone.add(ev.sysid)
                self.log.warning("lost %s (now: %s)", keys.role_names([ev.sysid]), keys.role_names(self.seen))
                if ev.sysid == keys.WORLD_ID:
                    self.world_gone_since = time.monotonic()
                    self.mode = FormationMode.FAILSAFE

    def _poll_operator(self) -> None:
        """Apply the operator's requests addressed to this robot (or to every robot: 0)."""
        if not self.operator_in.ready():
            return
        for rx in self.operator_in.drain():
            req = rx.msg
            if req.target_system not in (0, self.id) or bool(req.hold) == self.operator_hold:
                continue
            self.operator_hold = bool(req.hold)
            self.log.warning("operator: %s (request %d%s) after step %d", "HOLD" if req.hold else "resume",
                             req.request_id, ", every robot" if req.target_system == 0 else "", self.last_step)

    def _world_stopped(self) -> bool:
        if not self.world_status.ready():  # once a second
            return False
        return any(rx.msg.mode == FormationMode.STOPPED for rx in self.world_status.drain())

    def next_step(self, timeout: float) -> int | None:
        """Wait up to `timeout` s until this robot's sensing of some step has arrived; that step, or None."""
        raise NotImplementedError

    def step(self, k: int, previous: int) -> None:
        """Compute and publish step `k`; `previous` is the last step computed (-1: none). Steps in
        between had no inputs: the core predicts across them, nothing is published for them."""
        raise NotImplementedError

    def check_unique(self, listen_s: float = 0.3) -> None:
        """Refuse to run beside a live process with this robot's id (its token is on the bus): seen
        by the liveliness watch (which reports the tokens that exist, as the routes to them come
        up: listened to for ``listen_s`` more) or by a liveliness query. Best effort: two processes
        that start within one liveliness round trip both pass."""
        end = time.monotonic() + listen_s
        while not self.twin_seen and time.monotonic() < end:
            self.alive_sub.wait(0.05)
            self._poll_alive()
        if self.twin_seen or self.bus.alive_now(keys.alive(self.swarm, self.id), timeout_s=0.5):
            raise DuplicateRobot(f"robot {self.id} is already running on swarm {self.swarm!r} (its liveliness "
                                 f"token is on the bus): refusing to start a second process with id {self.id}")

    def hold(self, k: int) -> None:
        """The failsafe's safe action for this robot: v = w = 0 for step ``k``, and the core told so."""
        self.send_cmd(k, 0.0, 0.0)
        self.core.hold()

    def _world_silent(self, now: float) -> None:
        """Realtime: no sensing for ``failsafe.world_timeout_s``: hold until it comes back. (In
        lockstep nothing moves while the world waits, so silence is not a hazard there.)"""
        if (self.realtime and self.last_step >= 0 and not self.world_hold
                and now - self.last_sensing > self.sc.failsafe.world_timeout_s):
            self.world_hold = True
            self.mode = FormationMode.FAILSAFE
            self.pub_status.put(self.status())
            self._sent_mode = self.mode
            self.log.warning("failsafe: no sensing from the world for %.2f s after step %d: HOLD",
                             now - self.last_sensing, self.last_step)
            self.hold(self.last_step)

    def stop(self) -> None:
        """Make :meth:`run` return (4) at its next wake-up (within 0.05 s), from any thread."""
        self._stop = True

    def run(self) -> int:
        """Loop over steps until the world stops (0), has been gone too long (3) or :meth:`stop` (4)."""
        step, next_step = self.step, self.next_step
        if self.inputs_from:
            self.await_peers(set(self.inputs_from))
        self.check_unique()
        self.declare_alive()
        self.log.info("robot %d ready (%s clock, %d steps); waiting for the world",
                      self.id, self.sc.clock.mode, self.sc.n_steps)
        wt = self.sc.failsafe.world_timeout_s
        while not self._stop:
            # wake up in time for the world-silence failsafe (timeout + about a step, not + 50 ms)
            wait = 0.05
            if self.realtime and self.last_step >= 0 and not self.world_hold:
                wait = min(wait, max(0.002, self.last_sensing + wt - time.monotonic() + 0.001))
            k = next_step(wait)
            self._poll_alive()
            self._poll_operator()
            if self._world_stopped():
                self.mode = FormationMode.STOPPED
                self.pub_status.put(self.status())
                self.log.info("world stopped at step %d; %s", self.last_step, self._summary())
                return 0
            now = time.monotonic()
            if k is None:
                if self.world_gone_since is not None and now - self.world_gone_since > self.world_timeout_s:
                    self.log.error("world gone for %.0f s: giving up", self.world_timeout_s)
                    return 3
                self._world_silent(now)
                continue
            if not self.fresh(k):
                continue
            if self.last_step < 0 and k > 0:
                self.log.warning("joining a running swarm at step %d (its filter starts from this step, or resumes a "
                                 "saved estimate)", k)
            if self.world_hold:
                self.log.warning("failsafe cleared: sensing again at step %d after %.2f s", k,
                                 now - self.last_sensing)
                self.world_hold = False
            self.last_sensing = now
            if self.fault_clock is not None:
                self.fault_clock.see(k * self.sc.clock.dt_s)
            # a node's step sets FAILSAFE while a failsafe holds it (it outranks the operator's HOLD)
            self.mode = FormationMode.HOLD if self.operator_hold else FormationMode.OK
            step(k, self.last_step)
            self.last_step = k
            # 1 Hz, and at once when the mode changes (a failsafe is seen in the log when it acts)
            if now - self._last_status >= 1.0 or self.mode != self._sent_mode:
                self.pub_status.put(self.status())
                self._last_status = now
                self._sent_mode = self.mode
        return 4

    def _summary(self) -> str:
        c = self.bus.counters()["codec"]
        return f"rx {c['rx']} tx {c['tx']} rejected {c['rejected']} lost {c['lost']} missed deadlines {self.missed}"


def agent_main(node_cls: type["RobotNode"], description: str, epilog: str, argv: list[str] | None) -> int:
    """``python -m agents.<role>``: parse the common robot flags and run ``node_cls``."""
    role = node_cls.role
    p = agent_parser(f"python -m agents.{role}", description, epilog, id_required=role == "follower")
    if role == "follower":
        p.add_argument("--state-file", metavar="FILE",
                       help="save the estimate here every 10 steps, and resume it when started again in the same "
                            "run (a warm restart; the launcher gives each follower one in its output directory)")
    args = p.parse_args(argv)
    return run_agent(args, f"{role}{args.id}", node_cls)


def run_agent(args: argparse.Namespace, name: str, node_cls: type[RobotNode]) -> int:
    """Common main(): logging, signals, bus, scenario, the role check, the loop."""
    log = setup_logging(args.log_level, name)
    install_stop_handlers(args.exit_with_parent)
    if not keys.MIN_ROBOT_ID <= args.id <= keys.MAX_ROBOT_ID:
        die(f"--id must be a robot system id in {keys.MIN_ROBOT_ID}..{keys.MAX_ROBOT_ID}, got {args.id}")
    local = resolve_scenario(args.scenario)
    key = signing_key(args, local)
    try:
        with open_bus(args, args.id, key) as bus:
            sc = local if local is not None else fetch_scenario(
                bus, keys.scenario(args.swarm), args.fetch_timeout)
            problem = role_problem(sc, args.id, node_cls.role)
            if problem:
                die(problem)
            clock = install_link_faults(bus, sc, args.id, log)
            extra = {"state_file": args.state_file} if getattr(args, "state_file", None) else {}
            node = node_cls(sc, bus, args.id, log, args.world_timeout, **extra)
            node.fault_clock = clock
            return node.run()
    except DuplicateRobot as e:
        die(str(e), code=5)
    except StopRequested as e:
        log.warning("stopped by %s", e)
        return 130
