"""Waypoint missions: is the leader's estimate good enough to steer on, and which follower set
points and starts converge? The figures of docs/leader.md ("Waypoint missions") and
docs/follower.md ("Set points other than the paper's").

    python -m deploy.waypoints_study judge waypoints_scurve waypoints_loop --seeds 1-5
    python -m deploy.waypoints_study judge --log out/bus.mcap        # a launcher run, from its log
    python -m deploy.waypoints_study diagnose waypoints_scurve --pf-std 0.05,0.0002 --seeds 1-5
    python -m deploy.waypoints_study region --out docs/results/setpoint_region.png

* ``judge``: per run, the leader's RMSE against its trajectory-conditional bound (the PCRB of
  agents/estimation/bounds.py along the run's true path and commands, true process noise, the
  PF's prior as J_0), the share of steps at which its true error is inside 3 sigma of its own
  covariance (x, y and theta each), and the run's verdict (deploy/verdict.py). The truth starts
  at the prior's mean here, so a single run's ratio sits below 1 (the bound assumes a start
  drawn from the prior); ``--mc N`` adds the Monte Carlo ratio with the start drawn from the prior
  (deploy/experiments_leader.py), the one the 1.2x target is about.
* ``diagnose``: the leader alone, the waypoint law acting on its estimate (as deployed) or on its
  true pose (an oracle: the same filter, open loop), for each assumed PF process noise: shows
  whether the filter or the loop through the estimate makes a mission fail.
* ``region``: one follower behind a leader on a straight line or the S-curve, over a grid of set
  points (rho_des, phi_des) and start offsets; which converge (within 5 cm from 5 s on, never
  closer than rho_min), which loop or fail. Writes a figure and prints the table.

deploy/ composes: it runs world and agents cores in process (deploy/sim.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.estimation.bounds import pcrb_trajectory
from agents.leader.core import LeaderCore, waypoint_command
from deploy.sim import RunResult, run_in_process
from deploy.verdict import Series, evaluate, relative_range_bearing
from protocol.angles import wrap
from protocol.scenario import Pose2D, RobotSpec, Scenario, ScenarioError, load
from protocol.scenario_check import validate
from world.core import WorldCore

__all__ = ["leader_judgement", "judge_run", "diagnose_leader", "follower_region", "main"]


def _landmarks(sc: Scenario) -> np.ndarray:
    return np.array([[l.x_m, l.y_m] for l in sorted(sc.landmarks, key=lambda l: l.id)]).reshape(-1, 2)


def leader_judgement(sc: Scenario, true: np.ndarray, cmds: np.ndarray, mean: np.ndarray, cov: np.ndarray,
                     valid: np.ndarray) -> dict[str, float]:
    """Leader figures of one run: true (n, 3), cmds (n, 2), mean (n, 3), cov (n, 3, 3), valid (n, K).

    rmse_xy_m, bound_xy_m (trajectory-conditional PCRB, true process noise), ratio, in_3sigma (share
    of steps with |error| <= 3 sd in x, y and theta), first_out_s (first step outside, or NaN),
    final_xy_m, max_xy_m."""
    e = mean - true
    e[:, 2] = wrap(e[:, 2])
    sd = np.sqrt(np.maximum(np.einsum("kii->ki", cov), 0.0))
    inside = np.all(np.abs(e) <= 3.0 * sd, axis=1)
    P0 = np.diag(np.asarray(sc.pf.init_std, float) ** 2)
    b = pcrb_trajectory(true, cmds, sc.clock.dt_s, _landmarks(sc), np.asarray(sc.world.process_std, float),
                        sc.sensors.bearing_std_rad, P0, valid)
    exy = np.hypot(e[:, 0], e[:, 1])
    rmse = float(np.sqrt(np.mean(exy ** 2)))
    bound = float(np.sqrt(np.mean(b[:, 0, 0] + b[:, 1, 1])))
    out_k = np.nonzero(~inside)[0]
    return {"rmse_xy_m": rmse, "bound_xy_m": bound, "ratio": rmse / bound, "in_3sigma": float(inside.mean()),
            "first_out_s": float(out_k[0] * sc.clock.dt_s) if out_k.size else math.nan,
            "final_xy_m": float(exy[-1]), "max_xy_m": float(exy.max())}


def judge_run(run: RunResult, bus: dict[str, Any] | None = None) -> dict[str, Any]:
    """Leader judgement and verdict of a run (in process, or rebuilt from a log with its bus section)."""
    sc = run.scenario
    li = run.ids.index(sc.leader_robot.id)
    n = len(run.t_s)
    ok = np.isfinite(run.leader_mean).all(axis=1) & np.isfinite(run.poses[:n, li]).all(axis=1)
    valid = np.isfinite(run.leader_bearings)
    lead = leader_judgement(sc, run.poses[:n, li][ok], np.nan_to_num(run.commands[:, li])[ok],
                            run.leader_mean[ok], run.leader_cov[ok], valid[ok])
    lead["steps_without_estimate"] = int((~ok).sum())
    v = evaluate(Series.from_run(run, bus), sc)
    return {"leader": lead, "verdict": v}


def diagnose_leader(sc: Scenario, oracle: bool) -> dict[str, float]:
    """The leader alone: the waypoint law on its estimate (oracle False, as deployed) or on its true
    pose (oracle True: the filter sees the same kind of path, but its errors do not steer it)."""
    sc = sc.replace(robots=(sc.leader_robot,))
    lid = sc.leader_robot.id
    world = WorldCore(sc)
    core = LeaderCore(sc, lid, sc.rng("agent", lid))
    n, lead = sc.n_steps, sc.leader
    true, mean, cmds = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 2))
    cov, valid = np.empty((n, 3, 3)), np.zeros((n, len(sc.landmarks)), bool)
    index = 0
    for k in range(n):
        obs = world.observe()
        true[k] = world.pose(lid)
        b = [(r.landmark_id, r.bearing_rad, r.valid) for r in obs.bearings[lid]]
        valid[k] = [r.valid for r in obs.bearings[lid]]
        out = core.step(k, b)
        mean[k], cov[k] = out.mean, out.cov
        cmd = out.command
        if oracle:
            cmd, index = waypoint_command(true[k], core.waypoints, index, lead.waypoint_speed_mps,
                                          lead.waypoint_radius_m, lead.waypoint_gain, sc.control.w_max_radps)
            core._last_command = cmd  # the filter predicts with what the robot was told  # noqa: SLF001
        cmds[k] = cmd
        world.advance({lid: cmd})
    out = leader_judgement(sc, true, cmds, mean, cov, valid)
    out["end_x_m"], out["end_y_m"] = float(true[-1, 0]), float(true[-1, 1])
    return out


# ---- follower set points and starts -------------------------------------------------------------


def _pair(base: Scenario, rho_des: float, phi_des: float, start: tuple[float, float], path: str,
          duration_s: float) -> Scenario:
    """A leader and one follower. start = (dx, dy): the follower's start in its leader's frame
    (x ahead, y left), heading as the leader; path: "line" (profile, 0.4 m/s straight) or "scurve"
    (the waypoints_scurve mission, its leader's filter)."""
    sc = load("waypoints_scurve") if path == "scurve" else base
    if path == "line":
        from protocol.scenario import LeaderSpec, Segment
        sc = sc.replace(leader=LeaderSpec(mode="profile", profile=(Segment(0.0, duration_s, 0.4, 0.0),)))
    lead = dataclasses.replace(sc.leader_robot, initial=Pose2D(0.0, 0.0, 0.0))
    dx, dy = start
    f = RobotSpec(id=2, role="follower", initial=Pose2D(dx, dy, 0.0), leader_id=1, rho_des_m=rho_des,
                  phi_des_rad=phi_des, rho0_guess_m=max(1e-3, math.hypot(dx, dy)))
    pf = dataclasses.replace(sc.pf, init_mean=(0.0, 0.0, 0.0))
    return validate(sc.replace(robots=(lead, f), pf=pf, clock=dataclasses.replace(sc.clock, duration_s=duration_s)))


def follower_region(rho_values: Sequence[float], phi_values: Sequence[float],
                    starts: Sequence[tuple[float, float]], path: str = "line", duration_s: float = 16.0,
                    base: Scenario | None = None) -> list[dict[str, Any]]:
    """One run per (rho_des, phi_des, start): its verdict's settling and separation, the time at
    v_max and whether it loops (its heading turns by more than pi relative to its leader's)."""
    base = base or load("paper_2lm")
    rows = []
    for rho in rho_values:
        for phi in phi_values:
            for st in starts:
                try:
                    sc = _pair(base, rho, phi, st, path, duration_s)
                except ScenarioError as e:
                    rows.append({"rho_des": rho, "phi_des": phi, "start": st, "error": str(e)})
                    continue
                run = run_in_process(sc)
                v = evaluate(Series.from_run(run), sc)
                n = len(run.t_s)
                rel = wrap(run.poses[:n, 1, 2] - run.poses[:n, 0, 2])
                turned = float(np.max(np.abs(np.unwrap(rel))))
                rho_t, _ = relative_range_bearing(run.poses[:n, 1], run.poses[:n, 0])
                err = np.abs(rho_t - rho)
                bad = np.nonzero(err > sc.expect.settle_tol_m)[0]
                settle = 0.0 if not bad.size else (math.inf if bad[-1] == n - 1 else float(run.t_s[bad[-1] + 1]))
                sat = float(np.sum(run.commands[:, 1, 0] >= sc.control.v_max_mps - 1e-9) * sc.clock.dt_s)
                chk = {c.name: c for c in v.checks}
                rows.append({"rho_des": rho, "phi_des": phi, "start": st, "passed": v.passed,
                             "settle_s": settle, "min_sep_m": chk["min_separation"].value,
                             "loops": turned > math.pi, "vmax_s": sat,
                             "final_err_m": float(err[-1])})
    return rows


def _seeds(text: str) -> list[int]:
    try:
        if "-" in text:
            a, b = text.split("-", 1)
            return list(range(int(a), int(b) + 1))
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--seeds takes A-B or A,B,C (non-negative integers), got {text!r}") from None


def _cmd_judge(a: argparse.Namespace) -> int:
    if a.log:
        from deploy.logread import bus_health, load_log, run_from_log
        log = load_log(a.log)
        run = run_from_log(log)
        r = judge_run(run, bus_health(log, run.scenario))
        ld = r["leader"]
        print(f"{a.log}: leader RMSE {ld['rmse_xy_m']:.4f} m, bound {ld['bound_xy_m']:.4f} m, ratio {ld['ratio']:.3f}, "
              f"inside 3 sigma {100 * ld['in_3sigma']:.1f} %, {ld['steps_without_estimate']} steps without estimate")
        print(r["verdict"].format())
        return 0 if r["verdict"].passed else 1
    failed = 0
    for name in a.scenarios:
        base = load(name)
        for seed in _seeds(a.seeds):
            r = judge_run(run_in_process(base.with_overrides(seed=seed)))
            ld, v = r["leader"], r["verdict"]
            chk = {c.name: c for c in v.checks}
            print(f"{base.name} seed {seed}: leader RMSE {ld['rmse_xy_m']:.4f} m (bound {ld['bound_xy_m']:.4f}, "
                  f"ratio {ld['ratio']:.3f}), inside 3 sigma {100 * ld['in_3sigma']:.1f} %; settle_rho "
                  f"{chk['settle_rho'].value:.4f} m; min_separation {chk['min_separation'].value:.3f} m; "
                  f"verdict {'PASS' if v.passed else 'FAIL ' + ','.join(v.failed)}")
            failed += not v.passed
        if a.mc:
            from deploy.experiments_leader import leader_accuracy_mc
            m = leader_accuracy_mc(base, a.mc, len(base.landmarks))
            e = m["est"] - m["true"]
            e[..., 2] = wrap(e[..., 2])
            sd = np.sqrt(np.einsum("rkii->rki", m["est_cov"]))
            ins = np.all(np.abs(e) <= 3 * sd, axis=2).mean(axis=1)
            print(f"{base.name} Monte Carlo, {a.mc} runs (seeds {base.seed}-{base.seed + a.mc - 1}, start drawn from "
                  f"the prior, leader alone): RMSE {m['rmse_xy_m']:.4f} m, bound {m['bound_rmse_xy_m']:.4f} m, "
                  f"ratio {m['ratio_xy']:.3f} (theta {m['ratio_theta']:.3f}); inside 3 sigma: mean "
                  f"{100 * ins.mean():.1f} %, worst run {100 * ins.min():.1f} %")
    return 1 if failed else 0


def _cmd_diagnose(a: argparse.Namespace) -> int:
    base = load(a.scenario)
    for q in [float(x) for x in a.pf_std.split(",")]:
        for oracle in (False, True):
            rows = []
            for seed in _seeds(a.seeds):
                sc = base.with_overrides(seed=seed)
                sc = sc.replace(pf=dataclasses.replace(sc.pf, process_std=(q, q, q)))
                if a.no_slow:
                    sc = sc.replace(leader=dataclasses.replace(sc.leader, waypoint_slow_sigma_m=1e9))
                rows.append(diagnose_leader(sc, oracle))
            f = lambda key, fmt: " ".join(format(r[key], fmt) for r in rows)  # noqa: E731
            print(f"pf.process_std {q:g}, law on {'truth ' if oracle else 'estimate'}: RMSE {f('rmse_xy_m', '.3f')} m | "
                  f"inside 3 sigma {f('in_3sigma', '.2f')} | ends at " +
                  " ".join(f"({r['end_x_m']:.1f}, {r['end_y_m']:.1f})" for r in rows))
    return 0


def _cmd_region(a: argparse.Namespace) -> int:
    try:
        rhos = [float(x) for x in a.rho.split(",")]
        phis = [float(x) for x in a.phi.split(",")]
        starts = [(float(x), float(y)) for x, y in (s.split(":") for s in a.starts.split(","))]
    except ValueError:
        raise ValueError(f"--rho and --phi take comma-separated numbers, --starts comma-separated x:y pairs "
                         f"(got --rho {a.rho!r} --phi {a.phi!r} --starts {a.starts!r})") from None
    rows = follower_region(rhos, phis, starts, a.path, a.duration)  # type: ignore[arg-type]
    for r in rows:
        if "error" in r:
            print(f"rho {r['rho_des']:.2f} phi {r['phi_des']:+.2f} start {r['start']}: refused ({r['error']})")
            continue
        print(f"rho {r['rho_des']:.2f} phi {r['phi_des']:+.2f} start ({r['start'][0]:+.2f}, {r['start'][1]:+.2f}): "
              f"{'PASS' if r['passed'] else 'FAIL'} settle {r['settle_s']:.2f} s, min sep {r['min_sep_m']:.3f} m, "
              f"{'LOOPS' if r['loops'] else 'no loop'}, {r['vmax_s']:.2f} s at v_max, final err {r['final_err_m']:.3f} m")
    if a.out:
        _plot_region(rows, rhos, phis, starts, Path(a.out), a.path)
        print(f"wrote {a.out}")
    return 0


def _plot_region(rows, rhos, phis, starts, out: Path, path: str) -> None:
    """One panel per start: a cell per (phi_des, rho_des), coloured by outcome, with its settle time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cmap = matplotlib.colors.ListedColormap(["#d62728", "#ff7f0e", "#2ca02c"])
    fig, axes = plt.subplots(1, len(starts), figsize=(3.3 * len(starts), 3.6), sharey=True, squeeze=False)
    for ax, st in zip(axes[0], starts):
        grid = np.full((len(rhos), len(phis)), np.nan)
        for r in rows:
            if r["start"] != st or "error" in r:
                continue
            i, j = rhos.index(r["rho_des"]), phis.index(r["phi_des"])
            late = math.isfinite(r["settle_s"]) and r["min_sep_m"] >= 0.15 and not r["loops"]
            grid[i, j] = 2 if r["passed"] else (1 if late else 0)
            ax.text(j, i, "loop" if r["loops"] else f"{r['settle_s']:.1f}", ha="center", va="center", fontsize=7)
        ax.imshow(grid, origin="lower", cmap=cmap, vmin=0, vmax=2, aspect="auto")
        ax.set_xticks(range(len(phis)), [f"{p:g}" for p in phis], fontsize=7)
        ax.set_yticks(range(len(rhos)), [f"{r:g}" for r in rhos], fontsize=7)
        ax.set(title=f"start ({st[0]:+.2f}, {st[1]:+.2f}) m in the leader's frame", xlabel="phi_des (rad)")
        ax.title.set_fontsize(8)
    axes[0][0].set_ylabel("rho_des (m)")
    where = "a straight line" if path == "line" else "the waypoints_scurve mission"
    fig.suptitle(f"one follower, leader on {where} at 0.4 m/s: settle time (s) within 5 cm; green: passes "
                 "(settled by 5 s), orange: settles later, red: loops, never settles or closer than 0.15 m", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.waypoints_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    j = sub.add_parser("judge", help="leader error against its bound and its 3 sigma, and the verdict")
    j.add_argument("scenarios", nargs="*", default=["waypoints_scurve", "waypoints_loop"])
    j.add_argument("--seeds", default="1-3", help="seeds: A-B or A,B,C (default 1-3)")
    j.add_argument("--mc", type=int, default=0, metavar="N", help="also N Monte Carlo runs of the leader alone")
    j.add_argument("--log", metavar="MCAP", help="judge a launcher run from its log instead")
    d = sub.add_parser("diagnose", help="the leader alone: the law on its estimate or on its true pose")
    d.add_argument("scenario", nargs="?", default="waypoints_scurve")
    d.add_argument("--pf-std", default="0.05,0.0002", help="PF process noise std per step to try (comma list)")
    d.add_argument("--seeds", default="1-5")
    d.add_argument("--no-slow", action="store_true", help="the law without its slow-down (slow_sigma 1e9 m)")
    g = sub.add_parser("region", help="follower set points and starts: which converge, which loop")
    g.add_argument("--rho", default="0.3,0.45,0.6,1.0,1.5")
    g.add_argument("--phi", default="-1.2,-0.785,-0.3,0,0.3,0.785,1.2")
    g.add_argument("--starts", default="-0.2:0,0:-0.3,0.5:0",
                   help="follower starts in the leader's frame, x:y (m), comma-separated (default: 0.2 m "
                        "behind, 0.3 m to the right, 0.5 m ahead)")
    g.add_argument("--path", choices=("line", "scurve"), default="line")
    g.add_argument("--duration", type=float, default=16.0)
    g.add_argument("--out", metavar="PNG", help="write the region figure")
    a = p.parse_args(argv)
    try:
        return {"judge": _cmd_judge, "diagnose": _cmd_diagnose, "region": _cmd_region}[a.cmd](a)
    except (ScenarioError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
