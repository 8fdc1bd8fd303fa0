"""The leader process: particle-filter localisation from landmark bearings, and its velocity.

    python -m agents.leader [--id 1] --key-file swarm.key [--connect tcp/HOST:7447]

Fetches the scenario from the world (or takes --scenario FILE). Step k starts when all its
LANDMARK_BEARINGs of step k have arrived (the world sends one per landmark every step, flagged
invalid when the landmark is not seen); a leader in a scenario without landmarks starts step k on
FORMATION_TICK k instead. It runs LeaderCore (PF predict with its own last command, update, then
the scenario's velocity profile or waypoint tracking on the estimate) and publishes
UNICYCLE_COMMAND k (read by the world and by its followers) and POSE_ESTIMATE k. With the velocity
profile the command of step k is known before the filter runs, so it goes out first: the world,
waiting for every robot's command, need not wait for the particle filter as well. A step whose
bearings are incomplete (a frame lost in realtime) when a later one is complete is stepped
through without measurements.
"""

from __future__ import annotations

import logging

from agents.leader.core import LeaderCore
from agents.shell import RobotNode, agent_main, upper6
from protocol import keys
from protocol.bus import Bus
from protocol.messages import LandmarkBearing, LeaderWaypoints, PoseEstimate, Tick
from protocol.scenario import Scenario

__all__ = ["LeaderNode", "main"]


class LeaderNode(RobotNode):
    """The leader: its clock is its landmark bearings (all ``n_lm`` of a step), or the world's
    tick in a scenario without landmarks.

    State: ``pending[k][landmark_id]`` the bearings of step k received so far; ``complete`` the
    steps whose bearings have all arrived; the core (particle filter, profile or waypoints).
    """

    role = "leader"

    def __init__(self, sc: Scenario, bus: Bus, robot_id: int, log: logging.Logger,
                 world_timeout_s: float = 15.0) -> None:
        super().__init__(sc, bus, robot_id, log, world_timeout_s)
        self.core = LeaderCore(sc, robot_id, sc.rng("agent", robot_id))
        self.n_lm = len(sc.landmarks)
        s = sc.bus.swarm
        self.sensing = (bus.inbox(keys.bearing(s, robot_id), maxlen=1024, types=(LandmarkBearing,)) if self.n_lm
                        else bus.inbox(keys.tick(s), maxlen=256, types=(Tick,)))
        self.pending: dict[int, dict[int, tuple[int, float, bool]]] = {}
        self.complete: list[int] = []
        # a ground station's mission (LEADER_WAYPOINTS through the bridge, docs/gcs.md)
        self.mission_in = bus.subscribe(keys.mission(s), maxlen=16, types=(LeaderWaypoints,))

    def _take_mission(self) -> None:
        """A mission for this leader replaces its waypoints (waypoints mode; refused in profile mode)."""
        if not self.mission_in.ready():
            return
        for rx in self.mission_in.drain():
            msg = rx.msg
            if msg.target_system != self.id:
                continue
            try:
                self.core.set_waypoints(msg.points())
            except ValueError as e:
                self.log.warning("mission %d refused: %s", msg.mission_id, e)
                continue
            self.log.warning("mission %d from the ground station after step %d: %d waypoints %s", msg.mission_id,
                             self.last_step, msg.count, [(round(x, 2), round(y, 2)) for x, y in msg.points()])

    def _take(self) -> None:
        n_lm, rid = self.n_lm, self.id
        for rx in self.sensing.drain():
            msg = rx.msg
            if not self.fresh(msg.step):
                continue
            if not n_lm:
                self.complete.append(msg.step)
                continue
            if msg.target_system != rid:
                continue
            got = self.pending.setdefault(msg.step, {})
            got[msg.landmark_id] = (msg.landmark_id, msg.bearing_rad, bool(msg.valid))
            if len(got) == n_lm:
                self.complete.append(msg.step)

    def next_step(self, timeout: float) -> int | None:
        """The oldest step whose bearings have all arrived (waiting up to `timeout`), or None."""
        self._take()
        if not self.complete:
            # the missing bearings of the oldest pending step (or the next step's n_lm)
            have = max((len(v) for v in self.pending.values()), default=0)
            self.sensing.wait(timeout, min_items=max(1, self.n_lm - have))
            self._take()
        if not self.complete:
            return None
        # The newest: older steps are stale. In lockstep the world sends step k + 1 only once it has
        # every awaited command of k, so more than one is pending only when it went on without
        # this robot (a restart, a hang): commands for those steps would never be applied.
        return max(self.complete)

    def step(self, k: int, previous: int) -> None:
        rid, core = self.id, self.core
        self._take_mission()
        for j in range(previous + 1, k):  # steps without a complete set of bearings: predict only
            core.step(j, [])
        readings = sorted(self.pending.get(k, {}).values())
        for old in [j for j in self.pending if j <= k]:
            del self.pending[old]
        self.complete[:] = [j for j in self.complete if j > k]
        held = self.operator_hold  # the operator's hold: v = w = 0, the filter predicts with that
        planned = (0.0, 0.0) if held else core.planned_command(k)  # profile mode: known before the filter runs
        if planned is not None:
            self.send_cmd(k, planned[0], planned[1])
        out = core.step(k, readings)
        if held:
            core.hold()
        elif planned is None:
            v, w = out.command
            self.send_cmd(k, float(v), float(w))
        if k % self.est_every == 0 and self.pub_est.wanted():  # else not even the message is built
            m = out.mean.tolist()
            self.pub_est.put(PoseEstimate(k, m[0], m[1], m[2], upper6(out.cov),
                                          float(out.n_eff), float(max(out.obs_sv, 0.0))))


def main(argv: list[str] | None = None) -> int:
    return agent_main(LeaderNode, "Leader robot: particle-filter localisation from landmark bearings, velocity profile or waypoints.", __doc__, argv)
