"""Follower per-step cost: our numpy UKF (+ controller) against filterpy's UKF, side by side.

    .venv/bin/python benchmarks/bench_follower.py [--reps 7] [--steps 2000]

Each rep runs `steps` filter steps of each variant on the same recorded inputs and measurements,
interleaved (ours, filterpy, ours+control, FollowerCore.step) so that load from other processes on
the shared machine hits all of them alike. Reported: median over reps of the mean time per step,
and the ratio filterpy / ours. The machine is a shared 2-core box: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from agents.control.feedback_linearization import FormationController
from agents.estimation.relative_model import step_exact
from agents.estimation.ukf import RelativeUKF, filterpy_hooks
from agents.follower.core import FollowerCore
from protocol.scenario import load


def _inputs(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    u1 = [(0.4 + 0.05 * rng.standard_normal(), 0.3 * rng.standard_normal()) for _ in range(n)]
    u2 = [(0.4 + 0.05 * rng.standard_normal(), 0.3 * rng.standard_normal()) for _ in range(n)]
    z = [np.array([math.pi / 4 + 0.02 * rng.standard_normal(), 0.02 * rng.standard_normal()]) for _ in range(n)]
    return u1, u2, z


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--steps", type=int, default=2000)
    a = ap.parse_args()
    sc = load("paper_2lm")
    p, dt = sc.ukf, sc.clock.dt_s
    spec = sc.robot(2)
    s0 = np.array([0.45, math.pi / 4, 0.0])
    P0 = np.diag(p.p0)
    u1s, u2s, zs = _inputs(a.steps)

    def ours():
        f = RelativeUKF(p, s0, P0)
        t0 = time.perf_counter_ns()
        for u1, u2, z in zip(u1s, u2s, zs):
            f.predict(u1, u2, dt)
            f.update(z)
        return (time.perf_counter_ns() - t0) / a.steps / 1e3

    def ours_ctrl():
        f = RelativeUKF(p, s0, P0)
        c = FormationController(sc.control, spec.rho_des_m, spec.phi_des_rad)
        u2 = (0.0, 0.0)
        t0 = time.perf_counter_ns()
        for u1, z in zip(u1s, zs):
            f.predict(u1, u2, dt)
            f.update(z)
            u2 = c.command(f.x, u1)
        return (time.perf_counter_ns() - t0) / a.steps / 1e3

    def core_step():
        core = FollowerCore(sc, 2)
        t0 = time.perf_counter_ns()
        for k, (u1, z) in enumerate(zip(u1s, zs)):
            core.step(k, float(z[0]), float(z[1]), True, u1)
        return (time.perf_counter_ns() - t0) / a.steps / 1e3

    def filterpy_ukf():
        pts = MerweScaledSigmaPoints(3, alpha=p.alpha, beta=p.beta, kappa=p.kappa)
        f = UnscentedKalmanFilter(3, 2, dt, hx=lambda s: s[1:3].copy(),
                                  fx=lambda s, dt, u1, u2: step_exact(s, u1, u2, dt), points=pts, **filterpy_hooks())
        f.x, f.P, f.Q, f.R = s0.copy(), P0.copy(), np.diag(p.q), np.diag(p.r)
        t0 = time.perf_counter_ns()
        for u1, u2, z in zip(u1s, u2s, zs):
            f.predict(dt=dt, u1=u1, u2=u2)
            f.update(z)
        return (time.perf_counter_ns() - t0) / a.steps / 1e3

    variants = {"ours: UKF predict+update": ours, "ours: UKF + control": ours_ctrl,
                "ours: FollowerCore.step": core_step, "filterpy: UKF predict+update": filterpy_ukf}
    for fn in variants.values():  # warm-up
        fn()
    res: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(a.reps):
        for k, fn in variants.items():
            res[k].append(fn())
    print(f"follower step benchmark: {a.reps} reps x {a.steps} steps, python {platform.python_version()}, "
          f"numpy {np.__version__}, {platform.machine()}")
    print(f"{'variant':32s} {'median us/step':>15s} {'min':>8s} {'max':>8s}")
    for k, v in res.items():
        print(f"{k:32s} {statistics.median(v):15.1f} {min(v):8.1f} {max(v):8.1f}")
    mo, mf = statistics.median(res["ours: UKF predict+update"]), statistics.median(res["filterpy: UKF predict+update"])
    mc = statistics.median(res["ours: UKF + control"])
    print(f"ratio filterpy / ours (UKF): {mf / mo:.1f}x;  goal UKF + control <= 100 us: "
          f"{'met' if mc <= 100 else 'NOT met'} ({mc:.1f} us)")


if __name__ == "__main__":
    main()
