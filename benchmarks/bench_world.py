"""World per-step cost: WorldCore.observe() and .advance() of this tree against an older copy, hot and cold.

    git archive <rev> | tar -x -C /tmp/world_old      # the copy to compare with (e.g. <rev> = HEAD~1)
    .venv/bin/python benchmarks/bench_world.py [--old /tmp/world_old] [--reps 7] [--steps 1600]
                                               [--cold-steps 400] [--scenario paper_2lm]

Measured (2-core shared x86_64 box, python 3.11.7, numpy 2.4.6; `git archive 190d8ef` as the old
copy; `.venv/bin/python benchmarks/bench_world.py`, medians, us per call): paper_2lm (4 robots)
observe 29.2 -> 10.6 hot, 112 -> 57 cold; advance 19.9 -> 5.4 hot, 90 -> 47 cold; both 49.2 -> 16.0
hot (3.1x). echelon_16 (`--scenario echelon_16`): observe 91 -> 35 hot, 144 -> 70 cold; advance
24.0 -> 13.8 hot, 74 -> 45 cold. Cold figures move by ~30 % from run to run on this box; the ratios
(~2x cold) hold. Poses identical bit for bit, readings within 1.8e-15, same generator states.

Before timing, both versions run the same commands side by side (3000 steps of paper_2lm, 500 of
echelon_16, with a field of view and a range limit so that `valid` flips) and the script prints the
largest difference of poses and observations and whether both random generators end in the same state.

Hot: each rep runs `steps` steps (observe, then advance with a fixed command table) of the old core
and the new one, interleaved, timing observe and advance calls separately; reported: the median
over reps of the mean time per call. Cold: the deployed world runs one step per tick on a 2-core
machine shared by 5 processes, so its caches are cold at every call. Before every single call the
benchmark sleeps 1 ms and writes one byte in every 64-byte line of a 4 MB bytearray (as
benchmarks/bench_follower.py), then times that call alone; old and new are interleaved call by call.
Reported: median (and 90th percentile) over all `cold-steps` calls. The machine is a shared 2-core
box: quote medians.
"""

from __future__ import annotations

import argparse
import importlib
import math
import pathlib
import platform
import re
import statistics
import sys
import tempfile
import time

import numpy as np

from protocol.scenario import SensorSpec, load
from world.core import WorldCore

_EVICT_BYTES = 4 * 1024 * 1024
_LINE = 64


def load_old(old_root: str):
    """The old copy's world/{kinematics,sensing,core}.py as package `world_old` (imports rewritten)."""
    src = pathlib.Path(old_root) / "world"
    dst = pathlib.Path(tempfile.mkdtemp(prefix="bench_world_")) / "world_old"
    dst.mkdir()
    (dst / "__init__.py").write_text("")
    for name in ("kinematics", "sensing", "core"):
        text = (src / f"{name}.py").read_text()
        (dst / f"{name}.py").write_text(re.sub(r"\bworld\.(kinematics|sensing|core)\b", r"world_old.\1", text))
    sys.path.insert(0, str(dst.parent))
    return importlib.import_module("world_old.core").WorldCore


