"""The one typed scenario every process loads.

A scenario is a tree of frozen dataclasses built from a TOML file. Unknown keys are rejected with
their full dotted path named; missing required keys and wrong types are named the same way. The
same tree is serialised with msgpack so a process started with only an id can fetch it from the bus.

World and agents both read this module; neither imports the other (see docs/architecture.md).
All angles are radians, distances metres, times seconds, velocities m/s and rad/s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgpack
import numpy as np

from protocol.keys import MAX_ROBOT_ID, MIN_ROBOT_ID

__all__ = [
    "ScenarioError",
    "Pose2D",
    "Landmark",
    "Segment",
    "LeaderSpec",
    "FailsafeSpec",
    "RobotSpec",
    "ClockSpec",
    "WorldNoise",
    "SensorSpec",
    "PFParams",
    "UKFParams",
    "ControlParams",
    "BusSpec",
    "ExpectSpec",
    "FaultSpec",
    "FAULT_ACTIONS",
    "PROCESS_FAULT_ACTIONS",
    "LINK_FAULT_ACTIONS",
    "Scenario",
    "load",
    "loads",
    "from_dict",
    "to_dict",
    "to_msgpack",
    "from_msgpack",
    "to_toml",
    "load_fault_plan",
    "shipped",
    "shipped_path",
    "SCENARIO_DIR",
]

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"


class ScenarioError(ValueError):
    """A scenario file or dict is malformed; the message names the offending key."""


@dataclass(frozen=True, slots=True)
class Pose2D:
    x_m: float
    y_m: float
    theta_rad: float


@dataclass(frozen=True, slots=True)
class Landmark:
    id: int
    x_m: float
    y_m: float


@dataclass(frozen=True, slots=True)
class Segment:
    """Piecewise-constant leader input on [t_start_s, t_end_s)."""

    t_start_s: float
    t_end_s: float
    v_mps: float
    w_radps: float


@dataclass(frozen=True, slots=True)
class LeaderSpec:
    """How the leader moves: a velocity profile (Eq. 37) or waypoints tracked on its PF estimate."""

    mode: Literal["profile", "waypoints"] = "profile"
    profile: tuple[Segment, ...] = ()
    waypoints: tuple[tuple[float, float], ...] = ()
    waypoint_speed_mps: float = 0.4
    waypoint_radius_m: float = 0.2
    waypoint_gain: float = 1.5


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """One robot. `id` is its MAVLink system id (protocol.keys: 1..MAX_ROBOT_ID). A follower names its leader."""

    id: int
    role: Literal["leader", "follower"]
    initial: Pose2D
    leader_id: int = 0
    rho_des_m: float = 0.0
    phi_des_rad: float = 0.0
    # The follower UKF's initial guess of rho (the paper's s(0)); phi and alpha start from the
    # first measurement, as a real robot would (the paper's s(0) angles contradict Eq. 38).
    rho0_guess_m: float = 0.45


@dataclass(frozen=True, slots=True)
class ClockSpec:
    dt_s: float = 0.01
    duration_s: float = 16.0
    mode: Literal["lockstep", "realtime"] = "lockstep"
    # Lockstep: how long the world waits for a live robot's command before holding the last one.
    deadline_s: float = 0.5


@dataclass(frozen=True, slots=True)
class WorldNoise:
    """The world's TRUE process noise, per integration step, set apart from what filters assume."""

    process_std: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class SensorSpec:
    bearing_std_rad: float = 0.05
    phi_std_rad: float = 0.01
    alpha_std_rad: float = 0.01
    # Optional field of view (full angle, centred on the heading) and maximum range; None = unlimited.
    fov_rad: float | None = None
    range_m: float | None = None


@dataclass(frozen=True, slots=True)
class PFParams:
    n_particles: int = 500
    # Per-step std of the random walk the filter assumes on [x, y, theta].
    process_std: tuple[float, float, float] = (0.05, 0.05, 0.05)
    bearing_std_rad: float = 0.05
    resample_ess_ratio: float = 0.5
    init_std: tuple[float, float, float] = (0.1, 0.1, 0.05)
    # Initial guess of the leader pose (the filter's prior mean).
    init_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class UKFParams:
    # Process-noise variances per step on [rho, phi, alpha] and measurement variances on [phi, alpha].
    q: tuple[float, float, float] = (1e-4, 3.0e-2, 3.0e-2)
    r: tuple[float, float] = (3.0e-2, 3.0e-2)
    p0: tuple[float, float, float] = (1.13, 1.13, 1.13)
    alpha: float = 0.1
    beta: float = 2.0
    kappa: float = 0.0


