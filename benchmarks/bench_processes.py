"""Benchmark: the deployed system, one OS process per robot, on this machine.

    .venv/bin/python benchmarks/bench_processes.py [--reps 3] [--duration 8]

Prints, as medians over --reps runs (each configuration run in turn, interleaved, in one session):
- lockstep speed of the paper scenario (simulated seconds per wall second), for
    a) world + 4 robots as Zenoh peers (direct links), no recorder;
    b) the full launcher: router, recorder, world, 4 robots as clients of the router (a star);
    c) the full launcher with peers;
- realtime (Tc = 10 ms, 4 robots): tick-to-command latency p50/p99 and the fraction of late ticks;
- resident memory per process (max RSS sampled every 0.5 s).
Figures come from the world's own --summary JSON; the launcher's wall time includes start-up.
"""

from __future__ import annotations

import argparse
import json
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


def run_direct(tmp: Path, duration: float, clock: str) -> dict:
    """World listening, robots connecting to it as peers; no router, no recorder."""
    from protocol.bus import free_tcp_endpoint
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
    while procs["world"].poll() is None:
        _sample_rss(procs, rss)
        time.sleep(0.5)
    for p in procs.values():
        p.wait(30)
    out = json.loads(summary.read_text())
    out["max_rss_mb"] = {k: v / 2**20 for k, v in rss.items()}
    return out


def run_launcher(tmp: Path, duration: float, mode: str, rep: int) -> dict:
    out = tmp / f"launch-{mode}-{rep}"
    subprocess.run([PY, "-m", "deploy.launch", "--duration", str(duration), "--out", str(out), "--quiet",
                    "--no-report", "--zenoh-mode", mode, "--log-level", "WARNING"], cwd=ROOT, check=True)
    return json.loads((out / "world_summary.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--duration", type=float, default=8.0, help="simulated seconds per run")
    args = ap.parse_args()
    res: dict[str, list[dict]] = {"direct_peers": [], "launch_client": [], "launch_peer": [], "realtime": []}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for rep in range(args.reps):
            res["direct_peers"].append(run_direct(tmp, args.duration, "lockstep"))
            res["launch_client"].append(run_launcher(tmp, args.duration, "client", rep))
            res["launch_peer"].append(run_launcher(tmp, args.duration, "peer", rep))
            res["realtime"].append(run_direct(tmp, args.duration, "realtime"))
            print(f"rep {rep + 1}/{args.reps} done", file=sys.stderr)
    med = statistics.median
    print(f"load average at the end: {psutil.getloadavg()}")
    print("lockstep, paper scenario, 4 robots (sim s / wall s, median of %d):" % args.reps)
    for k in ("direct_peers", "launch_client", "launch_peer"):
        sp = [r["speed_x_realtime"] for r in res[k]]
        lat = [r["latency_tick_to_cmd_us"]["p50"] for r in res[k]]
        print(f"  {k:14s} {med(sp):5.2f}x  (runs {', '.join(f'{s:.2f}' for s in sp)}); "
              f"tick->cmd p50 {med(lat):.0f} us; missed {sum(r['missed_deadlines'] for r in res[k])}")
    rt = res["realtime"]
    print("realtime, Tc = 10 ms, 4 robots:")
    print(f"  tick->cmd latency p50 {med(r['latency_tick_to_cmd_us']['p50'] for r in rt):.0f} us, "
          f"p99 {med(r['latency_tick_to_cmd_us']['p99'] for r in rt):.0f} us; late ticks "
          f"{100 * med(r['late_tick_fraction'] for r in rt):.2f} %; stale commands "
          f"{med(r['stale_commands'] for r in rt):.0f} of {rt[0]['steps'] * 4}")
    rss = {}
    for r in res["direct_peers"] + rt:
        for k, v in r["max_rss_mb"].items():
            rss.setdefault(k, []).append(v)
    print("max resident memory (MB): " + ", ".join(f"{k} {max(v):.0f}" for k, v in sorted(rss.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
