"""Every Zenoh key expression of the project. No other module writes a ``"swarm/..."`` string.

Shape: ``swarm/<swarm>/<sysid>/<topic>``, where ``<sysid>`` is the system the data is
*about* (the robot observed or commanded), and the MAVLink frame header carries the
sender. Roles and who publishes what:

=====================================  ==================  ========================  ===============
key                                    payload             published by (sender)     read by
=====================================  ==================  ========================  ===============
``swarm/<s>/250/tick``                 FORMATION_TICK      world (250)               recorder, leader*
``swarm/<s>/<id>/bearing``             LANDMARK_BEARING    world (250)               robot <id>
``swarm/<s>/<id>/relobs``              RELATIVE_OBSERV.    world (250)               follower <id>
``swarm/<s>/<id>/cmd``                 UNICYCLE_COMMAND    robot <id>                world, followers
``swarm/<s>/<id>/estimate``            POSE_/REL_STATE_E.  robot <id>                recorder
``swarm/<s>/<id>/status``              AGENT_STATUS        robot <id>                launcher, rec.
``swarm/<s>/<id>/heartbeat``           HEARTBEAT           every process <id>        everyone
``swarm/<s>/252/fault``                FAULT_EVENT         launcher (252)            recorder/report
``swarm/<s>/253/operator``             OPERATOR_HOLD       GCS bridge (253)          every robot
``swarm/<s>/253/mission``              LEADER_WAYPOINTS    GCS bridge (253)          the leader
``swarm/<s>/truth/<id>``               TRUE_POSES (**)     world (250)               recorder/report
``swarm/<s>/alive/<id>``               liveliness token    process <id>              launcher, world
``swarm/<s>/scenario``                 queryable (msgpack) world / launcher          agents at start
=====================================  ==================  ========================  ===============

(*) a leader without landmarks; every other robot starts a step on its own sensing.
(**) one frame per step per group of up to 10 robots (scenario order), on the key of the
group's first robot; logs written before TRUE_POSES have one TRUE_POSE per robot on its own key.

Wildcards: :func:`everything` (``swarm/<s>/**``, the recorder), :func:`all_alive`,
:func:`all_truth`, :func:`all_of_topic` (e.g. every robot's ``cmd``).
"""

from __future__ import annotations

import re
from typing import Iterable, NamedTuple

ROOT = "swarm"

WORLD_ID = 250
RECORDER_ID = 251
LAUNCHER_ID = 252
GCS_ID = 253
"""The ground-station bridge (deploy/gcs.py): its frames on the bus, and the operator's requests."""
MIN_ROBOT_ID = 1
MAX_ROBOT_ID = 249
"""Robots use system ids 1..249 (the scenario's robot ids); 250-253 are infrastructure."""

TOPIC_TICK = "tick"
TOPIC_BEARING = "bearing"
TOPIC_RELOBS = "relobs"
TOPIC_CMD = "cmd"
TOPIC_ESTIMATE = "estimate"
TOPIC_STATUS = "status"
TOPIC_HEARTBEAT = "heartbeat"
TOPIC_FAULT = "fault"
TOPIC_OPERATOR = "operator"
TOPIC_MISSION = "mission"
TOPICS = (TOPIC_TICK, TOPIC_BEARING, TOPIC_RELOBS, TOPIC_CMD, TOPIC_ESTIMATE, TOPIC_STATUS, TOPIC_HEARTBEAT,
          TOPIC_FAULT, TOPIC_OPERATOR, TOPIC_MISSION)
SEG_TRUTH = "truth"
SEG_ALIVE = "alive"
SEG_SCENARIO = "scenario"
SEG_HISTORY = "history"

_SWARM_RE = re.compile(r"^[A-Za-z0-9_\-.]+$")


def _swarm(swarm: str) -> str:
    if not isinstance(swarm, str) or not _SWARM_RE.match(swarm) or swarm in (SEG_TRUTH, SEG_ALIVE):
        raise ValueError(f"swarm name must match {_SWARM_RE.pattern} (got {swarm!r})")
    return swarm


