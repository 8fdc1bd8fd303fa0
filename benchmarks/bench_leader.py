"""Leader estimation benchmarks: PF step, resampling (numpy vs filterpy), EKF/EIF step, LeaderCore.step
(hot and cold), Table 1.

    .venv/bin/python benchmarks/bench_leader.py              # timings (medians of --reps repetitions)
    .venv/bin/python benchmarks/bench_leader.py --accuracy 150   # + PF/EKF vs the bound, 150 runs
    .venv/bin/python benchmarks/bench_leader.py --baseline REV   # + the default PF and LeaderCore as
                                                                 #   of git REV (its whole agents/),
                                                                 #   timed interleaved
    .venv/bin/python benchmarks/bench_leader.py --core-only [--baseline REV] [--cold-steps 1000]
                                                                 # only LeaderCore.step, hot and cold

LeaderCore.step (paper_2lm, default PF: Gaussian-sum, 500 particles; bearings of both landmarks every
step) is timed two ways. Hot: --reps repetitions of 400 consecutive steps of a fresh core (median of
the per-repetition means). Cold, as deployed (5 processes on 2 cores, one step per tick, so the
caches are cold at every step): before every single step the benchmark sleeps 1 ms and writes one
byte in every 64-byte line of a 4 MB bytearray, then times that one step alone; the variants (today,
and REV with --baseline) are interleaved step by step. Reported: median, 90th percentile and mean
over the --cold-steps steps (every 10th step also evaluates the observability index, so the median
is the ordinary step, the 90th percentile the step with the index).

The machine is shared: every figure is the median over repetitions, and ratios are measured side by
side in the same repetition loop.
"""

from __future__ import annotations

import argparse
import atexit
import functools
import importlib
import io
import json
import pathlib
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time

import numpy as np
from filterpy.monte_carlo import systematic_resample as fp_systematic

from agents.estimation import leader_model as lmod
from agents.estimation.registry import make_leader_filter
from agents.estimation.resampling import systematic_indices
from agents.leader.core import LeaderCore
from deploy.experiments_leader import PAPER_TABLES, leader_accuracy_mc, table_runtime_and_errors
from protocol.angles import wrap
from protocol.scenario import load

LM2 = np.array([[5.0, 5.0], [10.0, -5.0]])
VARIANTS = {
    "bootstrap": {"proposal": "bootstrap", "preserve_moments": False},
    "bootstrap+mm": {"proposal": "bootstrap"},
    "linearized": {"proposal": "linearized"},
    "gaussian_sum": {"proposal": "gaussian_sum"},
}


