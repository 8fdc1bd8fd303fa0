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

from agents.leader.core import LeaderCore
from agents.shell import AgentShell, agent_parser, role_problem, run_agent, upper6
from protocol import keys
from protocol.bus import Bus
from protocol.messages import LandmarkBearing, PoseEstimate, Tick, UnicycleCommand
from protocol.scenario import Scenario

__all__ = ["main", "make_node"]


def check_role(sc: Scenario, robot_id: int) -> str | None:
    return role_problem(sc, robot_id, "leader")


def make_node(sc: Scenario, bus: Bus, shell: AgentShell):
    rid = shell.id
    core = LeaderCore(sc, rid, sc.rng("agent", rid))
    s = sc.bus.swarm
    n_lm = len(sc.landmarks)
    # the leader's clock: its bearings (n_lm per step), or the world's tick without landmarks
    sub = (bus.inbox(keys.bearing(s, rid), maxlen=1024, types=(LandmarkBearing,)) if n_lm
           else bus.inbox(keys.tick(s), maxlen=256, types=(Tick,)))
    pending: dict[int, dict[int, tuple[int, float, bool]]] = {}
    complete: list[int] = []

    def take() -> None:
        for rx in sub.drain():
            msg = rx.msg
            if not shell.fresh(msg.step):
                continue
            if not n_lm:
                complete.append(msg.step)
                continue
            if msg.target_system != rid:
                continue
            got = pending.setdefault(msg.step, {})
            got[msg.landmark_id] = (msg.landmark_id, msg.bearing_rad, bool(msg.valid))
            if len(got) == n_lm:
                complete.append(msg.step)

    def next_step(timeout: float) -> int | None:
        """The oldest step whose bearings have all arrived (waiting up to `timeout`), or None."""
        take()
        if not complete:
            # the missing bearings of the oldest pending step (or the next step's n_lm)
            sub.wait(timeout, min_items=max(1, n_lm - max((len(v) for v in pending.values()), default=0)))
            take()
        return min(complete) if complete else None

    def step(k: int, gap: bool) -> None:
        readings = [] if gap else sorted(pending.get(k, {}).values())
        for old in [j for j in pending if j <= k]:
            del pending[old]
        complete[:] = [j for j in complete if j > k]
        planned = core.planned_command(k)  # profile mode: known before the filter runs
        if planned is not None:
            shell.pub_cmd.put(UnicycleCommand(k, rid, planned[0], planned[1]))
        out = core.step(k, readings)
        if planned is None:
            v, w = out.command
            shell.pub_cmd.put(UnicycleCommand(k, rid, float(v), float(w)))
        if shell.pub_est.wanted():  # else not even the message is built
            m = out.mean.tolist()
            shell.pub_est.put(PoseEstimate(k, m[0], m[1], m[2], upper6(out.cov),
                                           float(out.n_eff), float(max(out.obs_sv, 0.0))))

    return step, next_step


def main(argv: list[str] | None = None) -> int:
    p = agent_parser("python -m agents.leader",
                     "Leader robot: particle-filter localisation from landmark bearings, velocity profile or waypoints.",
                     __doc__, id_required=False)
    args = p.parse_args(argv)
    return run_agent(args, f"leader{args.id}", make_node, check_role)