def _sysid(sysid: int) -> int:
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
        raise ValueError(f"system id must be an int in 1..255 (got {sysid!r})")
    return sysid


def _robot(robot_id: int) -> int:
    if isinstance(robot_id, bool) or not isinstance(robot_id, int) or not MIN_ROBOT_ID <= robot_id <= MAX_ROBOT_ID:
        raise ValueError(f"robot id must be an int in {MIN_ROBOT_ID}..{MAX_ROBOT_ID} (got {robot_id!r})")
    return robot_id


_ROLE_NAMES = {WORLD_ID: "world", RECORDER_ID: "recorder", LAUNCHER_ID: "launcher", GCS_ID: "gcs bridge"}


def role_name(sysid: int) -> str:
    """The process behind a system id, for log lines: ``world``, ``recorder``, ``launcher`` or ``robot <id>``."""
    return _ROLE_NAMES.get(sysid, f"robot {sysid}")


def role_names(ids: Iterable[int]) -> str:
    """:func:`role_name` of each id, ascending, comma-separated; ``nobody`` for none."""
    return ", ".join(role_name(i) for i in sorted(ids)) or "nobody"


def prefix(swarm: str) -> str:
    """``swarm/<s>``"""
    return f"{ROOT}/{_swarm(swarm)}"


def topic(swarm: str, sysid: int, name: str) -> str:
    """``swarm/<s>/<sysid>/<name>`` for a topic name in :data:`TOPICS`."""
    if name not in TOPICS:
        raise ValueError(f"unknown topic {name!r}; expected one of {TOPICS}")
    return f"{prefix(swarm)}/{_sysid(sysid)}/{name}"


def tick(swarm: str) -> str:
    """Clock of the world: ``swarm/<s>/250/tick``."""
    return topic(swarm, WORLD_ID, TOPIC_TICK)


def bearing(swarm: str, robot_id: int) -> str:
    """Landmark bearings seen by robot ``robot_id`` (sent by the world)."""
    return topic(swarm, _robot(robot_id), TOPIC_BEARING)


def relobs(swarm: str, robot_id: int) -> str:
    """Relative observation of its leader seen by follower ``robot_id`` (sent by the world)."""
    return topic(swarm, _robot(robot_id), TOPIC_RELOBS)


def cmd(swarm: str, robot_id: int) -> str:
    """Unicycle command of robot ``robot_id`` (sent by that robot)."""
    return topic(swarm, _robot(robot_id), TOPIC_CMD)


def estimate(swarm: str, robot_id: int) -> str:
    """Estimate published by robot ``robot_id`` (POSE_ESTIMATE or RELATIVE_STATE_ESTIMATE)."""
    return topic(swarm, _robot(robot_id), TOPIC_ESTIMATE)


def status(swarm: str, sysid: int) -> str:
    """AGENT_STATUS of process ``sysid``."""
    return topic(swarm, sysid, TOPIC_STATUS)


def heartbeat(swarm: str, sysid: int) -> str:
    """HEARTBEAT of process ``sysid`` (every process, 1 Hz)."""
    return topic(swarm, sysid, TOPIC_HEARTBEAT)


def fault(swarm: str) -> str:
    """The fault plan's events as the launcher executes them: ``swarm/<s>/252/fault``."""
    return topic(swarm, LAUNCHER_ID, TOPIC_FAULT)


def operator(swarm: str) -> str:
    """An operator's hold/resume requests (OPERATOR_HOLD) from the ground-station bridge:
    ``swarm/<s>/253/operator``; every robot reads it."""
    return topic(swarm, GCS_ID, TOPIC_OPERATOR)


def mission(swarm: str) -> str:
    """Missions for a waypoint leader (LEADER_WAYPOINTS) from the ground-station bridge:
    ``swarm/<s>/253/mission``."""
    return topic(swarm, GCS_ID, TOPIC_MISSION)


def truth(swarm: str, robot_id: int) -> str:
    """Truth key ``swarm/<s>/truth/<id>`` (recorder/report only): TRUE_POSES of the group of up to
    10 robots whose first robot is ``robot_id`` (TRUE_POSE of that one robot in older logs)."""
    return f"{prefix(swarm)}/{SEG_TRUTH}/{_robot(robot_id)}"