def commands_for(ids, n: int, seed: int = 0):
    """A table of n steps of (v, w) per robot, the same for both versions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        vs = (0.4 + 0.1 * rng.standard_normal(len(ids))).tolist()
        ws = (0.5 * rng.standard_normal(len(ids))).tolist()
        out.append({r: (v, w) for r, v, w in zip(ids, vs, ws)})
    return out


def _obs_vec(o):
    vals = []
    for rid in sorted(o.bearings):
        for b in o.bearings[rid]:
            vals.append((b.landmark_id, b.bearing_rad, b.valid))
    for rid in sorted(o.relative):
        r = o.relative[rid]
        vals.append((r.leader_id, r.phi_rad, r.alpha_rad, r.valid))
    return vals


def compare(Old, sc, steps: int) -> tuple[float, float, int, bool]:
    """(max |pose diff|, max |reading diff|, flags or ids that differ, generators in the same state)."""
    a, b = Old(sc), WorldCore(sc)
    cmds = commands_for(a.ids, steps, seed=3)
    dp = dobs = 0.0
    bad = 0
    for k in range(steps):
        oa, ob = a.observe(), b.observe()
        if (oa.step, oa.time_s) != (ob.step, ob.time_s):
            bad += 1
        for ra, rb in zip(_obs_vec(oa), _obs_vec(ob), strict=True):
            if ra[0] != rb[0] or ra[-1] != rb[-1]:
                bad += 1
            for x, y in zip(ra[1:-1], rb[1:-1]):
                d = abs(x - y)
                dobs = max(dobs, min(d, 2 * math.pi - d))  # a wrap across +-pi is no difference
        a.advance(cmds[k])
        b.advance(cmds[k])
        dp = max(dp, float(np.max(np.abs(a.poses - b.poses))))
    same_rng = (a._rng_sensor.bit_generator.state == b._rng_sensor.bit_generator.state
                and a._rng_process.bit_generator.state == b._rng_process.bit_generator.state)
    return dp, dobs, bad, same_rng


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--old", default="/tmp/world_old")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--steps", type=int, default=1600)
    ap.add_argument("--cold-steps", type=int, default=400)
    ap.add_argument("--scenario", default="paper_2lm")
    ap.add_argument("--no-check", action="store_true")
    a = ap.parse_args()
    Old = load_old(a.old)

    if not a.no_check:
        for name, n in (("paper_2lm", 3000), ("echelon_16", 500)):
            sc = load(name)
            for label, s in (("", sc), (" fov 100 deg, range 6 m",
                                        sc.replace(sensors=SensorSpec(
                                            bearing_std_rad=sc.sensors.bearing_std_rad,
                                            phi_std_rad=sc.sensors.phi_std_rad,
                                            alpha_std_rad=sc.sensors.alpha_std_rad,
                                            fov_rad=math.radians(100), range_m=6.0)))):
                dp, do, bad, same = compare(Old, s, n)
                print(f"check {name}{label}, {n} steps: max |pose diff| {dp:.3g}, max |reading diff| {do:.3g}, "
                      f"differing ids/flags {bad}, generators end in the same state: {same}")

    sc = load(a.scenario)
    variants = {"old": Old, "new": WorldCore}
    cmds = commands_for(WorldCore(sc).ids, max(a.steps, a.cold_steps))

    def hot(cls):
        wc = cls(sc)
        t_obs = t_adv = 0
        clock = time.perf_counter_ns
        for k in range(a.steps):
            t0 = clock()
            wc.observe()
            t1 = clock()
            wc.advance(cmds[k])
            t2 = clock()
            t_obs += t1 - t0
            t_adv += t2 - t1
        return t_obs / a.steps / 1e3, t_adv / a.steps / 1e3

    for cls in variants.values():  # warm-up
        hot(cls)
    res = {(v, c): [] for v in variants for c in ("observe", "advance", "both")}
    for _ in range(a.reps):
        for v, cls in variants.items():
            o, d = hot(cls)
            res[(v, "observe")].append(o)
            res[(v, "advance")].append(d)
            res[(v, "both")].append(o + d)

    buf = bytearray(_EVICT_BYTES)
    ones = bytes([1]) * (_EVICT_BYTES // _LINE)
    zeros = bytes(_EVICT_BYTES // _LINE)
    cores = {v: cls(sc) for v, cls in variants.items()}
    cres = {(v, c): [] for v in variants for c in ("observe", "advance")}
    clock = time.perf_counter_ns
    for i in range(a.cold_steps):
        for call in ("observe", "advance"):
            for v, wc in cores.items():
                time.sleep(0.001)
                buf[::_LINE] = ones if i & 1 else zeros  # one write per cache line
                if call == "observe":
                    t0 = clock()
                    wc.observe()
                    t1 = clock()
                else:
                    c = cmds[i]
                    t0 = clock()
                    wc.advance(c)
                    t1 = clock()
                cres[(v, call)].append((t1 - t0) / 1e3)

    print(f"world step benchmark, {a.scenario} ({len(cores['new'].ids)} robots): {a.reps} reps x {a.steps} "
          f"steps hot, {a.cold_steps} steps cold, python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}")
    print(f"{'call':10s} {'old hot':>8s} {'new hot':>8s} {'ratio':>6s}   {'old cold':>9s} {'p90':>6s} "
          f"{'new cold':>9s} {'p90':>6s} {'ratio':>6s}  (us/call, medians)")
    for c in ("observe", "advance", "both"):
        ho, hn = statistics.median(res[("old", c)]), statistics.median(res[("new", c)])
        line = f"{c:10s} {ho:8.1f} {hn:8.1f} {ho / hn:5.1f}x"
        if c != "both":
            co, cn = sorted(cres[("old", c)]), sorted(cres[("new", c)])
            p90 = lambda s: s[min(len(s) - 1, int(0.9 * len(s)))]  # noqa: E731
            mo, mn = statistics.median(co), statistics.median(cn)
            line += f"   {mo:9.1f} {p90(co):6.1f} {mn:9.1f} {p90(cn):6.1f} {mo / mn:5.1f}x"
        print(line)


if __name__ == "__main__":
    main()