@dataclass(frozen=True, slots=True)
class ControlParams:
    k1: float = 0.85
    k2: float = 0.15
    v_min_mps: float = 0.0  # the paper's forward-only assumption
    v_max_mps: float = 2.0
    w_max_radps: float = 3.0
    # |cos(phi)| below this is treated as the singularity of M (det M = cos phi) and held there.
    cos_phi_min: float = 0.1
    # Collision guard: below this estimated range the follower will not drive forward.
    rho_min_m: float = 0.15


@dataclass(frozen=True, slots=True)
class BusSpec:
    swarm: str = "formation"
    signing: bool = True
    key_file: str | None = None


@dataclass(frozen=True, slots=True)
class FailsafeSpec:
    """Every loss has a timeout and a safe action (docs/faults.md compares them with PX4's).

    A robot never drives on data it no longer has: past a timeout it holds (v = w = 0), says so
    in its status, heartbeat and log, and resumes when the data is back."""

    # A follower whose leader's newest command is older than this (or whose leader's token
    # vanished) holds. PX4's offboard-loss timeout COM_OF_LOSS_T is 1 s.
    leader_timeout_s: float = 0.3  # (0, 0.5]
    # Realtime: a robot that hears no sensing from the world for this long holds.
    world_timeout_s: float = 0.3  # (0, 0.5]
    # Realtime: the world stops a robot whose newest command is older than this.
    command_timeout_s: float = 0.2  # (0, 0.3]
    # Lockstep: a robot that misses this many command deadlines in a row is declared lost: the
    # world stops it and steps on without waiting for it; its next command re-admits it.
    lost_after_misses: int = 2  # >= 1
    # What an orphan (a follower whose leader is lost) does: "hold" (stop) or "heal" (follow its
    # lost leader's own leader at the lost robot's set point until the leader is back).
    orphan_policy: Literal["hold", "heal"] = "hold"
    # Separation guard: a follower stops closing in when rho_hat - sigmas * sd(rho_hat) < control.rho_min_m.
    rho_sigmas: float = 2.0  # >= 0


@dataclass(frozen=True, slots=True)
class ExpectSpec:
    """What a run of this scenario must show to pass its verdict (deploy/verdict.py, docs/verdict.md).

    Every key is optional; None means "derived from the scenario" as said per key."""

    # Settling: every follower's true rho within settle_tol_m of its rho_des from settle_s to the
    # end. 5 s is the project's goal; the paper scenario settles at 3.6-4.1 s (seeds 1-20).
    settle_s: float = 5.0  # >= 0
    settle_tol_m: float = 0.05  # > 0
    # The same for the true bearing |wrap(phi - phi_des)|; None = not judged: with the paper's
    # k2 = 0.15 (6.7 s time constant) R3 and R4, starting at the singularity, are still 0.2 rad
    # off at 16 s although their range has settled.
    settle_phi_tol_rad: float | None = None  # (0, pi] or None
    # Minimum true distance between any two robots over the run; None = control.rho_min_m.
    rho_min_m: float | None = None  # >= 0 or None
    # Lowest commanded linear velocity of any robot; None = min(0, control.v_min_mps): forward
    # only unless the scenario lets the controller reverse.
    v_min_mps: float | None = None  # finite or None
    # Recovery after each fault span: back within recover_tol_m of rho_des within recover_s.
    recover_s: float = 5.0  # > 0
    recover_tol_m: float = 0.05  # > 0


PROCESS_FAULT_ACTIONS = ("kill", "term", "stop", "restart", "clone", "misconfigure")
"""Fault actions on processes, executed by the launcher (deploy/launch.py)."""
LINK_FAULT_ACTIONS = ("drop", "delay", "duplicate", "reorder", "corrupt", "partition")
"""Fault actions on links, applied by each process's transport (protocol/transport/faulty.py)."""
FAULT_ACTIONS = PROCESS_FAULT_ACTIONS + LINK_FAULT_ACTIONS

