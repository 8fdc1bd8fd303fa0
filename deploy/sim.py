"""In-process lockstep run: the world core and every robot's core in one loop, no bus.

This is the reference the multi-process run must match bit for bit (same seed, same cores, same
order of random draws). Step k:

    obs   = world.observe()                         # measurements of state k
    u1[k] = leader.step(k, bearings[k])             # PF predict (own u[k-1]) + update + command
    u_f[k] = follower.step(k, phi, alpha, u_lead[k-1])   # UKF + controller, leader's cmd one tick late
    world.advance(u[k])                             # true kinematics over dt

A follower only has what its leader broadcast, so it uses the leader's command of step k-1; the
world, like the paper's lockstep SITL, waits for every robot's command of step k before it moves.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.follower.core import FollowerCore
from agents.leader.core import LeaderCore
from protocol.scenario import Scenario
from world.core import WorldCore
from world.sensing import bearings_to_landmarks, relative_observation

FloatArray = NDArray[np.float64]

__all__ = ["RunResult", "run_in_process", "chain_order"]


@dataclass
class RunResult:
    """Time series of one run. Index k is step k (state before command k is applied)."""

    scenario: Scenario
    t_s: FloatArray  # (n,)
    ids: tuple[int, ...]  # robot ids, column order of `poses` and `commands`
    poses: FloatArray  # (n + 1, R, 3) true poses, including the final state
    commands: FloatArray  # (n, R, 2) command of step k per robot
    leader_mean: FloatArray  # (n, 3) PF estimate after the step-k update
    leader_cov: FloatArray  # (n, 3, 3)
    leader_n_eff: FloatArray  # (n,)
    leader_obs_sv: FloatArray  # (n,)
    leader_bearings: FloatArray  # (n, K) measured bearings (NaN where not valid)
    follower_ids: tuple[int, ...]
    follower_s: FloatArray  # (n, F, 3) UKF estimate [rho, phi, alpha] after the step-k update
    follower_P: FloatArray  # (n, F, 3, 3)
    follower_true: FloatArray  # (n, F, 3) true [rho, phi, alpha] at step k
    follower_meas: FloatArray  # (n, F, 2) measured [phi, alpha]
    filter_time_s: float  # CPU time spent in the leader filter over the run

    @classmethod
    def allocate(cls, scenario: Scenario, ids: tuple[int, ...], follower_ids: tuple[int, ...], n: int) -> "RunResult":
        """A result of ``n`` steps whose arrays are all NaN, for a runner or a log reader to fill."""
        nan, R, F, K = np.nan, len(ids), len(follower_ids), len(scenario.landmarks)
        return cls(
            scenario=scenario, t_s=np.arange(n) * scenario.clock.dt_s, ids=ids,
            poses=np.full((n + 1, R, 3), nan), commands=np.full((n, R, 2), nan),
            leader_mean=np.full((n, 3), nan), leader_cov=np.full((n, 3, 3), nan), leader_n_eff=np.full(n, nan),
            leader_obs_sv=np.full(n, nan), leader_bearings=np.full((n, K), nan), follower_ids=follower_ids,
            follower_s=np.full((n, F, 3), nan), follower_P=np.full((n, F, 3, 3), nan),
            follower_true=np.full((n, F, 3), nan), follower_meas=np.full((n, F, 2), nan), filter_time_s=nan,
        )

    def true_bearings(self) -> FloatArray:
        """(n, K) noise-free landmark bearings of the true leader pose."""
        lm = np.array([[l.x_m, l.y_m] for l in sorted(self.scenario.landmarks, key=lambda l: l.id)])
        li = self.ids.index(self.scenario.leader_robot.id)
        if lm.size == 0:
            return np.zeros((len(self.t_s), 0))
        return np.array([bearings_to_landmarks(p, lm) for p in self.poses[:-1, li]])


def chain_order(scenario: Scenario) -> list[int]:
    """Follower ids ordered so that each comes after its leader (breadth-first from the leader)."""
    order: list[int] = []
    frontier = [scenario.leader_robot.id]
    while frontier:
        nxt = []
        for lid in frontier:
            kids = sorted(r.id for r in scenario.followers if r.leader_id == lid)
            order.extend(kids)
            nxt.extend(kids)
        frontier = nxt
    return order


def run_in_process(
    scenario: Scenario,
    n_steps: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> RunResult:
    """Run `scenario` in lockstep in this process and return every time series."""
    import time

    n = scenario.n_steps if n_steps is None else n_steps
    world = WorldCore(scenario)
    ids = world.ids
    col = {rid: i for i, rid in enumerate(ids)}
    lead_id = scenario.leader_robot.id
    leader = LeaderCore(scenario, lead_id, scenario.rng("agent", lead_id))
    fids = tuple(chain_order(scenario))
    followers = {fid: FollowerCore(scenario, fid) for fid in fids}

    res = RunResult.allocate(scenario, ids, fids, n)
    poses, commands, lbear = res.poses, res.commands, res.leader_bearings
    lmean, lcov, neff, osv = res.leader_mean, res.leader_cov, res.leader_n_eff, res.leader_obs_sv
    fs, fP, ftrue, fmeas = res.follower_s, res.follower_P, res.follower_true, res.follower_meas
    prev = {rid: (0.0, 0.0) for rid in ids}
    filter_time = 0.0

    for k in range(n):
        poses[k] = world.poses
        obs = world.observe()
        readings = [(b.landmark_id, b.bearing_rad, b.valid) for b in obs.bearings.get(lead_id, ())]
        for j, (_, b, ok) in enumerate(readings):
            if ok:
                lbear[k, j] = b
        t0 = time.process_time()
        lo = leader.step(k, readings)
        filter_time += time.process_time() - t0
        cmds = {lead_id: lo.command}
        lmean[k], lcov[k], neff[k], osv[k] = lo.mean, lo.cov, lo.n_eff, lo.obs_sv
        for j, fid in enumerate(fids):
            rel = obs.relative[fid]
            fo = followers[fid].step(k, rel.phi_rad, rel.alpha_rad, rel.valid, prev[rel.leader_id])
            cmds[fid] = fo.command
            fs[k, j], fP[k, j] = fo.s, fo.P
            ftrue[k, j] = relative_observation(world.pose(fid), world.pose(rel.leader_id))
            fmeas[k, j] = (rel.phi_rad, rel.alpha_rad)
        for rid in ids:
            commands[k, col[rid]] = cmds[rid]
        world.advance(cmds)
        prev = cmds
        if progress is not None:
            progress(1)
    poses[n] = world.poses
    res.filter_time_s = filter_time
    return res
