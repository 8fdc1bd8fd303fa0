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

from protocol.errors import ScenarioError
from protocol.faultspec import FAULT_ACTIONS, LINK_FAULT_ACTIONS, PROCESS_FAULT_ACTIONS, FaultSpec, load_fault_plan
from protocol.scenario_check import validate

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
    # Waypoints: above this position sd (sqrt(P_xx + P_yy) of the leader's estimate) the leader
    # scales v and w by slow_sigma / sd, down to min_speed_ratio: same path, slower, while it is
    # unsure where it is (agents/leader/core.py waypoint_command).
    waypoint_slow_sigma_m: float = 0.3
    waypoint_min_speed_ratio: float = 0.25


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
    # The spread (m/s, rad/s) of a leader command the follower did not hear (a gap its history
    # could not fill, a restart without it), as an offset that lasts the whole gap plus one more
    # per unknown_input_hold_s of it: it grows the covariance so the estimate says how little it
    # knows (RelativeUKF.predict_gap; docs/follower.md has the measurements).
    unknown_input_sd: tuple[float, float] = (0.25, 0.5)
    unknown_input_hold_s: float = 0.5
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
    # Yield: a follower whose leader is behind it (cos phi beyond -cos_phi_min on the wrong side of
    # the singular band, e.g. it starts ahead) drives at this share of its leader's speed, aligned
    # with its leader's heading and out of its path, until the leader has passed (docs/follower.md).
    yield_speed_ratio: float = 0.5


@dataclass(frozen=True, slots=True)
class BusSpec:
    swarm: str = "formation"
    signing: bool = True
    key_file: str | None = None
    # Robots publish their estimate (POSE_ESTIMATE, RELATIVE_STATE_ESTIMATE) on every this-many-th
    # step: only the recorder (and a healing orphan, which reads the newest) needs them, and at
    # scale they are a quarter of the bus's deliveries (docs/scale.md). The log and the report
    # then have estimates on those steps only.
    estimate_every_steps: int = 1  # >= 1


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
    # The way back: a follower that resumes after a loss (its leader back, a gap in its input, a
    # restart, a heal) is behind a formation that drove on. Until its range estimate is within
    # recover_within_m of its set point it closes the gap with range gain recover_k1 instead of
    # control.k1 (the paper's 0.85 1/s needs 4-6 s for a 1.2 m gap); v stays within control.v_max_mps.
    recover_k1: float = 2.5  # >= control.k1, 1/s
    recover_within_m: float = 0.02  # > 0
    # ... and has stayed there for recover_dwell_s: a follower whose own leader is still catching
    # up is within tolerance at first, then falls behind as its leader speeds up.
    recover_dwell_s: float = 0.5  # >= 0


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
        return s if s is self else validate(s)  # e.g. a --duration shorter than one step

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
    return validate(_build(Scenario, _fault_aliases(data), ""))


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