# Which process faults each kind of target takes. A restarted world would start again from step
# 0, which the robots ignore; a restarted recorder would overwrite the log; the world and the
# recorder refuse nothing, so a clone or a wrong key means nothing there.
_TARGET_ACTIONS = {
    "robot": PROCESS_FAULT_ACTIONS,
    "world": ("kill", "term", "stop"),
    "recorder": ("kill", "term", "stop"),
    "router": ("kill", "term", "stop", "restart"),
}


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One ``[[faults]]`` entry: a process fault (the launcher executes it) or a link fault (every
    process's transport applies it; protocol/transport/faulty.py's LinkFault, same field names,
    ``src``/``dst`` for its ``from``/``to``). Times are simulation seconds. docs/faults.md."""

    at_s: float
    action: str  # FAULT_ACTIONS
    # Process faults: "world", "leader", "robot:N", "robots:2-4" or "robots:2,4", "recorder",
    # "router". Link faults: "" (they select frames with key/src/dst, or cut groups).
    target: str = ""
    # stop, restart: > 0 (how long the process is stopped / down); misconfigure: 0 = for good,
    # > 0 = restarted with the right key after it; a link fault: > 0, the window it is active.
    duration_s: float = 0.0
    key: str | None = None  # link: key expression of the frames it selects (None: all)
    src: tuple[int, ...] | None = None  # link: senders' system ids (TOML also `from`)
    dst: tuple[int, ...] | None = None  # link: receiving processes' system ids (TOML also `to`)
    p: float = 1.0  # link: probability per selected frame
    delay_s: float = 0.0  # link, delay: wall seconds
    jitter_s: float = 0.0  # link, delay: +- uniform wall seconds, <= delay_s
    groups: tuple[tuple[int, ...], ...] = ()  # link, partition: disjoint groups of system ids

    @property
    def is_link(self) -> bool:
        return self.action in LINK_FAULT_ACTIONS

    @property
    def end_s(self) -> float:
        """When the fault ends (at_s for an instantaneous one: kill, term, clone, misconfigure for good)."""
        return self.at_s + self.duration_s

    def target_kind(self) -> str:
        """"robot", "world", "recorder", "router" or "link"."""
        if self.is_link:
            return "link"
        return "robot" if self.target == "leader" or self.target.startswith(("robot:", "robots:")) else self.target

    def robot_ids(self, sc: "Scenario") -> tuple[int, ...]:
        """The robots a process fault targets, in order (empty for world, recorder, router, links)."""
        t = self.target
        if t == "leader":
            return (sc.leader_robot.id,)
        if t.startswith("robot:"):
            return (_int_id(t[len("robot:"):], t),)
        if t.startswith("robots:"):
            body = t[len("robots:"):]
            if "-" in body and "," not in body:
                lo, hi = (_int_id(x, t) for x in body.split("-", 1))
                if hi < lo:
                    raise ValueError(f"range {lo}-{hi} is empty")
                return tuple(range(lo, hi + 1))
            ids = tuple(_int_id(x, t) for x in body.split(","))
            if len(set(ids)) != len(ids):
                raise ValueError(f"{t!r} names a robot twice")
            return ids
        return ()

    def link_fault(self) -> Any:
        """This link fault as a :class:`protocol.transport.faulty.LinkFault` (ValueError if invalid)."""
        from protocol.transport.faulty import LinkFault

        return LinkFault(
            action=self.action, at_s=self.at_s, duration_s=self.duration_s, key=self.key,
            src=None if self.src is None else frozenset(self.src),
            dst=None if self.dst is None else frozenset(self.dst), p=self.p, delay_s=self.delay_s,
            jitter_s=self.jitter_s, groups=tuple(frozenset(g) for g in self.groups))


def _int_id(text: str, target: str) -> int:
    text = text.strip()
    if not text.isdigit():
        raise ValueError(f"{text!r} in target {target!r} is not a robot id")
    return int(text)


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    seed: int = 0
    description: str = ""
    clock: ClockSpec = field(default_factory=ClockSpec)
    world: WorldNoise = field(default_factory=WorldNoise)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    landmarks: tuple[Landmark, ...] = ()
    leader: LeaderSpec = field(default_factory=LeaderSpec)
    robots: tuple[RobotSpec, ...] = ()
    pf: PFParams = field(default_factory=PFParams)
    ukf: UKFParams = field(default_factory=UKFParams)
    control: ControlParams = field(default_factory=ControlParams)
    bus: BusSpec = field(default_factory=BusSpec)
    failsafe: FailsafeSpec = field(default_factory=FailsafeSpec)
    expect: ExpectSpec = field(default_factory=ExpectSpec)
    faults: tuple[FaultSpec, ...] = ()  # the fault plan ([[faults]], docs/faults.md)

    # ---- derived views -------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return int(round(self.clock.duration_s / self.clock.dt_s))

    @property
    def leader_robot(self) -> RobotSpec:
        return next(r for r in self.robots if r.role == "leader")

    @property
    def followers(self) -> tuple[RobotSpec, ...]:
        return tuple(r for r in self.robots if r.role == "follower")

    def robot(self, robot_id: int) -> RobotSpec:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise ScenarioError(
            f"no robot with id {robot_id} in scenario {self.name!r} (ids: {[r.id for r in self.robots]})"
        )

    def leader_input(self, t_s: float) -> tuple[float, float]:
        """Profile-mode leader input (v, w) at time t; (0, 0) outside every segment."""
        for seg in self.leader.profile:
            if seg.t_start_s <= t_s < seg.t_end_s:
                return seg.v_mps, seg.w_radps
        return 0.0, 0.0

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)

    def with_overrides(self, *, duration_s: float | None = None, clock: str | None = None,
                       seed: int | None = None, deadline_s: float | None = None) -> Scenario:
        """This scenario with a run's command-line overrides (``--duration``, ``--clock``, ``--seed``,
        ``--deadline``; None keeps the scenario's value). A bad value, or a scenario the values make
        invalid, raises ScenarioError with a one-line message naming the option or field."""
        c = self.clock
        if duration_s is not None:
            if not (duration_s > 0 and math.isfinite(duration_s)):
                raise ScenarioError(f"--duration must be a positive number of seconds, got {duration_s}")
            c = dataclasses.replace(c, duration_s=duration_s)
        if deadline_s is not None:
            if not deadline_s > 0:
                raise ScenarioError(f"--deadline must be a positive number of seconds, got {deadline_s}")
            c = dataclasses.replace(c, deadline_s=deadline_s)
        if clock is not None:
            if clock not in ("lockstep", "realtime"):
                raise ScenarioError(f"--clock must be 'lockstep' or 'realtime', got {clock!r}")
            c = dataclasses.replace(c, mode=clock)
        s = self if c is self.clock else dataclasses.replace(self, clock=c)
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ScenarioError(f"--seed must be a non-negative integer, got {seed!r}")
            s = dataclasses.replace(s, seed=seed)
        return s if s is self else _validate(s)  # e.g. a --duration shorter than one step

    def with_faults(self, plan: dict[str, Any], source: str = "the fault plan") -> Scenario:
        """This scenario with a fault plan's ``[[faults]]`` appended to its own, and the plan's
        ``seed`` (if any) as its seed: the same plan and seed give the same faults. ``plan`` is a
        parsed TOML table with only ``faults`` and ``seed``; anything else, or an invalid entry,
        raises a one-line ScenarioError naming ``source`` and the key."""
        if not isinstance(plan, dict):
            raise ScenarioError(f"{source}: expected a table, got {type(plan).__name__}")
        unknown = sorted(set(plan) - {"faults", "seed"})
        if unknown:
            raise ScenarioError(f"{source}: unknown key {unknown[0]} (a fault plan has only [[faults]] and seed)")
        base = to_dict(self)
        entries = plan.get("faults", [])
        if not isinstance(entries, list):
            raise ScenarioError(f"{source}: faults must be an array of tables ([[faults]])")
        base["faults"] = base["faults"] + list(entries)
        if "seed" in plan:
            base["seed"] = plan["seed"]
        try:
            return from_dict(base)
        except ScenarioError as e:
            raise ScenarioError(f"{source}: {e}") from None

    def seed_sequence(self, stream: str, robot_id: int = 0) -> np.random.SeedSequence:
        """The one place random streams are derived: world process noise, world sensor noise and
        each agent's own filter get independent, reproducible streams from `seed`."""
        if stream not in _STREAMS:
            raise ScenarioError(f"unknown random stream {stream!r} (known: {sorted(_STREAMS)})")
        return np.random.SeedSequence([self.seed, _STREAMS[stream], robot_id])

    def rng(self, stream: str, robot_id: int = 0) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(self.seed_sequence(stream, robot_id)))


