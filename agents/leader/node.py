"""The leader process: particle-filter localisation from landmark bearings, and its velocity.

    python -m agents.leader [--id 1] --key-file swarm.key [--connect tcp/HOST:7447]

Fetches the scenario from the world (or takes --scenario FILE), then each step k: gathers its
LANDMARK_BEARINGs of step k, runs LeaderCore (PF predict with its own last command, update, then the
scenario's velocity profile or waypoint tracking on the estimate), and publishes UNICYCLE_COMMAND k
(read by the world and by its followers) and POSE_ESTIMATE k.
"""

from __future__ import annotations

import time


from agents.leader.core import LeaderCore
from agents.shell import AgentShell, agent_parser, role_problem, run_agent, upper6
from protocol import keys
from protocol.bus import Bus
from protocol.messages import LandmarkBearing, PoseEstimate, UnicycleCommand
from protocol.scenario import Scenario

__all__ = ["main", "make_node"]


def check_role(sc: Scenario, robot_id: int) -> str | None:
    return role_problem(sc, robot_id, "leader")


def make_node(sc: Scenario, bus: Bus, shell: AgentShell):
    rid = shell.id
    core = LeaderCore(sc, rid, sc.rng("agent", rid))
    sub = bus.subscribe(keys.bearing(sc.bus.swarm, rid), maxlen=1024, types=(LandmarkBearing,))
    n_lm = len(sc.landmarks)
    pending: dict[int, dict[int, tuple[int, float, bool]]] = {}
    lockstep = sc.clock.mode == "lockstep"
    wait_s = sc.clock.deadline_s if lockstep else 0.2 * sc.clock.dt_s

    def take() -> None:
        for rx in sub.drain():
            b = rx.msg
            if b.target_system != rid:
                continue
            pending.setdefault(b.step, {})[b.landmark_id] = (b.landmark_id, b.bearing_rad, bool(b.valid))

    def step(k: int, gap: bool) -> None:
        readings: list[tuple[int, float, bool]] = []
        if not gap and n_lm:
            deadline = time.monotonic() + wait_s
            take()
            while len(pending.get(k, {})) < n_lm:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    shell.missed += 1
                    shell.log.warning("step %d: %d of %d bearings arrived in time", k, len(pending.get(k, {})), n_lm)
                    break
                sub.wait(remaining)
                take()
            readings = sorted(pending.get(k, {}).values())
        for old in [s for s in pending if s <= k]:
            del pending[old]
        out = core.step(k, readings)
        v, w = out.command
        shell.pub_cmd.put(UnicycleCommand(k, rid, float(v), float(w)))
        m = out.mean.tolist()
        shell.pub_est.put(PoseEstimate(k, m[0], m[1], m[2], upper6(out.cov),
                                       float(out.n_eff), float(max(out.obs_sv, 0.0))))

    return step


def main(argv: list[str] | None = None) -> int:
    p = agent_parser("python -m agents.leader",
                     "Leader robot: particle-filter localisation from landmark bearings, velocity profile or waypoints.",
                     __doc__, id_required=False)
    args = p.parse_args(argv)
    return run_agent(args, f"leader{args.id}", make_node, check_role)
