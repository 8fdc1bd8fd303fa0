"""Accuracy experiment behind docs/follower.md "A gap with unknown leader inputs".

Follower 2 of paper_2lm hears nothing for 1, 2, 3 or 5 s, starting every 1 s from 2 s on (the world
stops it meanwhile; its leader drives its profile, turning at 9 and 12 s); after the gap it
predicts across it with its leader's inputs unknown. Prints, over all gaps, how many were ever
beyond 3 sd in the 3 s after the gap, the worst |rho^ - rho| / sd(rho^) and the median of each
gap's worst. In process, no bus; deterministic.

    .venv/bin/python benchmarks/gap_uncertainty.py                 # now
    .venv/bin/python benchmarks/gap_uncertainty.py --hold 0        # one offset per gap
    .venv/bin/python benchmarks/gap_uncertainty.py --as-known      # before: the guess taken as known
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np

from agents.follower.core import FollowerCore
from protocol.scenario import Scenario, load
from world.core import WorldCore
from world.sensing import relative_observation


def gap_z(sc: Scenario, g0: int, n: int, as_known: bool) -> np.ndarray:
    """|rho^ - rho| / sd over the 3 s after follower 2's gap [g0, g0 + n)."""
    world = WorldCore(sc)
    lead = sc.leader_robot.id
    fids = [r.id for r in sorted(sc.followers, key=lambda r: r.id)]
    f2 = sc.followers[0].id
    cores = {f: FollowerCore(sc, f) for f in fids}
    prev = {rid: (0.0, 0.0) for rid in world.ids}
    z = []
    for k in range(min(sc.n_steps, g0 + n + 300)):
        obs = world.observe()
        cmds = {lead: sc.leader_input(k * sc.clock.dt_s)}
        for f in fids:
            rel = obs.relative[f]
            if f == f2 and g0 <= k < g0 + n:
                cmds[f] = (0.0, 0.0)
                continue
            kw = {}
            if f == f2 and k == g0 + n:
                last = sc.leader_input((g0 - 1) * sc.clock.dt_s)
                kw = dict(gap_leader_cmds=(lambda j: last) if as_known else (lambda j: None),
                          own_cmds=lambda j: (0.0, 0.0) if j >= g0 else None)
            fo = cores[f].step(k, rel.phi_rad, rel.alpha_rad, rel.valid, prev[rel.leader_id], **kw)
            cmds[f] = fo.command
            if f == f2 and k >= g0 + n:
                rho = relative_observation(world.pose(f), world.pose(rel.leader_id))[0]
                z.append(abs(fo.s[0] - rho) / math.sqrt(fo.P[0, 0]))
        world.advance(cmds)
        prev = cmds
    return np.array(z)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hold", type=float, default=None, help="ukf.unknown_input_hold_s (default: the scenario's)")
    p.add_argument("--as-known", action="store_true", help="the old behaviour: the last command taken as known")
    a = p.parse_args()
    sc = load("paper_2lm")
    if a.hold is not None:
        sc = replace(sc, ukf=replace(sc.ukf, unknown_input_hold_s=a.hold))
    worst = []
    for n in (100, 200, 300, 500):
        for g0 in range(200, 1500 - n, 100):
            worst.append(float(gap_z(sc, g0, n, a.as_known).max()))
    w = np.array(worst)
    print(f"{len(w)} gaps: {int((w > 3).sum())} ever beyond 3 sd; worst {w.max():.1f} sd; "
          f"median of each gap's worst {np.median(w):.2f} sd")


if __name__ == "__main__":
    main()
