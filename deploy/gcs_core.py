"""The ground-station bridge's pure part: what a robot's state means to a MAVLink ground station.

No bus, no socket, no clock of its own (times are passed in): mode mapping, the geometry that
turns the robots' estimates into positions, the flat-earth map origin, the endpoint and origin
parsers, the per-system senders, and :class:`SwarmView` (what the bridge knows of each robot and
the STATUSTEXT lines its changes make). ``deploy/gcs.py`` is the process around it; docs/gcs.md
says what each message carries.

Frames. The world frame is x, y (m), theta counter-clockwise from x (docs/conventions.md). On the
GCS side x is East and y is North, so LOCAL_POSITION_NED has x = north = y, y = east = x, z = 0,
and the NED yaw (clockwise from north) is pi/2 - theta.

A follower's position comes from its own estimate (rho, phi, alpha) to its leader and its leader's
pose (the leader's own estimate, or composed the same way up the chain), at the same step:

    theta_f = theta_l - alpha,   p_f = p_l - rho (cos(theta_f + phi), sin(theta_f + phi))

(phi is the leader's bearing in the follower's frame, alpha = theta_l - theta_f; conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

from protocol.angles import wrap_f
from protocol.messages import FormationMode

__all__ = [
    "ROVER_MODES", "VehicleMode", "vehicle_mode", "requested_hold", "follower_pose", "ned", "Origin",
    "parse_origin", "Endpoint", "parse_endpoint", "EstimateBook", "SystemSenders", "SwarmView", "Text",
    "PendingCommand", "CommandBook", "mission_point", "MissionUpload",
]

# --------------------------------------------------------------------------- modes

# ArduRover's custom mode numbers: MAVProxy and QGroundControl name a GROUND_ROVER's custom_mode
# from this table (pymavlink mavutil.mode_mapping_rover), so the robots' modes are shown by name.
ROVER_MANUAL = 0
ROVER_HOLD = 4
ROVER_FOLLOW = 6
ROVER_AUTO = 10
ROVER_GUIDED = 15
ROVER_INITIALISING = 16
ROVER_MODES = {ROVER_MANUAL: "MANUAL", ROVER_HOLD: "HOLD", ROVER_FOLLOW: "FOLLOW", ROVER_AUTO: "AUTO",
               ROVER_GUIDED: "GUIDED", ROVER_INITIALISING: "INITIALISING"}
DRIVE_MODES = (ROVER_FOLLOW, ROVER_AUTO, ROVER_GUIDED)
"""Custom modes a GCS may ask for to resume a held robot (a leader shows AUTO, a follower FOLLOW)."""

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_POWEROFF = 7

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4


class VehicleMode(NamedTuple):
    """What a robot's HEARTBEAT says: ``name`` is the project's (FORMATION, HOLD, FAILSAFE,
    WAITING, STOPPED), ``custom_mode`` the ArduRover number a GCS names."""

    name: str
    custom_mode: int
    base_mode: int
    system_status: int


def vehicle_mode(mode: FormationMode, leader: bool) -> VehicleMode:
    """The HEARTBEAT fields of a robot in ``mode``.

    FORMATION (OK, COASTING): a leader AUTO (it drives its profile or waypoints), a follower FOLLOW;
    armed, ACTIVE. HOLD (the operator's): HOLD, armed, ACTIVE. FAILSAFE: HOLD, armed, CRITICAL (the
    GCS sees a critical vehicle in HOLD, and a STATUSTEXT names the failsafe). WAITING:
    INITIALISING, disarmed, STANDBY. STOPPED (end of run): HOLD, disarmed, POWEROFF.
    """
    c = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    armed = c | MAV_MODE_FLAG_SAFETY_ARMED
    if mode in (FormationMode.OK, FormationMode.COASTING):
        if leader:
            return VehicleMode("FORMATION", ROVER_AUTO, armed | MAV_MODE_FLAG_AUTO_ENABLED, MAV_STATE_ACTIVE)
        return VehicleMode("FORMATION", ROVER_FOLLOW, armed | MAV_MODE_FLAG_GUIDED_ENABLED, MAV_STATE_ACTIVE)
    if mode == FormationMode.HOLD:
        return VehicleMode("HOLD", ROVER_HOLD, armed, MAV_STATE_ACTIVE)
    if mode == FormationMode.FAILSAFE:
        return VehicleMode("FAILSAFE", ROVER_HOLD, armed, MAV_STATE_CRITICAL)
    if mode == FormationMode.WAITING:
        return VehicleMode("WAITING", ROVER_INITIALISING, c, MAV_STATE_STANDBY)
    return VehicleMode("STOPPED", ROVER_HOLD, c, MAV_STATE_POWEROFF)


def requested_hold(custom_mode: int) -> bool | None:
    """What a GCS's mode request means: True hold (HOLD), False resume (FOLLOW, AUTO, GUIDED), None
    a mode this swarm does not have (answered MAV_RESULT_UNSUPPORTED)."""
    if custom_mode == ROVER_HOLD:
        return True
    if custom_mode in DRIVE_MODES:
        return False
    return None


def holding(mode: FormationMode) -> bool:
    """True if a robot in ``mode`` stands still (v = w = 0) whatever its controller says."""
    return mode in (FormationMode.HOLD, FormationMode.FAILSAFE, FormationMode.STOPPED)


# --------------------------------------------------------------------------- geometry

Pose = tuple[float, float, float]


def follower_pose(leader: Pose, rho: float, phi: float, alpha: float) -> Pose:
    """A follower's (x, y, theta) from its leader's pose and its relative estimate (module docstring)."""
    xl, yl, thl = leader
    thf = wrap_f(thl - alpha)
    b = thf + phi
    return (xl - rho * math.cos(b), yl - rho * math.sin(b), thf)


def ned(pose: Pose) -> tuple[float, float, float]:
    """(north, east, yaw) of a world-frame pose: north = y, east = x, yaw = pi/2 - theta in [-pi, pi)."""
    x, y, th = pose
    return (y, x, wrap_f(math.pi / 2 - th))


_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True)
class Origin:
    """The map position of the world frame's (0, 0): degrees, degrees, metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def geodetic(self, north: float, east: float) -> tuple[float, float]:
        """(lat, lon) in degrees of a point ``north``, ``east`` metres from the origin (local tangent
        plane, WGS84 radii of curvature at the origin: millimetres over a few hundred metres)."""
        phi = math.radians(self.lat_deg)
        s2 = math.sin(phi) ** 2
        r_n = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * s2)  # prime vertical
        r_m = r_n * (1.0 - _WGS84_E2) / (1.0 - _WGS84_E2 * s2)  # meridian
        lat = self.lat_deg + math.degrees(north / r_m)
        lon = self.lon_deg + math.degrees(east / (r_n * max(math.cos(phi), 1e-9)))
        return lat, (lon + 180.0) % 360.0 - 180.0

    def local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) in metres of a point: the inverse of :meth:`geodetic`."""
        phi = math.radians(self.lat_deg)
        s2 = math.sin(phi) ** 2
        r_n = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * s2)
        r_m = r_n * (1.0 - _WGS84_E2) / (1.0 - _WGS84_E2 * s2)
        dlon = (lon_deg - self.lon_deg + 180.0) % 360.0 - 180.0
        return (math.radians(lat_deg - self.lat_deg) * r_m, math.radians(dlon) * r_n * max(math.cos(phi), 1e-9))


DEFAULT_ORIGIN = Origin(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich): ground stations open their map there."""