_STREAMS = {"world.process": 1, "world.sensor": 2, "agent": 3, "agent.init": 4, "faults": 5}


# ---- validation ---------------------------------------------------------------------------------


def _validate(s: Scenario) -> Scenario:
    """Semantic checks after the types: every value inside the range in docs/scenario.md.

    Each refusal is one line naming the dotted key, the value and the allowed range. Comparisons
    are written so that NaN fails them too (the loader already refuses NaN/inf in any float)."""

    def bad(msg: str) -> ScenarioError:
        return ScenarioError(f"scenario {s.name!r}: {msg}")

    def need(ok: bool, key: str, value: Any, allowed: str) -> None:
        if not ok:
            raise bad(f"{key} = {value!r} outside its range: {allowed}")

    def nonneg(key: str, values: tuple[float, ...]) -> None:
        for i, v in enumerate(values):
            need(v >= 0, f"{key}[{i}]", v, ">= 0")

    def positive(key: str, values: tuple[float, ...]) -> None:
        for i, v in enumerate(values):
            need(v > 0, f"{key}[{i}]", v, "> 0")

    need(bool(s.name.strip()), "name", s.name, "a non-empty string")
    need(0 <= s.seed < 2**64, "seed", s.seed, "0 .. 2**64 - 1 (a numpy SeedSequence entropy)")
    # ---- clock
    ck = s.clock
    if not (s.clock.dt_s > 0 and math.isfinite(s.clock.dt_s)):
        raise bad(f"clock.dt_s must be a positive number, got {s.clock.dt_s}")
    if not (s.clock.duration_s > 0 and math.isfinite(s.clock.duration_s)):
        raise bad(f"clock.duration_s must be positive, got {s.clock.duration_s}")
    if s.clock.mode not in ("lockstep", "realtime"):
        raise bad(f"clock.mode must be 'lockstep' or 'realtime', got {s.clock.mode!r}")
    need(1 <= s.n_steps < 2**32, "clock.duration_s", ck.duration_s,
         f">= clock.dt_s = {ck.dt_s} (at least one step) and below 2**32 steps (the wire's uint32 step)")
    need(ck.deadline_s > 0, "clock.deadline_s", ck.deadline_s, "> 0")
    # ---- noise and sensors
    nonneg("world.process_std", s.world.process_std)
    sn = s.sensors
    need(sn.bearing_std_rad >= 0, "sensors.bearing_std_rad", sn.bearing_std_rad, ">= 0")
    need(sn.phi_std_rad >= 0, "sensors.phi_std_rad", sn.phi_std_rad, ">= 0")
    need(sn.alpha_std_rad >= 0, "sensors.alpha_std_rad", sn.alpha_std_rad, ">= 0")
    if sn.fov_rad is not None:
        need(0 < sn.fov_rad <= 2 * math.pi, "sensors.fov_rad", sn.fov_rad, "(0, 2 pi] or absent (unlimited)")
    if sn.range_m is not None:
        need(sn.range_m > 0, "sensors.range_m", sn.range_m, "> 0 or absent (unlimited)")
    # ---- landmarks
    lm_ids = [lm.id for lm in s.landmarks]
    if len(set(lm_ids)) != len(lm_ids):
        raise bad(f"landmarks: duplicate ids {lm_ids}")
    for lm in s.landmarks:
        need(0 <= lm.id <= 255, "landmarks.id", lm.id, "0 .. 255 (LANDMARK_BEARING.landmark_id is a uint8)")
    # ---- leader motion
    if s.leader.mode not in ("profile", "waypoints"):
        raise bad(f"leader.mode must be 'profile' or 'waypoints', got {s.leader.mode!r}")
    prev_end = 0.0
    for i, seg in enumerate(s.leader.profile):
        key = f"leader.profile[{i}]"
        need(seg.t_start_s >= 0, f"{key}.t_start_s", seg.t_start_s, ">= 0")
        need(seg.t_end_s > seg.t_start_s, f"{key}.t_end_s", seg.t_end_s, f"> its t_start_s = {seg.t_start_s}")
        need(seg.t_start_s >= prev_end, f"{key}.t_start_s", seg.t_start_s,
             f">= the previous segment's t_end_s = {prev_end} (segments sorted, not overlapping)")
        prev_end = seg.t_end_s
    ld = s.leader
    if ld.mode == "waypoints":
        need(len(ld.waypoints) > 0, "leader.waypoints", list(ld.waypoints), "at least one waypoint in waypoints mode")
    need(ld.waypoint_speed_mps > 0, "leader.waypoint_speed_mps", ld.waypoint_speed_mps, "> 0")
    need(ld.waypoint_radius_m > 0, "leader.waypoint_radius_m", ld.waypoint_radius_m, "> 0")
    need(ld.waypoint_gain > 0, "leader.waypoint_gain", ld.waypoint_gain, "> 0")
    # ---- robots and the formation graph
    need(len(s.robots) > 0, "robots", [], "at least one robot, exactly one of them the leader")
    ids = [r.id for r in s.robots]
    if len(set(ids)) != len(ids):
        raise bad(f"robots: duplicate ids {ids}")
    for r in s.robots:
        if not MIN_ROBOT_ID <= r.id <= MAX_ROBOT_ID:
            raise bad(f"robots: id {r.id} outside the robot system-id range {MIN_ROBOT_ID}..{MAX_ROBOT_ID}")
        if r.role not in ("leader", "follower"):
            raise bad(f"robots[id={r.id}].role must be 'leader' or 'follower', got {r.role!r}")
    leaders = [r for r in s.robots if r.role == "leader"]
    if len(leaders) != 1:
        raise bad(f"exactly one robot must have role 'leader', found {len(leaders)}")
    ct = s.control
    need(0 < ct.cos_phi_min < 1, "control.cos_phi_min", ct.cos_phi_min, "(0, 1)")
    for r in s.robots:
        if r.role == "follower":
            if r.leader_id not in ids or r.leader_id == r.id:
                raise bad(f"robots[id={r.id}].leader_id = {r.leader_id} is not another robot's id")
            if r.rho_des_m <= 0:
                raise bad(f"robots[id={r.id}].rho_des_m must be > 0, got {r.rho_des_m}")
            # The controller refuses a set point in the singular band of M (det M = cos phi).
            need(abs(math.cos(r.phi_des_rad)) >= ct.cos_phi_min, f"robots[id={r.id}].phi_des_rad", r.phi_des_rad,
                 f"|cos(phi_des)| >= control.cos_phi_min = {ct.cos_phi_min} (off the singularity at +-pi/2)")
            need(r.rho0_guess_m > 0, f"robots[id={r.id}].rho0_guess_m", r.rho0_guess_m, "> 0")
    # The leader graph must be a tree rooted at the leader (no cycles).
    by_id = {r.id: r for r in s.robots}
    for r in s.robots:
        seen, cur = set(), r
        while cur.role == "follower":
            if cur.id in seen:
                raise bad(f"robots: leader chain from id {r.id} has a cycle")
            seen.add(cur.id)
            cur = by_id[cur.leader_id]
    # ---- leader filter
    pf = s.pf
    if pf.n_particles < 1:
        raise bad(f"pf.n_particles must be >= 1, got {pf.n_particles}")
    nonneg("pf.process_std", pf.process_std)
    need(pf.bearing_std_rad > 0, "pf.bearing_std_rad", pf.bearing_std_rad, "> 0 (the likelihood divides by it)")
    if not 0 < pf.resample_ess_ratio <= 1:
        raise bad(f"pf.resample_ess_ratio must be in (0, 1], got {pf.resample_ess_ratio}")
    nonneg("pf.init_std", pf.init_std)
    # ---- follower filter
    u = s.ukf
    nonneg("ukf.q", u.q)
    positive("ukf.r", u.r)
    positive("ukf.p0", u.p0)
    need(0 < u.alpha <= 1, "ukf.alpha", u.alpha, "(0, 1]")
    need(u.beta >= 0, "ukf.beta", u.beta, ">= 0")
    need(u.kappa > -3, "ukf.kappa", u.kappa, "> -3 (n + kappa > 0 for the 3-state Merwe points)")
    # ---- controller
    need(ct.k1 > 0, "control.k1", ct.k1, "> 0 (rho feedback gain)")
    need(ct.k2 > 0, "control.k2", ct.k2, "> 0 (phi feedback gain)")
    need(ct.v_max_mps > 0, "control.v_max_mps", ct.v_max_mps, "> 0")
    if ct.v_max_mps < ct.v_min_mps:
        raise bad("control.v_max_mps must be >= control.v_min_mps")
    need(ct.w_max_radps > 0, "control.w_max_radps", ct.w_max_radps, "> 0")
    need(ct.rho_min_m >= 0, "control.rho_min_m", ct.rho_min_m, ">= 0")
    # ---- failsafes
    fs = s.failsafe
    need(0 < fs.leader_timeout_s <= 0.5, "failsafe.leader_timeout_s", fs.leader_timeout_s, "(0, 0.5] s")
    need(0 < fs.world_timeout_s <= 0.5, "failsafe.world_timeout_s", fs.world_timeout_s, "(0, 0.5] s")
    need(0 < fs.command_timeout_s <= 0.3, "failsafe.command_timeout_s", fs.command_timeout_s, "(0, 0.3] s")
    need(fs.lost_after_misses >= 1, "failsafe.lost_after_misses", fs.lost_after_misses, ">= 1")
    need(fs.orphan_policy in ("hold", "heal"), "failsafe.orphan_policy", fs.orphan_policy, "'hold' or 'heal'")
    need(fs.rho_sigmas >= 0, "failsafe.rho_sigmas", fs.rho_sigmas, ">= 0")

    # ---- expect (the verdict's limits)
    ex = s.expect
    need(ex.settle_s >= 0, "expect.settle_s", ex.settle_s, ">= 0")
    need(ex.settle_tol_m > 0, "expect.settle_tol_m", ex.settle_tol_m, "> 0")
    if ex.settle_phi_tol_rad is not None:
        need(0 < ex.settle_phi_tol_rad <= math.pi, "expect.settle_phi_tol_rad", ex.settle_phi_tol_rad,
             "(0, pi] or absent (not judged)")
    if ex.rho_min_m is not None:
        need(ex.rho_min_m >= 0, "expect.rho_min_m", ex.rho_min_m, ">= 0 or absent (control.rho_min_m)")
    need(ex.recover_s > 0, "expect.recover_s", ex.recover_s, "> 0")
    need(ex.recover_tol_m > 0, "expect.recover_tol_m", ex.recover_tol_m, "> 0")
    # ---- fault plan
    for i, f in enumerate(s.faults):
        _validate_fault(s, i, f, bad, need)
    # ---- bus
    if not s.bus.swarm or any(c in s.bus.swarm for c in "/*$?#"):
        raise bad(f"bus.swarm must be a non-empty key chunk without / * $ ? #, got {s.bus.swarm!r}")
    if s.bus.key_file is not None:
        need(bool(s.bus.key_file), "bus.key_file", s.bus.key_file, "a non-empty path or absent")
    return s


