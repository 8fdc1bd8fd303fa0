"""Typed messages of the formation link protocol.

One frozen dataclass per MAVLink message of ``protocol/dialect/formation.xml``
(ids 59000-59099) plus the standard HEARTBEAT. Field names are the wire field
names; units are in the names (``_s``, ``_m``, ``_rad``, ``_mps``, ``_radps``,
``_rad2``). ``step`` is the simulation step index k. Physical quantities that
feed the control loop are Python floats carried as float64 on the wire
(bit-identical round trip); variances/covariances travel as float32.

``target_system`` follows MAVLink: the system the message is about/for (the
observing or commanded robot), which is not necessarily the sender (the frame
header's sysid, see :class:`protocol.mavlink.FrameHeader`).

This module imports nothing but the standard library.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Iterable, Union, get_args

# MAVLink constants used here (values from common.xml/minimal.xml; a test checks them
# against the generated dialect so this module needs no pymavlink import).
MAV_TYPE_GENERIC = 0
MAV_TYPE_GCS = 6
MAV_TYPE_GROUND_ROVER = 10
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_UNINIT = 0
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_EMERGENCY = 6
MAV_STATE_POWEROFF = 7
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAVLINK_VERSION = 3

Covariance6 = tuple[float, float, float, float, float, float]
TRUE_POSES_MAX = 10
"""Entries of one TRUE_POSES frame (the arrays' length; 255 bytes of payload, the MAVLink 2 maximum)."""
Ids10 = tuple[int, int, int, int, int, int, int, int, int, int]
Floats10 = tuple[float, float, float, float, float, float, float, float, float, float]
PoseEntry = tuple[int, float, float, float]
"""(robot_id, x_m, y_m, theta_rad) of one robot."""


class FormationMode(IntEnum):
    """FORMATION_MODE enum of the dialect (AGENT_STATUS.mode)."""

    OK = 0
    COASTING = 1
    FAILSAFE = 2
    WAITING = 3
    STOPPED = 4
    HOLD = 5
    """Held by the operator (:class:`OperatorHold`): v = w = 0, the estimator runs, until resumed."""


class FaultAction(IntEnum):
    """FAULT_ACTION enum of the dialect (FAULT_EVENT.action), in protocol.scenario.FAULT_ACTIONS order."""

    KILL = 0
    TERM = 1
    STOP = 2
    RESTART = 3
    CLONE = 4
    MISCONFIGURE = 5
    DROP = 6
    DELAY = 7
    DUPLICATE = 8
    REORDER = 9
    CORRUPT = 10
    PARTITION = 11


class FaultPhase(IntEnum):
    """FAULT_PHASE enum of the dialect (FAULT_EVENT.phase)."""

    START = 0
    END = 1


class FaultTarget(IntEnum):
    """FAULT_TARGET enum of the dialect (FAULT_EVENT.target_kind)."""

    ROBOT = 0
    WORLD = 1
    RECORDER = 2
    ROUTER = 3
    LINK = 4


@dataclass(frozen=True, slots=True)
class Tick:
    """FORMATION_TICK (59000): world clock, sent after the measurements of step ``step``."""

    MSG_ID: ClassVar[int] = 59000
    step: int
    sim_time_s: float
    dt_s: float


@dataclass(frozen=True, slots=True)
class LandmarkBearing:
    """LANDMARK_BEARING (59001): bearing of landmark ``landmark_id`` seen by robot ``target_system``.

    ``bearing_rad`` is in the robot body frame; ``valid`` is False when out of FOV/range.
    """

    MSG_ID: ClassVar[int] = 59001
    step: int
    target_system: int
    landmark_id: int
    bearing_rad: float
    variance_rad2: float
    valid: bool = True


APPLIED_UNKNOWN, APPLIED_NOTHING, APPLIED_COMMAND = 0, 1, 2


@dataclass(frozen=True, slots=True)
class RelativeObservation:
    """RELATIVE_OBSERVATION (59002): follower ``target_system``'s view of leader ``leader_id``.

    ``applied``: what the world did with this follower from the previous step to this one:
    APPLIED_UNKNOWN (an older world), APPLIED_NOTHING (stopped: lost, not admitted, a failsafe),
    APPLIED_COMMAND (its command of step ``applied_step``: step-1, or older when one was held).

    ``phi_rad``: bearing of the leader in the follower body frame; ``alpha_rad``:
    relative orientation theta_leader - theta_follower (Han et al. 2017).
    """

    MSG_ID: ClassVar[int] = 59002
    step: int
    target_system: int
    leader_id: int
    phi_rad: float
    alpha_rad: float
    variance_phi_rad2: float
    variance_alpha_rad2: float
    valid: bool = True
    # what the world applied to this follower from step-1 to step (its odometry): APPLIED_*
    applied: int = 0
    applied_step: int = 0  # with APPLIED_COMMAND: the step of the command applied
    leader_applied: int = 0  # the same for the observed leader (its odometry, as it would broadcast it)
    leader_applied_step: int = 0


@dataclass(frozen=True, slots=True)
class UnicycleCommand:
    """UNICYCLE_COMMAND (59003): (v, w) of robot ``target_system`` for step ``step``."""

    MSG_ID: ClassVar[int] = 59003
    step: int
    target_system: int
    v_mps: float
    w_radps: float
    # the sender's odometry for its followers: what the world applied to it from step-1 to step,
    # as its observation of step said (APPLIED_*; a follower cut off from the world meanwhile
    # learns from it which of its leader's commands moved it)
    applied: int = 0
    applied_step: int = 0  # with APPLIED_COMMAND: the step of the command applied


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """POSE_ESTIMATE (59004): a robot's estimate of its own pose (leader PF), world frame.

    ``covariance``: upper triangle of the 3x3 covariance of (x, y, theta), row-major
    (xx, xy, xtheta, yy, ytheta, thetatheta), float32 on the wire.
    """

    MSG_ID: ClassVar[int] = 59004
    step: int
    x_m: float
    y_m: float
    theta_rad: float
    covariance: Covariance6
    n_eff: float
    observability_sv: float


@dataclass(frozen=True, slots=True)
class RelativeStateEstimate:
    """RELATIVE_STATE_ESTIMATE (59005): follower's UKF estimate of (rho, phi, alpha) to its leader.

    ``covariance``: upper triangle of the 3x3 covariance of (rho, phi, alpha), row-major.
    """

    MSG_ID: ClassVar[int] = 59005
    step: int
    leader_id: int
    rho_m: float
    phi_rad: float
    alpha_rad: float
    covariance: Covariance6


@dataclass(frozen=True, slots=True)
class AgentStatus:
    """AGENT_STATUS (59006): health and link counters of an agent (uint32 counters)."""

    MSG_ID: ClassVar[int] = 59006
    mode: FormationMode
    rx_frames: int
    rx_rejected: int
    rx_lost: int
    tx_frames: int
    missed_deadlines: int
    last_step: int


@dataclass(frozen=True, slots=True)
class TruePose:
    """TRUE_POSE (59007): ground truth of one robot, for logging/evaluation only.

    The world now sends :class:`TruePoses` (up to 10 robots a frame); kept so older logs still read.
    """

    MSG_ID: ClassVar[int] = 59007
    step: int
    robot_id: int
    x_m: float
    y_m: float
    theta_rad: float


@dataclass(frozen=True, slots=True)
class TruePoses:
    """TRUE_POSES (59008): ground truth of up to 10 robots in one frame, for logging/evaluation only.

    Entries ``0..count-1`` of the arrays are used (robot ``robot_id[i]`` at ``x_m[i]``,
    ``y_m[i]``, ``theta_rad[i]``); the others are 0. The world sends one per group of up to 10
    robots per step, on the truth key of the group's first robot. Build with :meth:`of`, read
    with :meth:`entries`.
    """

    MSG_ID: ClassVar[int] = 59008
    MAX_ENTRIES: ClassVar[int] = TRUE_POSES_MAX
    step: int
    count: int
    robot_id: Ids10
    x_m: Floats10
    y_m: Floats10
    theta_rad: Floats10

    @classmethod
    def of(cls, step: int, entries: Iterable[PoseEntry]) -> "TruePoses":
        """The message of ``entries`` = (robot_id, x_m, y_m, theta_rad) rows, at most 10, padded with zeros."""
        rows = list(entries)
        n = len(rows)
        if n > TRUE_POSES_MAX:
            raise ValueError(f"TRUE_POSES.count: at most {TRUE_POSES_MAX} entries (got {n})")
        pad = TRUE_POSES_MAX - n
        return cls(
            step,
            n,
            tuple([r[0] for r in rows] + [0] * pad),  # type: ignore[arg-type]
            tuple([r[1] for r in rows] + [0.0] * pad),  # type: ignore[arg-type]
            tuple([r[2] for r in rows] + [0.0] * pad),  # type: ignore[arg-type]
            tuple([r[3] for r in rows] + [0.0] * pad),  # type: ignore[arg-type]
        )

    def entries(self) -> list[PoseEntry]:
        """The used entries as (robot_id, x_m, y_m, theta_rad) rows."""
        n = self.count
        return list(zip(self.robot_id[:n], self.x_m[:n], self.y_m[:n], self.theta_rad[:n]))


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """FAULT_EVENT (59009): one event of the fault plan as the launcher executed it, sent by the
    launcher (252) so the recorder logs it. ``action``, ``phase``, ``target_kind`` are the ints of
    :class:`FaultAction`, :class:`FaultPhase`, :class:`FaultTarget`; ``target_system`` the robot
    (0 for another target); ``fault_index`` the entry of ``Scenario.faults``."""

    MSG_ID: ClassVar[int] = 59009
    step: int
    sim_time_s: float
    at_s: float
    fault_index: int
    action: int
    phase: int
    target_kind: int
    target_system: int


@dataclass(frozen=True, slots=True)
class OperatorHold:
    """OPERATOR_HOLD (59010): an operator asks robot ``target_system`` (0: every robot) to hold
    (``hold`` True: v = w = 0, estimator running) or to resume (False). Sent by the ground-station
    bridge (deploy/gcs.py, system 253) on ``keys.operator(s)``; ``request_id`` numbers its requests.
    A robot reports :attr:`FormationMode.HOLD` while it holds."""

    MSG_ID: ClassVar[int] = 59010
    target_system: int
    hold: bool
    request_id: int


LEADER_WAYPOINTS_MAX = 12
"""Waypoints of one LEADER_WAYPOINTS frame (two double[12] arrays: 198 bytes of payload)."""
Floats12 = tuple[float, float, float, float, float, float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class LeaderWaypoints:
    """LEADER_WAYPOINTS (59011): a mission for waypoint leader ``target_system``: its new waypoints
    (world frame), entries ``0..count-1`` of ``x_m``, ``y_m``. Sent by the ground-station bridge on
    ``keys.mission(s)``. Build with :meth:`of`, read with :meth:`points`."""

    MSG_ID: ClassVar[int] = 59011
    MAX_ENTRIES: ClassVar[int] = LEADER_WAYPOINTS_MAX
    target_system: int
    count: int
    mission_id: int
    x_m: Floats12
    y_m: Floats12

    @classmethod
    def of(cls, target_system: int, mission_id: int,
           points: Iterable[tuple[float, float]]) -> "LeaderWaypoints":
        pts = [(float(x), float(y)) for x, y in points]
        if len(pts) > LEADER_WAYPOINTS_MAX:
            raise ValueError(f"LEADER_WAYPOINTS.count: at most {LEADER_WAYPOINTS_MAX} waypoints (got {len(pts)})")
        pad = [0.0] * (LEADER_WAYPOINTS_MAX - len(pts))
        return cls(target_system, len(pts), mission_id, tuple([p[0] for p in pts] + pad),  # type: ignore[arg-type]
                   tuple([p[1] for p in pts] + pad))  # type: ignore[arg-type]

    def points(self) -> list[tuple[float, float]]:
        return list(zip(self.x_m[:self.count], self.y_m[:self.count]))


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Standard MAVLink HEARTBEAT (0), sent at 1 Hz by every process.

    Use :meth:`robot` / :meth:`ground` for the project's conventions.
    """

    MSG_ID: ClassVar[int] = 0
    type: int
    autopilot: int
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = MAV_STATE_ACTIVE
    mavlink_version: int = MAVLINK_VERSION

    @classmethod
    def robot(cls, mode: FormationMode = FormationMode.OK, system_status: int = MAV_STATE_ACTIVE) -> "Heartbeat":
        """Heartbeat of a robot agent: GROUND_ROVER, autopilot GENERIC, custom_mode = FORMATION_MODE."""
        return cls(MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_GENERIC, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode), system_status)

    @classmethod
    def ground(cls, onboard: bool = False, system_status: int = MAV_STATE_ACTIVE) -> "Heartbeat":
        """Heartbeat of a non-vehicle process (world, recorder, launcher): GCS or ONBOARD_CONTROLLER."""
        return cls(MAV_TYPE_ONBOARD_CONTROLLER if onboard else MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, system_status)


Message = Union[
    Tick,
    LandmarkBearing,
    RelativeObservation,
    UnicycleCommand,
    PoseEstimate,
    RelativeStateEstimate,
    AgentStatus,
    TruePose,
    TruePoses,
    FaultEvent,
    OperatorHold,
    LeaderWaypoints,
    Heartbeat,
]

ALL_MESSAGES: tuple[type, ...] = get_args(Message)