@functools.lru_cache(maxsize=None)
def _agents_at(rev: str):
    """(particle_filter, leader.core) modules of agents/ as of git `rev`: `git archive` of agents/
    into a temporary folder, imported as a separate copy of the package (today's protocol/), so
    the filter and the core of `rev` run with all of that revision's agents/ modules, whatever
    its layout. Today's agents modules are set aside in sys.modules meanwhile and put back."""
    root = pathlib.Path(__file__).resolve().parents[1]
    tmp = tempfile.mkdtemp(prefix=f"bench_leader-{rev}-")
    atexit.register(shutil.rmtree, tmp, True)
    tar = subprocess.run(["git", "archive", rev, "agents"], cwd=root, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(tmp)

    def agents_modules() -> list[str]:
        return [k for k in sys.modules if k == "agents" or k.startswith("agents.")]

    today = {k: sys.modules.pop(k) for k in agents_modules()}
    sys.path.insert(0, tmp)
    try:
        pf = importlib.import_module("agents.estimation.particle_filter")
        core = importlib.import_module("agents.leader.core")
    finally:
        sys.path.remove(tmp)
        for k in agents_modules():
            del sys.modules[k]
        sys.modules.update(today)
    return pf, core


def load_baseline(rev: str):
    """BearingParticleFilter as of git `rev` (see _agents_at), for side-by-side timing."""
    return _agents_at(rev)[0].BearingParticleFilter


def load_baseline_core(rev: str):
    """LeaderCore as of git `rev` (see _agents_at), for side-by-side timing."""
    return _agents_at(rev)[1].LeaderCore


def _measurements(steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A consistent truth (v = 0.4, w = 0.1, Tc = 0.01, q = 0.005) and its noisy bearings (steps, 2)."""
    g = np.random.default_rng(seed)
    x = np.zeros(3)
    zs = np.empty((steps, 2))
    for k in range(steps):
        x = lmod.step(x, 0.4, 0.1, 0.01) + 0.005 * g.standard_normal(3)
        zs[k] = wrap(lmod.bearings(x, LM2) + 0.05 * g.standard_normal(2))
    return zs


def _step_us(f, zs: np.ndarray, dt: float = 0.01) -> float:
    """Mean time per predict+update step over the bearings zs (steps + 1, 2), microseconds."""
    f.update(zs[0])
    t0 = time.perf_counter()
    for k in range(1, len(zs)):
        f.predict(0.4, 0.1, dt)
        f.update(zs[k])
    return (time.perf_counter() - t0) / (len(zs) - 1) * 1e6


def _median_step_us(make, steps: int, reps: int, dt: float = 0.01) -> float:
    """Median over reps of the mean time per predict+update step (consistent bearings), microseconds."""
    zs = _measurements(steps + 1)
    return statistics.median(_step_us(make(r), zs, dt) for r in range(reps))


def _pf_today(params, landmarks_xy, rng, *, n_particles=None, **options):
    """Today's PF from the filter registry, called like BearingParticleFilter (as the baseline is)."""
    return make_leader_filter("pf", params, landmarks_xy, rng, n_particles=n_particles, pf_options=options)


def bench_pf(reps: int, baseline: str | None = None) -> dict:
    """Every variant is timed once per repetition, interleaved, so load from other work hits all alike.
    With `baseline`, the default (gaussian_sum) PF as of that git revision is timed in the same loop."""
    sc = load("accuracy_2lm")
    variants = {name: (_pf_today, opts) for name, opts in VARIANTS.items()}
    if baseline:
        variants[f"gs@{baseline}"[:14]] = (load_baseline(baseline), VARIANTS["gaussian_sum"])
    res: dict = {"_names": list(variants)}
    for n, steps in ((500, 400), (50_000, 40)):
        zs = _measurements(steps + 1)
        times: dict = {name: [] for name in variants}
        for r in range(reps):
            for name, (cls, opts) in variants.items():
                f = cls(sc.pf, LM2, np.random.default_rng(r), n_particles=n, **opts)
                times[name].append(_step_us(f, zs))
        for name in variants:
            res[(name, n)] = statistics.median(times[name])
            res[(name, n, "all")] = times[name]
    return res


def bench_resampling(reps: int) -> dict:
    """numpy searchsorted vs filterpy's loop, same weights, interleaved; medians in microseconds."""
    res = {}
    g = np.random.default_rng(0)
    for n in (500, 5000, 50_000):
        w = g.exponential(size=n)
        w /= w.sum()
        ours, theirs = [], []
        loops = max(1, 20000 // n)
        for _ in range(reps):
            t0 = time.perf_counter()
            for _ in range(loops):
                systematic_indices(w, 0.5)
            t1 = time.perf_counter()
            for _ in range(loops):
                fp_systematic(w)
            t2 = time.perf_counter()
            ours.append((t1 - t0) / loops * 1e6)
            theirs.append((t2 - t1) / loops * 1e6)
        res[n] = (statistics.median(ours), statistics.median(theirs))
    return res


def bench_kf(reps: int) -> dict:
    sc = load("table_2lm")
    def make(kind: str):
        return lambda r: make_leader_filter(kind, sc.pf, LM2, np.random.default_rng(r))

    return {kind: _median_step_us(make(kind), 2000, reps) for kind in ("ekf", "eif")}


_EVICT_BYTES = 4 * 1024 * 1024
_LINE = 64


def bench_core(reps: int, cold_steps: int, baseline: str | None = None) -> dict:
    """LeaderCore.step on paper_2lm with both landmark bearings, hot and cold (module docstring);
    with `baseline`, the core as of that revision in the same loops. Microseconds per step."""
    sc = load("paper_2lm")
    b = [(1, 0.7, True), (2, -0.4, True)]
    variants = {"today": LeaderCore}
    if baseline:
        variants[f"@{baseline}"[:14]] = load_baseline_core(baseline)
    clock = time.perf_counter_ns

    def hot(cls, seed: int) -> float:
        core = cls(sc, 1, np.random.default_rng(seed))
        t0 = clock()
        for k in range(400):
            core.step(k, b)
        return (clock() - t0) / 400 / 1e3

    for cls in variants.values():  # warm-up
        hot(cls, 0)
    res: dict = {"_names": list(variants)}
    for name in variants:
        res[(name, "hot")] = []
    for r in range(reps):
        for name, cls in variants.items():
            res[(name, "hot")].append(hot(cls, r))
    buf = bytearray(_EVICT_BYTES)
    ones = bytes([1]) * (_EVICT_BYTES // _LINE)
    zeros = bytes(_EVICT_BYTES // _LINE)
    cores = {name: cls(sc, 1, np.random.default_rng(0)) for name, cls in variants.items()}
    cold: dict = {name: [] for name in variants}
    for i in range(cold_steps):
        for name, core in cores.items():
            time.sleep(0.001)
            buf[::_LINE] = ones if i & 1 else zeros  # one write per cache line
            t0 = clock()
            core.step(i, b)
            cold[name].append((clock() - t0) / 1e3)
    for name in variants:
        c = sorted(cold[name])
        res[(name, "cold")] = cold[name]
        res[name] = {"hot": statistics.median(res[(name, "hot")]), "cold": statistics.median(c),
                     "cold_p90": c[min(len(c) - 1, int(0.9 * len(c)))], "cold_mean": statistics.mean(c)}
    return res


def _print_core(reps: int, cold_steps: int, baseline: str | None) -> None:
    core = bench_core(reps, cold_steps, baseline)
    print(f"LeaderCore.step (paper_2lm, PF gaussian_sum 500, 2 bearings; update + estimate + command + "
          f"observability index), us: hot = median of {reps} x 400 steps, cold = {cold_steps} single steps")
    print(f"  {'variant':<16}{'hot':>8}{'cold median':>13}{'cold p90':>10}{'cold mean':>11}")
    for name in core["_names"]:
        r = core[name]
        print(f"  {name:<16}{r['hot']:>8.1f}{r['cold']:>13.1f}{r['cold_p90']:>10.1f}{r['cold_mean']:>11.1f}")
    if baseline:
        base = core["_names"][-1]
        ratios = [x / y for x, y in zip(core[(base, "hot")], core[("today", "hot")])]
        print(f"  {base} / today: hot {core[base]['hot'] / core['today']['hot']:.2f}x (median of per-rep ratios "
              f"{statistics.median(ratios):.2f}), cold median {core[base]['cold'] / core['today']['cold']:.2f}x, "
              f"cold p90 {core[base]['cold_p90'] / core['today']['cold_p90']:.2f}x, "
              f"cold mean {core[base]['cold_mean'] / core['today']['cold_mean']:.2f}x")


def bench_table(reps: int) -> dict:
    tab = table_runtime_and_errors(load("table_2lm"), reps)
    return {key: row["runtime_s"] for key, row in tab["results"].items()} | {
        "_median": {key: float(np.median(row["runtime_s_runs"])) for key, row in tab["results"].items()}}


def accuracy(n_runs: int) -> dict:
    sc = load("accuracy_2lm")
    out = {}
    for name, kind, opts in (("PF gaussian_sum (default)", "pf", None), ("EKF", "ekf", None),
                             ("PF bootstrap (plain)", "pf", {"proposal": "bootstrap", "preserve_moments": False}),
                             ("PF linearized proposal", "pf", {"proposal": "linearized"})):
        r = leader_accuracy_mc(sc, n_runs, 2, filter_kind=kind, pf_options=opts)
        out[name] = {k: r[k] for k in ("rmse_xy_m", "bound_rmse_xy_m", "ratio_xy", "rmse_theta_rad",
                                      "bound_rmse_theta_rad", "ratio_theta", "avg_bound_rmse_xy_m")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--accuracy", type=int, default=0, help="Monte Carlo runs for the accuracy check (0 = skip)")
    ap.add_argument("--baseline", default=None,
                    help="git revision whose default PF and LeaderCore are timed alongside today's")
    ap.add_argument("--pf-only", action="store_true", help="only the PF step timings (and --accuracy)")
    ap.add_argument("--core-only", action="store_true", help="only LeaderCore.step, hot and cold")
    ap.add_argument("--cold-steps", type=int, default=400, help="single cold LeaderCore steps per variant")
    a = ap.parse_args()
    if a.core_only:
        _print_core(a.reps, a.cold_steps, a.baseline)
        return
    pf = bench_pf(a.reps, a.baseline)
    print("PF predict+update, median us/step over", a.reps, "reps (2 landmarks)")
    print(f"  {'proposal':<14}{'N=500':>10}{'N=50000':>12}   goals: <=100 us, <=6000 us")
    for prop in pf["_names"]:
        print(f"  {prop:<14}{pf[(prop, 500)]:>10.0f}{pf[(prop, 50_000)]:>12.0f}")
    print("  (bootstrap+mm: with moment restoration after resampling; gaussian_sum is the default)")
    if a.baseline:
        base = pf["_names"][-1]
        for n in (500, 50_000):
            ratios = [x / y for x, y in zip(pf[("gaussian_sum", n, "all")], pf[(base, n, "all")])]
            print(f"  N={n}: gaussian_sum / {base}: median of per-rep ratios {statistics.median(ratios):.3f}"
                  f" (range {min(ratios):.3f}-{max(ratios):.3f})")
    if a.pf_only:
        if a.accuracy:
            _print_accuracy(a.accuracy)
        return
    rs = bench_resampling(a.reps)
    print("Systematic resampling, median us: numpy searchsorted vs filterpy (Python loop)")
    for n, (o, t) in rs.items():
        print(f"  N={n:<6} numpy {o:9.1f}   filterpy {t:9.1f}   speed-up x{t / o:.1f}")
    kf = bench_kf(a.reps)
    print(f"EKF step {kf['ekf']:.0f} us, EIF step {kf['eif']:.0f} us (predict + update, 2 landmarks)")
    _print_core(a.reps, a.cold_steps, a.baseline)
    tb = bench_table(a.reps)
    print(f"Table 1 (Tc = 0.2 s, 14 s = 70 steps): total filter time per run, mean over {a.reps} runs")
    for k in (1, 2):
        pf_t, eif_t, ekf_t = tb[("pf", k)], tb[("eif", k)], tb[("ekf", k)]
        pp, pe = PAPER_TABLES[("pf", k)]["runtime_s"], PAPER_TABLES[("eif", k)]["runtime_s"]
        print(f"  {k} lm: PF {pf_t * 1e3:.1f} ms, EIF {eif_t * 1e3:.2f} ms, EKF {ekf_t * 1e3:.2f} ms;"
              f" PF/EIF x{pf_t / eif_t:.1f}  (paper: PF {pp} s, EIF {pe} s, x{pp / pe:.1f})")
    if a.accuracy:
        _print_accuracy(a.accuracy)


def _print_accuracy(n_runs: int) -> None:
    acc = accuracy(n_runs)
    print(f"Accuracy, accuracy_2lm, {n_runs} runs x 16 s, 2 landmarks, 500 particles")
    for name, r in acc.items():
        print(f"  {name:<28} RMSE xy {r['rmse_xy_m']:.4f} m  bound {r['bound_rmse_xy_m']:.4f}  "
              f"ratio {r['ratio_xy']:.3f} | theta ratio {r['ratio_theta']:.3f}")
    print(json.dumps(acc))


if __name__ == "__main__":
    main()