_LINK_ONLY = ("key", "src", "dst", "p", "delay_s", "jitter_s", "groups")


def _validate_fault(s: Scenario, i: int, f: FaultSpec, bad: Any, need: Any) -> None:
    where = f"faults[{i}]"
    need(f.action in FAULT_ACTIONS, f"{where}.action", f.action, "one of " + ", ".join(FAULT_ACTIONS))
    need(f.at_s >= 0, f"{where}.at_s", f.at_s, ">= 0 (simulation seconds)")
    if f.is_link:
        need(f.target == "", f"{where}.target", f.target,
             "empty for a link fault (it selects frames with key, from/src, to/dst, or groups)")
        try:
            f.link_fault()
        except ValueError as e:
            raise bad(f"{where}: {e}") from None
        return
    defaults = FaultSpec(0.0, "kill")
    for name in _LINK_ONLY:
        if getattr(f, name) != getattr(defaults, name):
            raise bad(f"{where}.{name} applies to link faults only (action {f.action!r})")
    kind = f.target_kind()
    allowed = _TARGET_ACTIONS.get(kind)
    if allowed is None:
        raise bad(f"{where}.target = {f.target!r} outside its range: world, leader, robot:N, robots:A-B, "
                  "robots:A,B,..., recorder or router")
    try:
        ids = f.robot_ids(s)
    except ValueError as e:
        raise bad(f"{where}.target = {f.target!r}: {e}") from None
    known = {r.id for r in s.robots}
    for rid in ids:
        need(rid in known, f"{where}.target", f.target, f"robots of the scenario (ids {sorted(known)})")
    need(f.action in allowed, f"{where}.action", f.action, f"for target {kind}: one of {', '.join(allowed)}")
    if f.action in ("stop", "restart"):
        need(f.duration_s > 0, f"{where}.duration_s", f.duration_s, f"> 0 (how long {f.action} lasts)")
    elif f.action == "misconfigure":
        need(f.duration_s >= 0, f"{where}.duration_s", f.duration_s, ">= 0 (0: for good; > 0: the right key back after it)")
    else:
        need(f.duration_s == 0, f"{where}.duration_s", f.duration_s, f"0 ({f.action} is instantaneous)")