def parse_origin(text: str) -> Origin:
    """``LAT,LON[,ALT]`` (degrees, degrees, metres); ValueError naming what is wrong."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) not in (2, 3):
        raise ValueError(f"bad origin {text!r}: expected LAT,LON or LAT,LON,ALT (degrees, degrees, metres)")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"bad origin {text!r}: LAT,LON[,ALT] must be numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"bad origin {text!r}: values must be finite")
    if not -90.0 < vals[0] < 90.0:
        raise ValueError(f"bad origin {text!r}: latitude must be in (-90, 90)")
    if not -180.0 <= vals[1] <= 180.0:
        raise ValueError(f"bad origin {text!r}: longitude must be in [-180, 180]")
    return Origin(*vals)


class Endpoint(NamedTuple):
    kind: str  # udpout udpin tcp tcpin
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


ENDPOINT_KINDS = {"udpout": "send to a GCS that listens (QGroundControl, mavproxy --master=udpin:...)",
                  "udpin": "listen; a GCS sends first (mavproxy --master=udpout:...)",
                  "tcp": "connect to a GCS's TCP server", "tcpin": "listen for a GCS's TCP connection"}


def parse_endpoint(text: str) -> Endpoint:
    """``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``tcp:HOST:PORT`` or ``tcpin:HOST:PORT``;
    ValueError naming what is wrong."""
    kind, sep, rest = str(text).partition(":")
    host, sep2, port_s = rest.rpartition(":")
    if not sep or not sep2 or kind not in ENDPOINT_KINDS:
        raise ValueError(f"bad GCS endpoint {text!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT "
                         "or tcpin:HOST:PORT")
    if not host or any(c.isspace() for c in host):
        raise ValueError(f"bad GCS endpoint {text!r}: no host")
    if not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
        raise ValueError(f"bad GCS endpoint {text!r}: port must be in 1..65535")
    return Endpoint(kind, host, int(port_s))


# --------------------------------------------------------------------------- estimates

class EstimateBook:
    """The robots' own estimates by step, and the positions they imply.

    ``own[rid][k]``: a robot's estimate of its own pose (the leader's POSE_ESTIMATE);
    ``rel[rid][k]``: a follower's (leader_id, rho, phi, alpha) (RELATIVE_STATE_ESTIMATE). A
    follower's pose at step k is composed from its leader's pose at the same step k (the leader's
    own, or composed in turn), so every position shown is of one step. The last ``keep`` steps of
    each robot are kept.
    """

    def __init__(self, keep: int = 256) -> None:
        self.keep = keep
        self.own: dict[int, dict[int, Pose]] = {}
        self.rel: dict[int, dict[int, tuple[int, float, float, float]]] = {}

    def _put(self, book: dict, rid: int, step: int, value: Any) -> None:
        d = book.setdefault(rid, {})
        d[step] = value
        if len(d) > self.keep + 64:  # prune in batches
            for k in sorted(d)[:-self.keep]:
                del d[k]

    def pose_estimate(self, rid: int, step: int, x: float, y: float, theta: float) -> None:
        self._put(self.own, rid, step, (x, y, theta))

    def relative_estimate(self, rid: int, step: int, leader_id: int, rho: float, phi: float, alpha: float) -> None:
        self._put(self.rel, rid, step, (leader_id, rho, phi, alpha))

    def pose_at(self, rid: int, step: int, _depth: int = 0) -> Pose | None:
        """Robot ``rid``'s pose at ``step`` as the robots estimate it, or None if not known."""
        p = self.own.get(rid, {}).get(step)
        if p is not None:
            return p
        r = self.rel.get(rid, {}).get(step)
        if r is None or _depth > 250:  # a cycle cannot happen in a scenario tree; guard anyway
            return None
        lead = self.pose_at(r[0], step, _depth + 1)
        if lead is None:
            return None
        return follower_pose(lead, r[1], r[2], r[3])

    def newest(self, rid: int, look_back: int = 64) -> tuple[int, Pose] | None:
        """The newest step of ``rid`` whose pose is known (looking back ``look_back`` of its steps)."""
        steps = set(self.own.get(rid, ())) | set(self.rel.get(rid, ()))
        for k in sorted(steps, reverse=True)[:look_back]:
            p = self.pose_at(rid, k)
            if p is not None:
                return k, p
        return None


