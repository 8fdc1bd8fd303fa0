"""A follower process: UKF on (rho, phi, alpha) and the feedback-linearising controller, on board.

    python -m agents.follower --id 2 --key-file swarm.key [--connect tcp/HOST:7447]

Step k starts when its RELATIVE_OBSERVATION of step k arrives (the world sends one every step,
flagged invalid when the leader is out of sight, so it is the follower's clock as well). It then
takes its leader's UNICYCLE_COMMAND of step k-1 (the leader's broadcast, one tick late, is what a
real follower has), runs FollowerCore, and publishes its own UNICYCLE_COMMAND k (read by the world
and by its own followers) and RELATIVE_STATE_ESTIMATE k. In lockstep it waits for the leader's
command up to the deadline; in realtime it uses the newest one it has.
"""

from __future__ import annotations

import math
import time


from agents.follower.core import FollowerCore
from agents.shell import AgentShell, agent_parser, role_problem, run_agent, upper6
from protocol import keys
from protocol.bus import Bus
from protocol.messages import RelativeObservation, RelativeStateEstimate, UnicycleCommand
from protocol.scenario import Scenario

__all__ = ["main", "make_node"]


def check_role(sc: Scenario, robot_id: int) -> str | None:
    return role_problem(sc, robot_id, "follower")


def make_node(sc: Scenario, bus: Bus, shell: AgentShell):
    rid = shell.id
    spec = sc.robot(rid)
    lid = spec.leader_id
    core = FollowerCore(sc, rid)
    s = sc.bus.swarm
    obs_sub = bus.inbox(keys.relobs(s, rid), maxlen=256, types=(RelativeObservation,))
    lead_sub = bus.inbox(keys.cmd(s, lid), maxlen=256, types=(UnicycleCommand,))
    obs: dict[int, RelativeObservation] = {}
    lead: dict[int, tuple[float, float]] = {}
    newest_lead = [-1, (0.0, 0.0)]
    lockstep = sc.clock.mode == "lockstep"
    wait_s = sc.clock.deadline_s

    def take() -> None:
        for rx in obs_sub.drain():
            if rx.msg.target_system == rid and shell.fresh(rx.msg.step):
                obs[rx.msg.step] = rx.msg
        for rx in lead_sub.drain():
            c = rx.msg
            if c.target_system == lid and math.isfinite(c.v_mps) and math.isfinite(c.w_radps):
                lead[c.step] = (c.v_mps, c.w_radps)
                if c.step > newest_lead[0]:
                    newest_lead[0], newest_lead[1] = c.step, (c.v_mps, c.w_radps)

    def next_step(timeout: float) -> int | None:
        """The oldest step whose observation has arrived (waiting up to `timeout`), or None."""
        take()
        if not obs:
            obs_sub.wait(timeout)
            take()
        return min(obs) if obs else None

    def step(k: int, gap: bool) -> None:
        take()
        if not gap and lockstep and k > 0 and (k - 1) not in lead:
            deadline = time.monotonic() + wait_s
            while (k - 1) not in lead:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    shell.missed += 1
                    shell.log.warning("step %d: leader %d's command late", k, lid)
                    break
                lead_sub.wait(remaining)
                take()
        u1 = (0.0, 0.0) if k == 0 else lead.get(k - 1, newest_lead[1])
        o = None if gap else obs.get(k)
        if o is None:
            out = core.step(k, float("nan"), float("nan"), False, u1)
        else:
            out = core.step(k, o.phi_rad, o.alpha_rad, bool(o.valid), u1)
        for old in [j for j in obs if j <= k]:
            del obs[old]
        for old in [j for j in lead if j < k - 1]:
            del lead[old]
        v, w = out.command
        shell.pub_cmd.put(UnicycleCommand(k, rid, float(v), float(w)))
        if shell.pub_est.wanted():  # else not even the message is built
            x = out.s.tolist()
            shell.pub_est.put(RelativeStateEstimate(k, lid, x[0], x[1], x[2], upper6(out.P)))

    return step, next_step


def main(argv: list[str] | None = None) -> int:
    p = agent_parser("python -m agents.follower",
                     "Follower robot: UKF on (rho, phi, alpha) and input-output feedback-linearising control.",
                     __doc__, id_required=True)
    args = p.parse_args(argv)
    return run_agent(args, f"follower{args.id}", make_node, check_role)