# ---- dict <-> dataclass -------------------------------------------------------------------------


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path)
            except ScenarioError as e:
                errors.append(str(e))
        raise ScenarioError(errors[0] if errors else f"{path}: unexpected value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ScenarioError(f"{path}: must be one of {list(args)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f"{path}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ScenarioError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{path}: expected a number, got {value!r}")
        f = float(value)
        if not math.isfinite(f):
            raise ScenarioError(f"{path}: must be finite, got {value!r}")
        return f
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path}: expected a string, got {value!r}")
        return value
    raise ScenarioError(f"{path}: unsupported type {tp!r}")  # pragma: no cover


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, dict):
        raise ScenarioError(f"{path or 'scenario'}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        raise ScenarioError(
            f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(where + k for k in unknown)}"
            f" (allowed in {path or 'the top level'}: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], sub)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"missing required key {sub}")
    return cls(**kwargs)


def _fault_aliases(data: Any) -> Any:
    """``[[faults]]`` as docs/faults.md writes them: ``from``/``to`` for ``src``/``dst`` (Python
    keywords cannot be field names), and a single system id for a list of one."""
    if not isinstance(data, dict) or not isinstance(data.get("faults"), list):
        return data
    entries = []
    for i, e in enumerate(data["faults"]):
        if isinstance(e, dict):
            e = dict(e)
            for alias, name in (("from", "src"), ("to", "dst")):
                if alias in e:
                    if name in e:
                        raise ScenarioError(f"faults[{i}]: both {alias} and {name} (the same key)")
                    e[name] = e.pop(alias)
                if isinstance(e.get(name), int) and not isinstance(e.get(name), bool):
                    e[name] = [e[name]]
        entries.append(e)
    return {**data, "faults": entries}