# --------------------------------------------------------------------------- GCS-side senders

class SystemSenders:
    """One pymavlink ``MAVLink`` encoder per system id on the GCS link, all writing to ``file``
    (anything with ``write(bytes)``, e.g. a mavutil connection): each system numbers its own frames,
    as a GCS counts them (one 8-bit sequence per system and component), however their frames
    interleave. ``mav_module`` is the GCS-side dialect (pymavlink.dialects.v20.ardupilotmega);
    ``setup(mav)`` is applied to each new encoder (signing)."""

    def __init__(self, mav_module: Any, file: Any, compid: int = 1,
                 setup: Callable[[Any], None] | None = None) -> None:
        self.mod = mav_module
        self.file = file
        self.compid = compid
        self.setup = setup
        self.by_system: dict[int, Any] = {}
        self.sent: dict[int, int] = {}

    def __getitem__(self, sysid: int) -> Any:
        mav = self.by_system.get(sysid)
        if mav is None:
            mav = self.by_system[sysid] = self.mod.MAVLink(self.file, srcSystem=sysid, srcComponent=self.compid)
            if self.setup is not None:
                self.setup(mav)
        return mav

    def send(self, sysid: int, msg: Any) -> None:
        self[sysid].send(msg)
        self.sent[sysid] = self.sent.get(sysid, 0) + 1


