"""Benchmark: the deployed system, one OS process per robot, on this machine.

    .venv/bin/python benchmarks/bench_processes.py [--reps 3] [--duration 8]

Prints, as medians over --reps runs (each configuration run in turn, interleaved, in one session):
- lockstep speed of the paper scenario (simulated seconds per wall second), for
    a) world + 4 robots as Zenoh peers (direct links), no recorder;
    b) the full launcher with --zenoh-mode client: router, recorder, world, 4 robots as clients of
       the router (a star: every frame crosses the router);
    c) the full launcher as it runs by default: the same processes as Zenoh peers (the router
       only introduces them), the recorder 19 nice levels lower;
  and, for the launcher, the wall time of the whole command (start-up, stepping, the recorder
  catching up and finishing the log, shut-down; --no-report);
- realtime (Tc = 10 ms, 4 robots), direct peers and the launcher (default, peers): tick-to-command
  latency p50/p99 (send time of the command minus that of the tick) and the fraction of late ticks;
- CPU per simulation step of every process, split by thread (main thread, other Python threads,
  Zenoh's runtime threads), for the direct-peer and realtime runs;
- resident memory per process (max RSS sampled every 0.5 s).
Speed and latency come from the world's own --summary JSON (its stepping only).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _sample_rss(procs: dict[str, subprocess.Popen], rss: dict[str, int]) -> None:
    for name, p in procs.items():
        if p.poll() is None:
            try:
                rss[name] = max(rss.get(name, 0), psutil.Process(p.pid).memory_info().rss)
            except psutil.Error:
                pass


def _thread_cpu(procs: dict[str, subprocess.Popen]) -> dict[str, dict[str, int]]:
    """CPU time (ns, /proc/PID/task/TID/schedstat) per process and thread. Zenoh's threads are named
    by runtime (rx-0, tx-0, net-0, acc-0, app-0); the main thread is "main"; every other Python
    thread (zenoh-python's callback threads, the heartbeat) is "python"."""
    out: dict[str, dict[str, int]] = {}
    for name, p in procs.items():
        if p.poll() is not None:
            continue
        per: dict[str, int] = {}
        try:
            for tid in os.listdir(f"/proc/{p.pid}/task"):
                base = f"/proc/{p.pid}/task/{tid}"
                with open(f"{base}/comm") as f:
                    comm = "main" if int(tid) == p.pid else f.read().strip()
                with open(f"{base}/schedstat") as f:
                    per[comm] = per.get(comm, 0) + int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue
        out[name] = per
    return out


def _cpu_per_step(samples: list[tuple[float, dict]], t_start: float, t_end: float, steps_per_s: float) -> dict:
    """us of CPU per simulation step, per process and thread, between the first and the last sample
    taken inside [t_start, t_end] (the world's stepping, start-up and shutdown excluded)."""
    inside = [(t, s) for t, s in samples if t_start <= t <= t_end and len(s) == len(samples[0][1])]
    if len(inside) < 2:
        return {}
    (t0, a), (t1, b) = inside[0], inside[-1]
    steps = (t1 - t0) * steps_per_s
    return {proc: {th: (ns - a.get(proc, {}).get(th, 0)) / 1e3 / steps for th, ns in per.items()}
            for proc, per in b.items()}


def run_direct(tmp: Path, duration: float, clock: str) -> dict:
    """World listening, robots connecting to it as peers; no router, no recorder."""
    from protocol.transport.zenoh_transport import free_tcp_endpoint
    from protocol.signing import generate_key, save_key

    key = tmp / "k.key"
    if not key.exists():
        save_key(key, generate_key())
    ep = free_tcp_endpoint()
    summary = tmp / f"summary-{clock}.json"
    common = ["--key-file", str(key), "--log-level", "WARNING"]
    procs = {"world": subprocess.Popen([PY, "-m", "world", "--duration", str(duration), "--clock", clock,
                                        "--summary", str(summary), "--listen", ep, *common], cwd=ROOT)}
    time.sleep(0.3)
    procs["leader1"] = subprocess.Popen([PY, "-m", "agents.leader", "--connect", ep, *common], cwd=ROOT)
    for i in (2, 3, 4):
        procs[f"follower{i}"] = subprocess.Popen([PY, "-m", "agents.follower", "--id", str(i), "--connect", ep,
                                                  *common], cwd=ROOT)
    rss: dict[str, int] = {}
    samples: list[tuple[float, dict]] = []
    last_rss = 0.0
    while procs["world"].poll() is None:
        now = time.monotonic()
        if now - last_rss >= 0.5:
            _sample_rss(procs, rss)
            last_rss = now
        samples.append((time.monotonic(), _thread_cpu(procs)))
        time.sleep(0.1)
    t_exit = time.monotonic()
    for p in procs.values():
        p.wait(30)
    out = json.loads(summary.read_text())
    out["max_rss_mb"] = {k: v / 2**20 for k, v in rss.items()}
    # the world steps for wall_s, then sends STOPPED (3 x 50 ms) and lingers 0.5 s before exiting
    t_end = t_exit - 0.5 - 0.15
    samples = [x for x in samples if len(x[1]) == len(procs)]
    if samples:
        out["cpu_us_per_step"] = _cpu_per_step(samples, t_end - out["wall_s"] + 0.3, t_end - 0.1,
                                               out["steps"] / out["wall_s"])
    return out


def run_launcher(tmp: Path, duration: float, mode: str, rep: int, clock: str = "lockstep") -> dict:
    out = tmp / f"launch-{mode}-{clock}-{rep}"
    t0 = time.monotonic()
    subprocess.run([PY, "-m", "deploy.launch", "--duration", str(duration), "--out", str(out), "--quiet",
                    "--no-report", "--zenoh-mode", mode, "--clock", clock, "--log-level", "WARNING"],
                   cwd=ROOT, check=True)
    res = json.loads((out / "world_summary.json").read_text())
    res["launch_wall_s"] = time.monotonic() - t0
    return res


def machine_speed_us() -> float:
    """A fixed pure-Python workload (median of 30 runs, us): how fast this shared machine is right
    now. Other tenants' load moves it by tens of per cent; compare figures only next to it."""
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        acc = 0.0
        for i in range(20000):
            acc += (i % 7) * 0.5
        times.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--duration", type=float, default=8.0, help="simulated seconds per run")
    args = ap.parse_args()
    res: dict[str, list[dict]] = {"direct_peers": [], "launch_client": [], "launch_peer": [], "realtime": [],
                                  "launch_realtime": []}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        speed_probe: list[float] = []
        for rep in range(args.reps):
            speed_probe.append(machine_speed_us())
            res["direct_peers"].append(run_direct(tmp, args.duration, "lockstep"))
            res["launch_client"].append(run_launcher(tmp, args.duration, "client", rep))
            res["launch_peer"].append(run_launcher(tmp, args.duration, "peer", rep))
            res["realtime"].append(run_direct(tmp, args.duration, "realtime"))
            res["launch_realtime"].append(run_launcher(tmp, args.duration, "peer", rep, "realtime"))
            print(f"rep {rep + 1}/{args.reps} done", file=sys.stderr)
    med = statistics.median
    print(f"load average at the end: {psutil.getloadavg()}; machine speed probe (fixed Python loop, lower = "
          f"faster) {', '.join(f'{x:.0f}' for x in speed_probe)} us")
    print("lockstep, paper scenario, 4 robots (sim s / wall s, median of %d):" % args.reps)
    for k in ("direct_peers", "launch_client", "launch_peer"):
        sp = [r["speed_x_realtime"] for r in res[k]]
        lat = [r["latency_tick_to_cmd_us"]["p50"] for r in res[k]]
        whole = [r["launch_wall_s"] for r in res[k] if "launch_wall_s" in r]
        print(f"  {k:14s} {med(sp):5.2f}x  (runs {', '.join(f'{s:.2f}' for s in sp)}); "
              f"tick->cmd p50 {med(lat):.0f} us; missed {sum(r['missed_deadlines'] for r in res[k])}"
              + (f"; whole command {med(whole):.1f} s wall for {args.duration:g} s simulated" if whole else ""))
    rt = res["realtime"]
    print("realtime, Tc = 10 ms, 4 robots (tick->cmd: send time of command k minus that of tick k):")
    for k in ("realtime", "launch_realtime"):
        runs = res[k]
        p99s = [r["latency_tick_to_cmd_us"]["p99"] for r in runs]
        print(f"  {'direct peers' if k == 'realtime' else 'launcher':12s} tick->cmd latency p50 "
              f"{med(r['latency_tick_to_cmd_us']['p50'] for r in runs):.0f} us, p99 {med(p99s):.0f} us "
              f"(runs {', '.join(f'{x:.0f}' for x in p99s)}); late ticks "
              f"{100 * med(r['late_tick_fraction'] for r in runs):.2f} %; stale commands "
              f"{med(r['stale_commands'] for r in runs):.0f} of {runs[0]['steps'] * 4}")
    print("CPU per simulation step (us, median of the runs; main = Python main thread, python = other Python"
          " threads incl. zenoh-python's callback threads, rx/tx/net/acc = Zenoh's runtime threads):")
    for k in ("direct_peers", "realtime"):
        runs = [r["cpu_us_per_step"] for r in res[k] if r.get("cpu_us_per_step")]
        if not runs:
            continue
        print(f"  {k}:")
        total = []
        for proc in runs[0]:
            threads: dict[str, list[float]] = {}
            for r in runs:
                for th, us in r.get(proc, {}).items():
                    threads.setdefault(th, []).append(us)
            groups = {"main": 0.0, "python": 0.0, "zenoh": 0.0}
            for th, v in threads.items():
                groups["main" if th == "main" else "python" if th == "python" else "zenoh"] += med(v)
            total.append(sum(groups.values()))
            detail = ", ".join(f"{th} {med(v):.0f}" for th, v in sorted(threads.items(), key=lambda x: -med(x[1]))
                               if med(v) >= 1)
            print(f"    {proc:10s} {sum(groups.values()):5.0f}  (main {groups['main']:.0f}, python {groups['python']:.0f},"
                  f" zenoh {groups['zenoh']:.0f}: {detail})")
        print(f"    {'all':10s} {sum(total):5.0f} us of CPU per step")
    rss = {}
    for r in res["direct_peers"] + rt:
        for k, v in r["max_rss_mb"].items():
            rss.setdefault(k, []).append(v)
    print("max resident memory (MB): " + ", ".join(f"{k} {max(v):.0f}" for k, v in sorted(rss.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
