"""Wall time of a sweep and of the reproduction, serial (--jobs 1) against parallel (--jobs N).

    .venv/bin/python benchmarks/bench_sweep.py [--pairs 5] [--jobs 2] [--runs 4] [--what sweep,reproduce]

Each pair runs the same command line twice, serial and parallel, one right after the other
(alternating which goes first), as fresh processes (`python -m deploy.sweep` /
`python -m deploy.reproduce`): the figure includes interpreter start-up, the pool's start and
pickling results back. Reported per command: the median wall time of each side, the median of
the per-pair ratios serial / parallel, and the range of those ratios. The machine is a shared
2-core box whose speed swings 1.5-2x within minutes: quote the median ratio of pairs.

The sweep: paper_2lm (16 s, 4 robots) over sensors.bearing_std_rad x control.k1 (2 x 2 points),
--runs runs per point. The reproduction: --runs 5 --accuracy-runs 40 (200 runs of 4 kinds, 7 stages, the figures).
CPU time (user + system of the command and its workers) says what the parallel side costs beyond
the serial work: on a machine whose other tenants hold the cores, wall time cannot drop, and the
load average printed says so. Both also check that the parallel run wrote the serial numbers (sweep.json's runs; metrics.json
apart from timings).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
REPRODUCE_ARGS = ("--runs", "5", "--accuracy-runs", "40")  # 40 x 4 + 5 x 8 = 200 runs


def _cmd(what: str, jobs: int, out: Path, runs: int) -> list[str]:
    if what == "sweep":
        return [sys.executable, "-m", "deploy.sweep", "--set", "sensors.bearing_std_rad=0.02,0.05",
                "--set", "control.k1=0.5,0.85", "--runs", str(runs), "--jobs", str(jobs), "--out", str(out), "--quiet"]
    return [sys.executable, "-m", "deploy.reproduce", *REPRODUCE_ARGS, "--jobs", str(jobs), "--out", str(out), "--quiet"]


def _numbers(what: str, out: Path) -> str:
    if what == "sweep":
        return json.dumps([p["runs"] for p in json.loads((out / "sweep.json").read_text())["points"]])

    def strip(d):
        if isinstance(d, dict):
            return {k: strip(v) for k, v in d.items() if k not in ("wall_s", "filter_time_s_per_run", "runtime_s", "engine")}
        return d
    return json.dumps(strip(json.loads((out / "metrics.json").read_text())), sort_keys=True)


def _timed(cmd: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of the command and every process it started). The pool's workers are the fork
    server's children, never waited for by the command, so getrusage misses them: the process tree
    is sampled every 50 ms instead, and each process's last reading summed (a process's last
    < 50 ms of CPU can be missed)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    root = psutil.Process(proc.pid)
    seen: dict[int, float] = {}
    while proc.poll() is None:
        try:
            for q in [root, *root.children(recursive=True)]:
                try:
                    c = q.cpu_times()
                    seen[q.pid] = c.user + c.system
                except psutil.Error:
                    pass
        except psutil.Error:
            pass
        time.sleep(0.05)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}")
    return wall, sum(seen.values())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=5, help="interleaved serial/parallel pairs per command (default 5)")
    p.add_argument("--jobs", type=int, default=2, help="workers of the parallel side (default 2)")
    p.add_argument("--runs", type=int, default=4, help="runs per sweep point (default 4: 16 runs)")
    p.add_argument("--what", default="sweep,reproduce", help="comma-separated: sweep, reproduce")
    args = p.parse_args()
    print(f"python {platform.python_version()}, {platform.machine()}, {os.cpu_count()} cores, jobs {args.jobs}, "
          f"{args.pairs} pairs; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        for what in args.what.split(","):
            ser, par, ratios, cpu_s, cpu_p = [], [], [], [], []
            same = True
            for i in range(args.pairs):
                outs = {1: Path(tmp) / f"{what}_s", args.jobs: Path(tmp) / f"{what}_p"}
                order = [1, args.jobs] if i % 2 == 0 else [args.jobs, 1]
                t = {j: _timed(_cmd(what, j, outs[j], args.runs)) for j in order}
                ser.append(t[1][0])
                par.append(t[args.jobs][0])
                cpu_s.append(t[1][1])
                cpu_p.append(t[args.jobs][1])
                ratios.append(t[1][0] / t[args.jobs][0])
                same = same and _numbers(what, outs[1]) == _numbers(what, outs[args.jobs])
            print(f"{what}: serial median {statistics.median(ser):.2f} s, --jobs {args.jobs} median "
                  f"{statistics.median(par):.2f} s; speed-up (median of pair ratios) {statistics.median(ratios):.2f}x "
                  f"(range {min(ratios):.2f}-{max(ratios):.2f}); same numbers: {same}")
            print(f"  serial s: {' '.join(f'{x:.2f}' for x in ser)}; CPU median {statistics.median(cpu_s):.2f} s")
            print(f"  jobs {args.jobs} s: {' '.join(f'{x:.2f}' for x in par)}; CPU median {statistics.median(cpu_p):.2f} s")
            print(f"  load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