def alive(swarm: str, sysid: int) -> str:
    """Liveliness token of process ``sysid``: ``swarm/<s>/alive/<id>``."""
    return f"{prefix(swarm)}/{SEG_ALIVE}/{_sysid(sysid)}"


def scenario(swarm: str) -> str:
    """Queryable serving the scenario as msgpack bytes: ``swarm/<s>/scenario``."""
    return f"{prefix(swarm)}/{SEG_SCENARIO}"


def cmd_history(swarm: str, robot_id: int) -> str:
    """Queryable of robot ``robot_id``'s recent UNICYCLE_COMMAND frames, as it signed and sent them
    (concatenated): ``swarm/<s>/history/<id>``. A follower back from a gap asks its leader for the
    commands it missed, so that it predicts across the gap with what the leader really did."""
    return f"{prefix(swarm)}/{SEG_HISTORY}/{_robot(robot_id)}"


def everything(swarm: str) -> str:
    """Every published sample of the swarm (truth included): ``swarm/<s>/**``."""
    return f"{prefix(swarm)}/**"


def all_alive(swarm: str) -> str:
    """Every liveliness token of the swarm: ``swarm/<s>/alive/*``."""
    return f"{prefix(swarm)}/{SEG_ALIVE}/*"


def all_truth(swarm: str) -> str:
    """Every truth key (TRUE_POSES, or TRUE_POSE in older logs): ``swarm/<s>/truth/*``."""
    return f"{prefix(swarm)}/{SEG_TRUTH}/*"


def all_of_topic(swarm: str, name: str) -> str:
    """One topic of every system, e.g. ``swarm/<s>/*/cmd``."""
    if name not in TOPICS:
        raise ValueError(f"unknown topic {name!r}; expected one of {TOPICS}")
    return f"{prefix(swarm)}/*/{name}"


class ParsedKey(NamedTuple):
    swarm: str
    kind: str
    """A topic name of :data:`TOPICS`, or ``truth``, ``alive``, ``history``, ``scenario``."""
    sysid: int | None


def parse(key: str) -> ParsedKey:
    """Inverse of the builders above (for the recorder's channel names and sender checks).

    Raises ValueError for a key that is not one of this module's shapes.
    """
    parts = str(key).split("/")
    try:
        if len(parts) < 3 or parts[0] != ROOT:
            raise ValueError
        swarm = _swarm(parts[1])
        if len(parts) == 3 and parts[2] == SEG_SCENARIO:
            return ParsedKey(swarm, SEG_SCENARIO, None)
        if len(parts) == 4 and parts[2] in (SEG_TRUTH, SEG_ALIVE, SEG_HISTORY):
            return ParsedKey(swarm, parts[2], _sysid(int(parts[3])))
        if len(parts) == 4 and parts[3] in TOPICS and parts[2].isdigit():
            return ParsedKey(swarm, parts[3], _sysid(int(parts[2])))
    except ValueError:
        pass
    raise ValueError(f"not a key of this protocol: {key!r}")


def expected_sender(key: str) -> int | None:
    """System id whose frames are legitimate on ``key`` (None: any sender, e.g. heartbeats of ...).

    tick/bearing/relobs/truth are sent by the world; fault by the launcher; operator and mission
    by the GCS bridge; cmd/estimate/status/heartbeat by the system named in the key.
    """
    p = parse(key)
    if p.kind in (TOPIC_TICK, TOPIC_BEARING, TOPIC_RELOBS, SEG_TRUTH):
        return WORLD_ID
    if p.kind == TOPIC_FAULT:
        return LAUNCHER_ID
    if p.kind in (TOPIC_OPERATOR, TOPIC_MISSION):
        return GCS_ID
    if p.kind in (TOPIC_CMD, TOPIC_ESTIMATE, TOPIC_STATUS, TOPIC_HEARTBEAT, SEG_HISTORY):
        return p.sysid
    return None