# --------------------------------------------------------------------------- the swarm as the GCS sees it

class Text(NamedTuple):
    """A STATUSTEXT to send from system ``sysid``."""

    sysid: int
    severity: int
    text: str


@dataclass
class RobotView:
    """What the bridge knows of one robot (all from the robot's own frames)."""

    rid: int
    leader: bool
    leader_id: int | None
    mode: FormationMode | None = None
    alive: bool = False  # its liveliness token is up
    last_heard: float | None = None  # bridge time of its newest frame
    status: Any = None  # its newest AGENT_STATUS
    cmd: tuple[int, float, float] | None = None  # (step, v, w): its newest command
    announced: bool = False
    gone_at: float | None = None  # when its token vanished (its STATUSTEXT waits for a last status)


_MODE_TEXT = {
    FormationMode.OK: (MAV_SEVERITY_INFO, "FORMATION: driving"),
    FormationMode.COASTING: (MAV_SEVERITY_WARNING, "COASTING: inputs stale"),
    FormationMode.FAILSAFE: (MAV_SEVERITY_CRITICAL, "FAILSAFE: holding (v = w = 0)"),
    FormationMode.WAITING: (MAV_SEVERITY_INFO, "WAITING for the world"),
    FormationMode.STOPPED: (MAV_SEVERITY_INFO, "STOPPED: the run is over"),
    FormationMode.HOLD: (MAV_SEVERITY_NOTICE, "HOLD: by the operator"),
}

_FAULT_ACTIONS = ("kill", "term", "stop", "restart", "clone", "misconfigure", "drop", "delay", "duplicate",
                  "reorder", "corrupt", "partition")
_FAULT_TARGETS = ("robot", "world", "recorder", "router", "link")


