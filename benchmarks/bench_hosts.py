"""Each topology of docs/hosts.md on three network-namespace hosts, one inventory, interleaved.

    sudo .venv/bin/python benchmarks/bench_hosts.py [--rounds 3] [--duration 3] [--clock both]

Hosts (tests/hosts/_netns.py: namespaces, veth pairs, a bridge): A runs the world and the
recorder, B the leader and follower 2, C followers 3 and 4; ``deploy.launch --inventory FILE --host
NAME`` on each (started C, B, A). Topologies: a router on every host or only on A, every process a
client or a peer; and a router on every host with TLS + usrpwd + ACL (deploy.secure init). Each
round runs every topology once, in turn, so a change of machine load weighs on all of them. From
the world's ``--summary``: lockstep speed (x real time), tick-to-command latency p50/p99 (the
world's tick to a robot's command back, across the namespaces), late ticks (realtime). Prints one
line per run and a table of medians. Needs root.
"""

from __future__ import annotations

import argparse
import signal
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "hosts"))
sys.path.insert(0, str(ROOT))

from _hostrun import inventory_text, logs, run_hosts, write_inventory  # noqa: E402
from _netns import NetHosts  # noqa: E402

RUNS = {"A": ["world", "recorder"], "B": ["robots:1-2"], "C": ["robots:3-4"]}
TOPOLOGIES = {
    "router-per-host/clients": ("client", True, False),
    "router-per-host/peers": ("peer", True, False),
    "central-router/clients": ("client", False, False),
    "central-router/peers": ("peer", False, False),
    "router-per-host/clients+tls": ("client", True, True),
}


def one(net: NetHosts, tmp: Path, topo: str, clock: str, duration: float) -> dict | None:
    mode, per_host, tls = TOPOLOGIES[topo]
    runs = {**RUNS, "A": RUNS["A"] + (["launcher"] if tls else [])}
    extra = f'clock = "{clock}"\nduration_s = {duration}' + ('\n[security]\ndir = "sec"' if tls else "")
    text = inventory_text(net, runs, mode=mode, routers={"B": per_host, "C": per_host}, extra=extra)
    inv = write_inventory(tmp, text)
    if tls:
        subprocess.run([sys.executable, "-m", "deploy.secure", "init", "--inventory", str(inv), "--out",
                        str(tmp / "sec")], check=True, capture_output=True, cwd=ROOT)
    rc = run_hosts(net, inv, tmp, order=["C", "B", "A"], gap_s=0.3)
    if any(v != 0 for v in rc.values()):
        print(f"  {topo} {clock}: FAILED {rc}\n" + logs(tmp, "A")[-3000:], file=sys.stderr)
        return None
    s = json.loads((tmp / "A" / "world_summary.json").read_text())
    return {"speed": s["speed_x_realtime"], "p50": s["latency_tick_to_cmd_us"]["p50"],
            "p99": s["latency_tick_to_cmd_us"]["p99"], "late": s["late_tick_fraction"],
            "missed": s["missed_deadlines"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--clock", choices=("lockstep", "realtime", "both"), default="both")
    ap.add_argument("--topologies", default=",".join(TOPOLOGIES))
    a = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the namespaces are deleted on the way out
    why = NetHosts.unavailable()
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 2
    clocks = ["lockstep", "realtime"] if a.clock == "both" else [a.clock]
    topos = a.topologies.split(",")
    res: dict[tuple[str, str], list[dict]] = {}
    with NetHosts(["A", "B", "C"]) as net:
        for rnd in range(a.rounds):
            for clock in clocks:
                for topo in topos:
                    tmp = Path(tempfile.mkdtemp(prefix="bench_hosts_"))
                    try:
                        r = one(net, tmp, topo, clock, a.duration)
                    finally:
                        shutil.rmtree(tmp, ignore_errors=True)
                    if r is None:
                        continue
                    res.setdefault((topo, clock), []).append(r)
                    print(f"round {rnd + 1} {clock:8s} {topo:28s} speed {r['speed']:5.2f}x  tick->cmd p50 "
                          f"{r['p50']:6.0f} us p99 {r['p99']:6.0f} us  late {100 * r['late']:.2f} %  "
                          f"missed {r['missed']}", flush=True)
    med = statistics.median
    print("\n| topology | lockstep speed (x real time) | lockstep tick->cmd p50 / p99 (us) | realtime tick->cmd "
          "p50 / p99 (us) | realtime late ticks |")
    print("|---|---|---|---|---|")
    for topo in topos:
        ls, rt = res.get((topo, "lockstep"), []), res.get((topo, "realtime"), [])
        cell = lambda rs, f: f"{med(r[f] for r in rs):.0f}" if rs else "-"  # noqa: E731
        speed = (f"{med(r['speed'] for r in ls):.2f}x (" + ", ".join(f"{r['speed']:.2f}" for r in ls) + ")") if ls else "-"
        late = f"{100 * med(r['late'] for r in rt):.2f} %" if rt else "-"
        print(f"| {topo} | {speed} | {cell(ls, 'p50')} / {cell(ls, 'p99')} | {cell(rt, 'p50')} / {cell(rt, 'p99')} | "
              f"{late} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
