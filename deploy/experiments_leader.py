"""Leader experiments for the reproduction CLI: accuracy against the bound, Tables 1-2.

deploy/ may import both the world (truth) and the agents (estimators). Every function returns plain
numpy arrays and floats in a dict; figures and printing are the caller's business. A `progress`
callback (callable(int) or None) is called with the number of runs just finished (1 each time).

Seeds: run i uses ``scenario.replace(seed=scenario.seed + i)``. The true initial pose of the leader is
drawn from the filter's prior N(pf.init_mean, diag(pf.init_std^2)) with scenario.rng('agent.init', id)
so the Monte Carlo matches the bound's prior J_0 = P_0^-1; the filter's own stream is
scenario.rng('agent', id), the world's are 'world.process' and 'world.sensor'.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from agents.estimation.bounds import pcrb_averaged, pcrb_trajectory, rmse_bound_theta, rmse_bound_xy
from agents.estimation.leader_model import bearings_many
from protocol.angles import wrap
from agents.estimation.registry import make_leader_filter
from agents.leader.core import LeaderCore
from deploy.parallel import Runner
from protocol.scenario import Pose2D, Scenario
from world.core import WorldCore

__all__ = ["with_landmarks", "run_seed_scenario", "accuracy_run", "leader_accuracy_mc", "table_run",
           "table_runtime_and_errors"]

Progress = Callable[[int], None] | None


def with_landmarks(scenario: Scenario, n_landmarks: int) -> Scenario:
    """The scenario with only its first `n_landmarks` landmarks (by id)."""
    lms = tuple(sorted(scenario.landmarks, key=lambda l: l.id))
    if not 0 <= n_landmarks <= len(lms):
        raise ValueError(f"n_landmarks must be in 0..{len(lms)}, got {n_landmarks}")
    return scenario.replace(landmarks=lms[:n_landmarks])


def run_seed_scenario(scenario: Scenario, run: int) -> tuple[Scenario, Scenario]:
    """(agent scenario, world scenario) for run i: seed + i, true leader start drawn from the PF prior;
    the world keeps only the leader."""
    sc = scenario.replace(seed=scenario.seed + run)
    leader = sc.leader_robot
    g = sc.rng("agent.init", leader.id)
    x0 = np.asarray(sc.pf.init_mean) + np.asarray(sc.pf.init_std) * g.standard_normal(3)
    start = dataclasses.replace(leader, initial=Pose2D(float(x0[0]), float(x0[1]), float(wrap(x0[2]))))
    return sc, sc.replace(robots=(start,))


def accuracy_run(base: Scenario, i: int, n_particles: int = 500, filter_kind: str = "pf",
                 pf_options: dict | None = None) -> tuple:
    """Run ``i`` of :func:`leader_accuracy_mc` (a task of its own, for a parallel Runner): the arrays
    true, est (T, 3), est_cov (T, 3, 3), n_eff, obs_sv (T,), commands (T, 2), valid (T, K), the time
    spent in ``core.step`` (s) and the trajectory-conditional bound along this run (T, 3, 3: computed
    here so that the workers share it; equal bit for bit to the batched one). Its seeds come from
    ``base.seed + i`` alone."""
    t_n = base.n_steps
    lid = base.leader_robot.id
    n_landmarks = len(base.landmarks)
    true = np.empty((t_n, 3))
    est = np.empty((t_n, 3))
    est_cov = np.empty((t_n, 3, 3))
    n_eff = np.empty(t_n)
    obs_sv = np.empty(t_n)
    cmds = np.empty((t_n, 2))
    valid = np.zeros((t_n, n_landmarks), dtype=bool)
    ftime = 0.0
    sc, sc_world = run_seed_scenario(base, i)
    world = WorldCore(sc_world)
    core = LeaderCore(sc, lid, sc.rng("agent", lid), filter_kind=filter_kind,  # type: ignore[arg-type]
                      n_particles=n_particles, pf_options=pf_options)
    for k in range(t_n):
        obs = world.observe()
        true[k] = world.pose(lid)
        b = [(r.landmark_id, r.bearing_rad, r.valid) for r in obs.bearings[lid]]
        valid[k] = [r.valid for r in obs.bearings[lid]]
        t0 = time.perf_counter()
        out = core.step(k, b)
        ftime += time.perf_counter() - t0
        est[k], est_cov[k] = out.mean, out.cov
        n_eff[k], obs_sv[k] = out.n_eff, out.obs_sv
        cmds[k] = out.command
        world.advance({lid: out.command})
    lm_xy = np.array([[l.x_m, l.y_m] for l in sorted(base.landmarks, key=lambda l: l.id)]).reshape(-1, 2)
    P0 = np.diag(np.asarray(base.pf.init_std) ** 2)
    bound = pcrb_trajectory(true[None], cmds[None], base.clock.dt_s, lm_xy, np.asarray(base.world.process_std),
                            base.sensors.bearing_std_rad, P0, valid[None])[0]
    return true, est, est_cov, n_eff, obs_sv, cmds, valid, ftime, bound


def leader_accuracy_mc(
    scenario: Scenario,
    n_runs: int,
    n_landmarks: int,
    n_particles: int = 500,
    progress: Progress = None,
    *,
    filter_kind: str = "pf",
    pf_options: dict | None = None,
    duration_s: float | None = None,
    runner: Runner | None = None,
) -> dict:
    """Monte Carlo of the leader (LeaderCore in the loop, WorldCore as truth) against the PCRB.

    Returns a dict (R = n_runs, T = steps, K = n_landmarks):
      t_s (T,); true (R, T, 3); est (R, T, 3); est_cov (R, T, 3, 3); n_eff (R, T); obs_sv (R, T);
      commands (R, T, 2); bound_cov (R, T, 3, 3) trajectory-conditional J^-1;
      avg_bound_cov (T, 3, 3) trajectory-averaged PCRB;
      err_xy (R, T) m, err_theta (R, T) rad (wrapped);
      rmse_xy_t, rmse_theta_t, bound_xy_t, bound_theta_t, avg_bound_xy_t (T,) - MC RMSE over runs;
      scalars: rmse_xy_m, rmse_theta_rad, bound_rmse_xy_m, bound_rmse_theta_rad, avg_bound_rmse_xy_m
      (each sqrt of the mean over runs and steps of the squared error / bound variance),
      ratio_xy = rmse_xy_m / bound_rmse_xy_m, ratio_theta; filter_time_s (R,) time in core.step;
      n_runs, n_landmarks, n_particles, filter_kind, seeds (R,).

    ``runner`` (deploy.parallel.Runner, default serial) runs the runs; the result does not depend on it.
    """
    if n_runs < 1:
        raise ValueError(f"n_runs must be >= 1, got {n_runs}")
    base = with_landmarks(scenario, n_landmarks)
    if duration_s is not None:
        base = base.replace(clock=dataclasses.replace(base.clock, duration_s=duration_s))
    t_n = base.n_steps
    runs = (runner or Runner(1)).map(
        accuracy_run, [(base, i, n_particles, filter_kind, pf_options) for i in range(n_runs)], progress)
    true, est, est_cov, n_eff, obs_sv, cmds, valid = (
        np.stack([r[j] for r in runs]) for j in range(7))
    ftime = np.array([r[7] for r in runs])
    bound = np.stack([r[8] for r in runs])
    lm_xy = np.array([[l.x_m, l.y_m] for l in sorted(base.landmarks, key=lambda l: l.id)]).reshape(-1, 2)
    P0 = np.diag(np.asarray(base.pf.init_std) ** 2)
    q_true = np.asarray(base.world.process_std)
    bstd = base.sensors.bearing_std_rad
    avg_bound = pcrb_averaged(true, cmds, base.clock.dt_s, lm_xy, q_true, bstd, P0, valid)
    e = est - true
    e[..., 2] = wrap(e[..., 2])
    err_xy = np.hypot(e[..., 0], e[..., 1])
    err_th = e[..., 2]
    bxy2 = bound[..., 0, 0] + bound[..., 1, 1]
    bth2 = bound[..., 2, 2]
    out = {
        "t_s": np.arange(t_n) * base.clock.dt_s,
        "true": true, "est": est, "est_cov": est_cov, "n_eff": n_eff, "obs_sv": obs_sv, "commands": cmds,
        "bound_cov": bound, "avg_bound_cov": avg_bound,
        "err_xy": err_xy, "err_theta": err_th,
        "rmse_xy_t": np.sqrt(np.mean(err_xy**2, axis=0)),
        "rmse_theta_t": np.sqrt(np.mean(err_th**2, axis=0)),
        "bound_xy_t": np.sqrt(np.mean(bxy2, axis=0)),
        "bound_theta_t": np.sqrt(np.mean(bth2, axis=0)),
        "avg_bound_xy_t": rmse_bound_xy(avg_bound),
        "avg_bound_theta_t": rmse_bound_theta(avg_bound),
        "rmse_xy_m": float(np.sqrt(np.mean(err_xy**2))),
        "rmse_theta_rad": float(np.sqrt(np.mean(err_th**2))),
        "bound_rmse_xy_m": float(np.sqrt(np.mean(bxy2))),
        "bound_rmse_theta_rad": float(np.sqrt(np.mean(bth2))),
        "avg_bound_rmse_xy_m": float(np.sqrt(np.mean(avg_bound[:, 0, 0] + avg_bound[:, 1, 1]))),
        "filter_time_s": ftime,
        "n_runs": n_runs, "n_landmarks": n_landmarks, "n_particles": n_particles, "filter_kind": filter_kind,
        "seeds": np.arange(n_runs) + scenario.seed,
    }
    out["ratio_xy"] = out["rmse_xy_m"] / out["bound_rmse_xy_m"]
    out["ratio_theta"] = out["rmse_theta_rad"] / out["bound_rmse_theta_rad"]
    return out


def table_run(base: Scenario, i: int, filters: tuple[str, ...] = ("pf", "eif", "ekf"),
              pf_options: dict | None = None) -> dict:
    """Run ``i`` of :func:`table_runtime_and_errors` for ``base`` (its landmarks already chosen), a
    task of its own: {filter: {"runtime": s, "g"|"th"|"x"|"y": (max, min)}}. Seeds from base.seed + i."""
    k = len(base.landmarks)
    lm_xy = np.array([[l.x_m, l.y_m] for l in sorted(base.landmarks, key=lambda l: l.id)]).reshape(-1, 2)
    lid = base.leader_robot.id
    t_n = base.n_steps
    sc, sc_world = run_seed_scenario(base, i)
    world = WorldCore(sc_world)
    truth = np.empty((t_n, 3))
    zs = np.empty((t_n, k))
    vs = np.empty((t_n, k), dtype=bool)
    us = np.empty((t_n, 2))
    for s in range(t_n):
        obs = world.observe()
        truth[s] = world.pose(lid)
        zs[s] = [r.bearing_rad for r in obs.bearings[lid]]
        vs[s] = [r.valid for r in obs.bearings[lid]]
        us[s] = sc.leader_input(s * sc.clock.dt_s)
        world.advance({lid: tuple(us[s])})
    out: dict = {}
    for f in filters:
        flt = make_leader_filter(f, sc.pf, lm_xy, sc.rng("agent", lid), pf_options=pf_options)
        est = np.empty((t_n, 3))
        t0 = time.perf_counter()
        for s in range(t_n):
            if s > 0:
                flt.predict(us[s - 1, 0], us[s - 1, 1], sc.clock.dt_s)
            flt.update(zs[s], vs[s])
            est[s] = flt.estimate()[0]
        row: dict = {"runtime": time.perf_counter() - t0}
        g = np.abs(wrap(bearings_many(est, lm_xy) - bearings_many(truth, lm_xy))).max(axis=1)
        th = np.abs(wrap(est[:, 2] - truth[:, 2]))
        ex, ey = np.abs(est[:, 0] - truth[:, 0]), np.abs(est[:, 1] - truth[:, 1])
        for name, e in (("g", g), ("th", th), ("x", ex), ("y", ey)):
            row[name] = (e.max(), e.min())
        out[f] = row
    return out


def table_runtime_and_errors(
    scenario_table: Scenario,
    n_runs: int,
    progress: Progress = None,
    *,
    filters: tuple[str, ...] = ("pf", "eif", "ekf"),
    landmark_counts: tuple[int, ...] = (1, 2),
    pf_options: dict | None = None,
    runner: Runner | None = None,
) -> dict:
    """Tables 1-2 (Tc = 0.2 s, 14 s, paper PF settings): runtime and max/min errors, PF vs EIF vs EKF.

    Each run simulates the truth once (profile mode: commands do not depend on the estimate) and
    feeds the same bearings to every filter. Errors per step: gamma = max over landmarks of
    |wrap(h_j(xhat) - h_j(x))| (rad), theta = |wrap(thetahat - theta)| (rad), X = |xhat - x|,
    Y = |yhat - y| (m). Max and min are over the run's steps; the table value is the mean over runs.

    Returns {"dt_s", "duration_s", "n_runs", "results": {(filter, K): row}} where row has
    runtime_s (mean total filter time per run: predict + update + estimate, s), runtime_s_runs (R,),
    gamma_max, gamma_min, theta_max, theta_min, x_max, x_min, y_max, y_min (means over runs) and
    per-run arrays under the same names with suffix "_runs"; also "paper": the paper's Tables 1-2.
    """
    results: dict = {}
    items = [(with_landmarks(scenario_table, k), i, filters, pf_options) for k in landmark_counts for i in range(n_runs)]
    runs = (runner or Runner(1)).map(table_run, items, progress)
    for ki, k in enumerate(landmark_counts):
        per_run = runs[ki * n_runs:(ki + 1) * n_runs]
        acc = {f: {name: [r[f][name] for r in per_run] for name in ("runtime", "g", "th", "x", "y")} for f in filters}
        for f in filters:
            a = acc[f]
            row = {"runtime_s": float(np.mean(a["runtime"])), "runtime_s_runs": np.array(a["runtime"])}
            for name, key in (("g", "gamma"), ("th", "theta"), ("x", "x"), ("y", "y")):
                arr = np.array(a[name])
                row[f"{key}_max"], row[f"{key}_min"] = float(arr[:, 0].mean()), float(arr[:, 1].mean())
                row[f"{key}_max_runs"], row[f"{key}_min_runs"] = arr[:, 0], arr[:, 1]
            results[(f, k)] = row
    return {
        "dt_s": scenario_table.clock.dt_s,
        "duration_s": scenario_table.clock.duration_s,
        "n_runs": n_runs,
        "results": results,
        "paper": PAPER_TABLES,
    }


# Han et al. 2017, Tables 1-2 (filter, landmarks) -> values; the second "Max Error" row of each pair
# in the printed table is read as the minimum error (the text says "the minimum errors ... bounded").
PAPER_TABLES = {
    ("eif", 1): {"runtime_s": 0.013, "gamma_max": 0.654, "gamma_min": 0.024, "theta_max": 0.544, "theta_min": 0.014,
                 "x_max": 0.511, "x_min": 0.068, "y_max": 0.456, "y_min": 0.051},
    ("eif", 2): {"runtime_s": 0.013, "gamma_max": 0.535, "gamma_min": 0.020, "theta_max": 0.503, "theta_min": 0.019,
                 "x_max": 0.469, "x_min": 0.012, "y_max": 0.442, "y_min": 0.049},
    ("pf", 1): {"runtime_s": 0.199, "gamma_max": 0.127, "gamma_min": 0.006, "theta_max": 0.084, "theta_min": 0.004,
                "x_max": 0.495, "x_min": 0.018, "y_max": 0.476, "y_min": 0.051},
    ("pf", 2): {"runtime_s": 0.186, "gamma_max": 0.090, "gamma_min": 0.005, "theta_max": 0.080, "theta_min": 0.004,
                "x_max": 0.457, "x_min": 0.024, "y_max": 0.453, "y_min": 0.048},
}