class SwarmView:
    """Robots as a GCS should see them: who is shown, in which mode, and the STATUSTEXT lines their
    changes make. ``robots``: (id, is_leader, leader_id) of the scenario's robots; only these are
    ever shown (the world, recorder, launcher and bridge never are). ``silence_s``: a robot whose
    token is up but that has sent nothing for this long is no longer shown (a hung process)."""

    def __init__(self, robots: list[tuple[int, bool, int | None]], silence_s: float = 3.0,
                 gone_grace_s: float = 0.5) -> None:
        self.robots = {rid: RobotView(rid, lead, lid) for rid, lead, lid in robots}
        self.silence_s = silence_s
        self.gone_grace_s = gone_grace_s

    def heard(self, sysid: int, now: float) -> None:
        r = self.robots.get(sysid)
        if r is not None:
            r.last_heard = now

    def shown(self, now: float) -> list[int]:
        """Robots to send HEARTBEAT and telemetry for: token up and heard from recently."""
        return [r.rid for r in self.robots.values()
                if r.alive and r.last_heard is not None and now - r.last_heard <= self.silence_s]

    def set_mode(self, sysid: int, mode: FormationMode, now: float) -> list[Text]:
        """A robot reports ``mode`` (AGENT_STATUS or HEARTBEAT): the STATUSTEXT of a change."""
        r = self.robots.get(sysid)
        if r is None:
            return []
        self.heard(sysid, now)
        out = self._announce(r)
        if mode != r.mode:
            sev, text = _MODE_TEXT.get(mode, (MAV_SEVERITY_INFO, f"mode {int(mode)}"))
            if r.mode is not None or mode not in (FormationMode.WAITING, FormationMode.OK):
                out.append(Text(sysid, sev, f"robot {sysid} {text}"))
            r.mode = mode
        return out

    def _announce(self, r: RobotView) -> list[Text]:
        if r.announced:
            return []
        r.announced = True
        what = "leader" if r.leader else f"follower of {r.leader_id}"
        return [Text(r.rid, MAV_SEVERITY_INFO, f"robot {r.rid} ({what}) on the bus")]

    def set_alive(self, sysid: int, alive: bool, now: float) -> list[Text]:
        """The robot's liveliness token appeared or vanished. A vanished one is named by :meth:`due`
        ``gone_grace_s`` later: its last AGENT_STATUS (STOPPED at the end of a run) may come after."""
        r = self.robots.get(sysid)
        if r is None or alive == r.alive:
            return []
        r.alive = alive
        r.gone_at = None if alive else now
        return []

    def due(self, now: float) -> list[Text]:
        """STATUSTEXT of robots gone ``gone_grace_s`` ago: exited after the run, or LOST."""
        out = []
        for r in self.robots.values():
            if r.gone_at is not None and now - r.gone_at >= self.gone_grace_s:
                r.gone_at = None
                if r.mode == FormationMode.STOPPED:
                    out.append(Text(r.rid, MAV_SEVERITY_INFO, f"robot {r.rid} exited"))
                else:
                    out.append(Text(r.rid, MAV_SEVERITY_CRITICAL, f"robot {r.rid} LOST: its process is gone"))
        return out

    def fault(self, action: int, phase: int, target_kind: int, target_system: int, index: int,
              now: float) -> list[Text]:
        """A FAULT_EVENT of the launcher's plan: from the robot it targets, else from every robot shown."""
        a = _FAULT_ACTIONS[action] if 0 <= action < len(_FAULT_ACTIONS) else str(action)
        t = _FAULT_TARGETS[target_kind] if 0 <= target_kind < len(_FAULT_TARGETS) else str(target_kind)
        what = f"robot {target_system}" if t == "robot" else t
        text = f"FAULT {index}: {a} {what} {'start' if phase == 0 else 'end'}"
        if t == "robot" and target_system in self.robots:
            return [Text(target_system, MAV_SEVERITY_WARNING, text)]
        return [Text(rid, MAV_SEVERITY_WARNING, text) for rid in self.shown(now)]


# --------------------------------------------------------------------------- commands

@dataclass
class PendingCommand:
    """A GCS's hold/resume request to one robot, waiting for the robot to report the mode."""

    rid: int
    hold: bool
    command: int  # the command id the COMMAND_ACK names (MAV_CMD_DO_SET_MODE, 11 for SET_MODE, ...)
    gcs: tuple[int, int]  # (sysid, compid) of the GCS that asked: the ACK's target
    deadline: float


@dataclass
class CommandBook:
    """Hold/resume requests waiting for their robot's confirmation (its reported mode), answered with
    COMMAND_ACK: ACCEPTED when the robot reports HOLD (or a failsafe: it stands still) for a hold,
    or a driving mode for a resume; FAILED when it has not within ``timeout_s``;
    TEMPORARILY_REJECTED at once for a robot not on the bus."""

    timeout_s: float = 2.0
    pending: list[PendingCommand] = field(default_factory=list)

    def request(self, view: SwarmView, target: int, hold: bool, command: int, gcs: tuple[int, int],
                now: float) -> tuple[list[int], list[tuple[int, int, int, tuple[int, int]]]]:
        """(robots to send OPERATOR_HOLD for, immediate ACKs (rid, command, result, gcs)). ``target``
        0 is every robot shown; a target that is not a robot of the swarm gets nothing (not ours)."""
        shown = view.shown(now)
        if target == 0:
            rids = shown
        elif target in view.robots:
            rids = [target]
        else:
            return [], []
        acks, send = [], []
        for rid in rids:
            if rid not in shown:
                acks.append((rid, command, MAV_RESULT_TEMPORARILY_REJECTED, gcs))
                continue
            send.append(rid)
            self.pending = [p for p in self.pending if not (p.rid == rid and p.gcs == gcs)]
            self.pending.append(PendingCommand(rid, hold, command, gcs, now + self.timeout_s))
        return send, acks + self.resolve(view, now)

    def resolve(self, view: SwarmView, now: float) -> list[tuple[int, int, int, tuple[int, int]]]:
        """ACKs of the requests whose robot now reports the asked mode, or whose time is up."""
        out, keep = [], []
        for p in self.pending:
            mode = view.robots[p.rid].mode
            done = mode is not None and (holding(mode) if p.hold else mode in (FormationMode.OK,
                                                                                FormationMode.COASTING))
            if done:
                out.append((p.rid, p.command, MAV_RESULT_ACCEPTED, p.gcs))
            elif now >= p.deadline:
                out.append((p.rid, p.command, MAV_RESULT_FAILED, p.gcs))
            else:
                keep.append(p)
        self.pending = keep
        return out


