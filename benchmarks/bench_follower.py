"""Follower per-step cost: our UKF (+ controller) against filterpy's UKF, side by side, hot and cold.

    .venv/bin/python benchmarks/bench_follower.py [--reps 7] [--steps 2000] [--cold-steps 400]

Hot: each rep runs `steps` filter steps of each variant on the same recorded inputs and
measurements, back to back, interleaved (ours, ours+control, FollowerCore.step, filterpy) so that
load from other processes on the shared machine hits all of them alike. Reported: median over reps
of the mean time per step, and the ratio filterpy / ours.

Cold: the deployed follower runs one step per tick on a 2-core machine shared by 5 processes, so
its caches are cold at every step. Here, before every single step, the benchmark sleeps 1 ms and
writes one byte in every 64-byte line of a 4 MB bytearray, then times that one step alone;
variants are interleaved step by step. Reported: median (and 90th percentile) over all
`cold-steps` steps of each variant.

The machine is a shared 2-core box: quote medians and ratios.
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

_EVICT_BYTES = 4 * 1024 * 1024
_LINE = 64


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
    ap.add_argument("--cold-steps", type=int, default=400)
    a = ap.parse_args()
    sc = load("paper_2lm")
    p, dt = sc.ukf, sc.clock.dt_s
    spec = sc.robot(2)
    s0 = np.array([0.45, math.pi / 4, 0.0])
    P0 = np.diag(p.p0)
    u1s, u2s, zs = _inputs(a.steps)
    u1c, u2c, zc = _inputs(a.cold_steps, seed=1)

    def make_filterpy():
        pts = MerweScaledSigmaPoints(3, alpha=p.alpha, beta=p.beta, kappa=p.kappa)
        f = UnscentedKalmanFilter(3, 2, dt, hx=lambda s: s[1:3].copy(),
                                  fx=lambda s, dt, u1, u2: step_exact(s, u1, u2, dt), points=pts, **filterpy_hooks())
        f.x, f.P, f.Q, f.R = s0.copy(), P0.copy(), np.diag(p.q), np.diag(p.r)
        return f

    # -- hot: whole loops ----------------------------------------------------------------------------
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
        f = make_filterpy()
        t0 = time.perf_counter_ns()
        for u1, u2, z in zip(u1s, u2s, zs):
            f.predict(dt=dt, u1=u1, u2=u2)
            f.update(z)
        return (time.perf_counter_ns() - t0) / a.steps / 1e3

    # -- cold: one step at a time, caches flushed before each --------------------------------------
    def cold_ours():
        f = RelativeUKF(p, s0, P0)

        def one(k):
            f.predict(u1c[k], u2c[k], dt)
            f.update(zc[k])
        return one

    def cold_ours_ctrl():
        f = RelativeUKF(p, s0, P0)
        c = FormationController(sc.control, spec.rho_des_m, spec.phi_des_rad)
        st = {"u2": (0.0, 0.0)}

        def one(k):
            f.predict(u1c[k], st["u2"], dt)
            f.update(zc[k])
            st["u2"] = c.command(f.x, u1c[k])
        return one

    def cold_core():
        core = FollowerCore(sc, 2)

        def one(k):
            core.step(k, float(zc[k][0]), float(zc[k][1]), True, u1c[k])
        return one

    def cold_filterpy():
        f = make_filterpy()

        def one(k):
            f.predict(dt=dt, u1=u1c[k], u2=u2c[k])
            f.update(zc[k])
        return one

    names = ["ours: UKF predict+update", "ours: UKF + control", "ours: FollowerCore.step",
             "filterpy: UKF predict+update"]
    hot = dict(zip(names, [ours, ours_ctrl, core_step, filterpy_ukf]))
    cold = dict(zip(names, [cold_ours, cold_ours_ctrl, cold_core, cold_filterpy]))

    for fn in hot.values():  # warm-up
        fn()
    res: dict[str, list[float]] = {k: [] for k in names}
    for _ in range(a.reps):
        for k, fn in hot.items():
            res[k].append(fn())

    buf = bytearray(_EVICT_BYTES)
    ones = bytes([1]) * (_EVICT_BYTES // _LINE)
    zeros = bytes(_EVICT_BYTES // _LINE)
    steppers = {k: mk() for k, mk in cold.items()}
    cres: dict[str, list[float]] = {k: [] for k in names}
    clock = time.perf_counter_ns
    for i in range(a.cold_steps):
        for k, one in steppers.items():
            time.sleep(0.001)
            buf[::_LINE] = ones if i & 1 else zeros  # one write per cache line
            t0 = clock()
            one(i)
            cres[k].append((clock() - t0) / 1e3)

    print(f"follower step benchmark: {a.reps} reps x {a.steps} steps hot, {a.cold_steps} steps cold, "
          f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    print(f"{'variant':32s} {'hot median':>11s} {'min':>7s} {'max':>7s} {'cold median':>12s} {'p90':>7s}  (us/step)")
    for k in names:
        v, c = res[k], sorted(cres[k])
        p90 = c[min(len(c) - 1, int(0.9 * len(c)))]
        print(f"{k:32s} {statistics.median(v):11.1f} {min(v):7.1f} {max(v):7.1f} "
              f"{statistics.median(c):12.1f} {p90:7.1f}")
    mo, mf = statistics.median(res[names[0]]), statistics.median(res[names[3]])
    mc = statistics.median(res[names[1]])
    print(f"ratio filterpy / ours (UKF, hot): {mf / mo:.1f}x;  goal UKF + control <= 100 us hot: "
          f"{'met' if mc <= 100 else 'NOT met'} ({mc:.1f} us)")


if __name__ == "__main__":
    main()
