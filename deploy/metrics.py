"""Figures of merit of one run, shared by the in-process reproduction and the log report.

Everything is computed from a `deploy.sim.RunResult`, whether it came from `run_in_process` or was
rebuilt from an MCAP log (`deploy.logread.load_run`): same input structure, same numbers.

Definitions (t_k = k * dt, errors wrapped for angles):
- leader.rmse_xy_m     = sqrt(mean_k |p_hat_k - p_k|^2)            over the whole run
- leader.rmse_theta_rad = sqrt(mean_k wrap(theta_hat_k - theta_k)^2)
- formation.rmse_rho_m  = sqrt(mean_{k: t_k >= t_conv, f} (rho_f,k - rho_des_f)^2)   (true rho)
- formation.rmse_phi_rad = the same for wrap(phi_f,k - phi_des_f)                      (true phi)
- formation.min_v_mps   = min over every robot and step of the commanded v
- formation.settle_s[f] = first time after which |rho_f - rho_des_f| <= 5 cm holds to the end
- estimation.*          = follower UKF errors (estimate minus truth) after t_conv
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from deploy.sim import RunResult
from protocol.angles import wrap

__all__ = ["leader_errors", "run_metrics", "T_CONVERGED_S", "RHO_TOL_M"]

T_CONVERGED_S = 5.0
RHO_TOL_M = 0.05




def leader_errors(run: RunResult) -> dict[str, np.ndarray]:
    """Per-step leader errors: xy (m, Euclidean), x, y (m), theta (rad, wrapped), bearing (rad)."""
    li = run.ids.index(run.scenario.leader_robot.id)
    true = run.poses[:-1, li]
    est = run.leader_mean
    ex, ey = est[:, 0] - true[:, 0], est[:, 1] - true[:, 1]
    out = {
        "x": ex,
        "y": ey,
        "xy": np.hypot(ex, ey),
        "theta": wrap(est[:, 2] - true[:, 2]),
    }
    # Bearing error: bearings predicted from the estimate against the true ones.
    lms = sorted(run.scenario.landmarks, key=lambda l: l.id)
    if lms:
        lm = np.array([[l.x_m, l.y_m] for l in lms])
        pred = wrap(np.arctan2(lm[None, :, 1] - est[:, None, 1], lm[None, :, 0] - est[:, None, 0]) - est[:, None, 2])
        out["bearing"] = wrap(pred - run.true_bearings())
    else:
        out["bearing"] = np.zeros((len(est), 0))
    return out


def _rms(a: np.ndarray) -> float:
    """RMS over the finite values (a run with bus.estimate_every_steps > 1 has estimates on some
    steps only); NaN when there are none."""
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def _settle_time(t: np.ndarray, err: np.ndarray, tol: float) -> float:
    bad = np.nonzero(np.abs(err) > tol)[0]
    if bad.size == 0:
        return 0.0
    if bad[-1] == len(err) - 1:
        return float("inf")
    return float(t[bad[-1] + 1])


def run_metrics(run: RunResult, t_conv_s: float = T_CONVERGED_S) -> dict[str, Any]:
    """The metrics dict of one run (JSON-ready: floats, ints, strings, nested dicts)."""
    sc = run.scenario
    le = leader_errors(run)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "seed": sc.seed,
        "n_landmarks": len(sc.landmarks),
        "steps": int(len(run.t_s)),
        "dt_s": sc.clock.dt_s,
        "leader": {
            "rmse_xy_m": _rms(le["xy"]),
            "rmse_theta_rad": _rms(le["theta"]),
            "max_xy_m": float(np.nanmax(le["xy"])) if np.isfinite(le["xy"]).any() else float("nan"),
            "final_xy_m": float(le["xy"][np.isfinite(le["xy"])][-1]) if np.isfinite(le["xy"]).any() else float("nan"),
            "rmse_bearing_rad": _rms(le["bearing"]),
        },
    }
    if run.follower_ids:
        mask = run.t_s >= t_conv_s
        specs = [sc.robot(f) for f in run.follower_ids]
        rho_des = np.array([s.rho_des_m for s in specs])
        phi_des = np.array([s.phi_des_rad for s in specs])
        e_rho = run.follower_true[:, :, 0] - rho_des[None, :]
        e_phi = wrap(run.follower_true[:, :, 1] - phi_des[None, :])
        est_err = run.follower_s - run.follower_true
        est_err[:, :, 1:] = wrap(est_err[:, :, 1:])
        per = {}
        for j, f in enumerate(run.follower_ids):
            per[str(f)] = {
                "leader_id": specs[j].leader_id,
                "rho_des_m": float(rho_des[j]),
                "rmse_rho_m": _rms(e_rho[mask, j]),
                "rmse_phi_rad": _rms(e_phi[mask, j]),
                "settle_s": _settle_time(run.t_s, e_rho[:, j], RHO_TOL_M),
                "min_true_rho_m": float(np.min(run.follower_true[:, j, 0])),
                "est_rmse_rho_m": _rms(est_err[mask, j, 0]),
                "est_rmse_phi_rad": _rms(est_err[mask, j, 1]),
                "est_rmse_alpha_rad": _rms(est_err[mask, j, 2]),
            }
        out["formation"] = {
            "t_converged_s": t_conv_s,
            "rmse_rho_m": _rms(e_rho[mask]),
            "rmse_phi_rad": _rms(e_phi[mask]),
            "max_abs_rho_err_m": float(np.max(np.abs(e_rho[mask]))) if mask.any() else float("nan"),
            "min_v_mps": float(np.min(run.commands[:, :, 0])),
            "max_abs_w_radps": float(np.max(np.abs(run.commands[:, :, 1]))),
            "settle_s_max": max(p["settle_s"] for p in per.values()),
            "min_true_rho_m": min(p["min_true_rho_m"] for p in per.values()),
            "followers": per,
        }
        out["estimation"] = {
            "rmse_rho_m": _rms(est_err[mask, :, 0]),
            "rmse_phi_rad": _rms(est_err[mask, :, 1]),
            "rmse_alpha_rad": _rms(est_err[mask, :, 2]),
            "max_abs_phi_rad": float(np.max(np.abs(est_err[mask, :, 1]))) if mask.any() else float("nan"),
            "max_abs_alpha_rad": float(np.max(np.abs(est_err[mask, :, 2]))) if mask.any() else float("nan"),
        }
    return _finite_or_str(out)


def _finite_or_str(d: Any) -> Any:
    """JSON has no inf/NaN: write them as strings so the file stays valid JSON."""
    if isinstance(d, dict):
        return {k: _finite_or_str(v) for k, v in d.items()}
    if isinstance(d, float) and not math.isfinite(d):
        return str(d)
    return d