# --------------------------------------------------------------------------- missions

MAV_CMD_NAV_WAYPOINT = 16
GLOBAL_FRAMES = (0, 3, 5, 6, 10, 11)  # MAV_FRAME_GLOBAL(_INT), _RELATIVE_ALT(_INT), _TERRAIN_ALT(_INT)
MAV_FRAME_LOCAL_NED = 1
MAV_MISSION_ACCEPTED = 0
MAV_MISSION_UNSUPPORTED_FRAME = 2
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_NO_SPACE = 4
MAV_MISSION_OPERATION_CANCELLED = 15


def mission_point(origin: Origin, frame: int, x: float, y: float, scaled: bool) -> tuple[float, float] | None:
    """A mission item's position in the world frame (x east, y north), or None for a frame this
    swarm does not fly. ``scaled``: MISSION_ITEM_INT (lat/lon in 1e-7 degrees, local metres x 1e4)
    rather than MISSION_ITEM (degrees, metres)."""
    if frame in GLOBAL_FRAMES:
        k = 1e-7 if scaled else 1.0
        north, east = origin.local(x * k, y * k)
        return (east, north)
    if frame == MAV_FRAME_LOCAL_NED:
        k = 1e-4 if scaled else 1.0
        return (y * k, x * k)  # x north, y east
    return None


@dataclass
class MissionUpload:
    """One GCS's mission upload to the leader ``rid`` (MISSION_COUNT, then MISSION_REQUEST_INT /
    MISSION_ITEM_INT per item, then MISSION_ACK), as a pure state machine: :meth:`item` takes each
    item and says what to send next. ``skip_home``: item 0 is ArduPilot's home position (with
    ``--autopilot ardupilotmega``), not a waypoint. Items other than NAV_WAYPOINT are skipped."""

    rid: int
    gcs: tuple[int, int]
    count: int
    origin: Origin
    skip_home: bool = False
    mission_type: int = 0
    deadline: float = 0.0
    retries: int = 0
    next_seq: int = 0
    points: list[tuple[float, float]] = field(default_factory=list)
    skipped: int = 0

    def item(self, seq: int, frame: int, command: int, x: float, y: float, scaled: bool) -> tuple[str, int]:
        """("request", seq) to ask for (the next one, or again the expected one), ("done", 0) when the
        last is in (``points`` is the mission), ("fail", MAV_MISSION_RESULT) to abort with that ACK."""
        if seq != self.next_seq:
            return ("request", self.next_seq)
        if not (self.skip_home and seq == 0):
            if command == MAV_CMD_NAV_WAYPOINT:
                p = mission_point(self.origin, frame, x, y, scaled)
                if p is None:
                    return ("fail", MAV_MISSION_UNSUPPORTED_FRAME)
                if not all(math.isfinite(v) for v in p):
                    return ("fail", MAV_MISSION_UNSUPPORTED)
                self.points.append(p)
            else:
                self.skipped += 1
        self.next_seq += 1
        self.retries = 0
        return ("done", 0) if self.next_seq >= self.count else ("request", self.next_seq)
