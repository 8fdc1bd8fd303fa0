"""A host cut off from the others, on three network-namespace hosts: what the others see.

    sudo .venv/bin/python benchmarks/bench_partition.py [--clock realtime|lockstep|both] [--rounds 1]

A: world + recorder, B: robots 1-2, C: robots 3-4, a router per host, every process a client
(``deploy.launch --inventory --host`` on each). Per clock, three runs: no partition; C's link
down (``ip link set ... down`` on the bridge side) at 4 s of simulation for 3 wall seconds; C cut
at 4 s for good. Prints, per run: each robot's late and missing commands from the cut to 1 s
after the heal (the same window in the run without a cut), when C's followers held, the verdict's
recovery (every follower within 5 cm of rho_des within 5 s of the heal), and, for the permanent
cut, whether hosts A and B finished and A's log is whole for A's and B's processes. Also: B's
longest stretch without a command in simulation time from the cut to the end (``gap_B_s``) and in
wall time (``wall_gap_B_s``: in lockstep simulation time waits with the world), C's robots' first
command after the heal (``C_again_s``) and the frames missing from A's log by sequence number
(``frames_lost``, every key).
"""

from __future__ import annotations

import argparse
import signal
import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "hosts"))
sys.path.insert(0, str(ROOT))

from _netns import NetHosts  # noqa: E402
import _partition as P  # noqa: E402


def report(name: str, tmp: Path, res: dict, window: tuple[float, float]) -> dict:
    mcap = tmp / "A" / "bus.mcap"
    out: dict = {"run": name, "rc": res["rc"], "wall_s": round(res["wall_s"], 1)}
    if res["cut"]:
        out["cut"] = res["cut"]
        out["holds_s"] = P.holds_after(tmp, "C", res["cut"]["cut_unix_s"])
    if mcap.exists():
        out["window_s"] = window
        out["lateness"] = P.lateness(mcap, *window)
        cut = (res["cut"]["cut_sim_s"], res["cut"].get("heal_s", res["cut"]["cut_sim_s"])) if res["cut"] else None
        v = P.verdict(mcap, cut)
        out["verdict"] = {c.name: (c.passed, c.value, c.detail) for c in v.checks}
        start = window[0]
        end = res.get("duration_s", window[1])
        out["gap_B_s"] = {rid: round(P.longest_gap_s(mcap, rid, start, end), 2) for rid in (1, 2)}
        t_cut = res["cut"]["cut_unix_s"] if res["cut"] else None
        if t_cut is not None:
            out["wall_gap_B_s"] = {rid: P.wall_gap_s(mcap, rid, t_cut) for rid in (1, 2)}
        if res["cut"] and res["cut"].get("heal_s") is not None and res["cut"].get("for_s"):
            out["C_again_s"] = P.commands_again_after(mcap, (3, 4), res["cut"]["heal_s"])
        out["frames_lost"] = P.frames_lost(mcap)
        mj = tmp / "A" / "metrics.json"
        if mj.exists():  # host A's own verdict (its launcher's report), the one its exit code says
            own = json.loads(mj.read_text()).get("verdict", {})
            out["own_verdict_failed"] = own.get("failed")
        s = json.loads((tmp / "A" / "world_summary.json").read_text()) if (tmp / "A" / "world_summary.json").exists() else {}
        out["world"] = {k: s.get(k) for k in ("missed_deadlines", "stale_commands", "late_ticks", "speed_x_realtime")}
    print(json.dumps(out, default=str), flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clock", choices=("realtime", "lockstep", "both"), default="realtime")
    ap.add_argument("--duration", type=float, default=14.0)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--runs", default="none,3s,forever")
    ap.add_argument("--keep", metavar="DIR", help="keep each run's files under DIR")
    ap.add_argument("--tcp-retries2", type=int, metavar="N",
                    help="net.ipv4.tcp_retries2 in every host (Linux: 15; a socket whose data goes unacknowledged "
                         "that many retransmissions fails, which Zenoh sees as a dead link)")
    a = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the namespaces are deleted on the way out
    why = NetHosts.unavailable()
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 2
    clocks = ["realtime", "lockstep"] if a.clock == "both" else [a.clock]
    cuts = {"none": None, "3s": 3.0, "forever": 0.0}
    sysctls = {"net.ipv4.tcp_retries2": str(a.tcp_retries2)} if a.tcp_retries2 is not None else None
    with NetHosts(["A", "B", "C"], sysctls=sysctls) as net:
        for _ in range(a.rounds):
            for clock in clocks:
                for name in a.runs.split(","):
                    tmp = Path(tempfile.mkdtemp(prefix=f"{clock}-{name}-", dir=a.keep))
                    try:
                        cut_for = cuts[name]
                        res = P.run(net, tmp, clock, a.duration, None if cut_for is None else 4.0, cut_for)
                        res["duration_s"] = a.duration
                        heal = 4.0 + (cut_for or 0.0) if cut_for else a.duration
                        if res["cut"] and "heal_sim_s" in res["cut"]:
                            # realtime: simulation time is wall time (the cutter's own ticks may
                            # stall with the link); lockstep: the last tick it had seen
                            heal = (res["cut"]["cut_sim_s"] + res["cut"]["heal_wall_after_s"] if clock == "realtime"
                                    else res["cut"]["heal_sim_s"])
                            res["cut"]["heal_s"] = heal
                        start = res["cut"]["cut_sim_s"] if res["cut"] else 4.0
                        report(f"{clock} {name}", tmp, res, (start, heal + 1.0))
                    finally:
                        if not a.keep:
                            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