def from_dict(data: dict[str, Any]) -> Scenario:
    """Build and validate a Scenario from plain data (as parsed from TOML or msgpack)."""
    return _validate(_build(Scenario, _fault_aliases(data), ""))


def to_dict(s: Scenario) -> dict[str, Any]:
    """Plain-data form (lists instead of tuples) that `from_dict` reads back to an equal Scenario."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        return v

    return plain(s)


def loads(text: str, source: str = "<string>") -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: not valid TOML: {e}") from None
    try:
        return from_dict(data)
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None


def load(path: str | Path) -> Scenario:
    """Load a scenario from a TOML file path, or a shipped scenario by name (e.g. 'paper_2lm')."""
    p = Path(path)
    if not p.exists() and not p.suffix and (SCENARIO_DIR / f"{p}.toml").exists():
        p = SCENARIO_DIR / f"{p}.toml"
    if not p.is_file():
        raise ScenarioError(
            f"scenario file not found: {path} (shipped scenarios: {', '.join(shipped())})"
        )
    return loads(p.read_text(encoding="utf-8"), source=str(p))


def shipped() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def shipped_path(name: str) -> Path:
    return SCENARIO_DIR / f"{name}.toml"


def to_msgpack(s: Scenario) -> bytes:
    return msgpack.packb(to_dict(s), use_bin_type=True)


def from_msgpack(payload: bytes) -> Scenario:
    try:
        data = msgpack.unpackb(payload, raw=False)
    except Exception as e:  # msgpack raises several unrelated types
        raise ScenarioError(f"scenario payload is not valid msgpack: {e}") from None
    return from_dict(data)


def load_fault_plan(path: str | Path) -> dict[str, Any]:
    """A ``--faults FILE``: its parsed TOML (``[[faults]]`` and optionally ``seed``), for
    :meth:`Scenario.with_faults`. ScenarioError if the file is missing or not TOML."""
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"fault plan not found: {path}")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{path}: cannot read: {e}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # finite (the loader refuses the rest); repr reads back bit for bit
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise TypeError(f"no TOML form for {v!r}")  # pragma: no cover


def to_toml(s: Scenario) -> str:
    """The scenario as a TOML file that :func:`loads` reads back to an equal Scenario (absent =
    None). The launcher writes the scenario with its overrides and fault plan this way, for the
    world to serve."""
    d = to_dict(s)
    top, tables, arrays = [], [], []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append(f"\n[{k}]")
            tables += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                arrays.append(f"\n[[{k}]]")
                arrays += [f"{kk} = {_toml_value(vv)}" for kk, vv in x.items() if vv is not None]
        else:
            top.append(f"{k} = {_toml_value(v)}")
    return "\n".join(top + tables + arrays) + "\n"
