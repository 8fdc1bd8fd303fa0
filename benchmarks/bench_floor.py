"""Benchmark: how fast can a lockstep step be on this machine, with nothing of ours in the way?

    .venv/bin/python benchmarks/bench_floor.py [--steps 2000] [--reps 3]

The deployed system (benchmarks/bench_processes.py) runs the world and four robots as five Python
processes on Zenoh. This script measures the floor under it, on the same machine and in one run:

1. ``os``: a Unix socketpair ping-pong between two processes (p50 round trip, CPU per round trip):
   what one wake-up of another process costs here.
2. ``zenoh``: one step of the paper scenario's exact message pattern, as five bare zenoh-python
   processes (peers on 127.0.0.1) with no codec, no signing, no shell: the world puts 2 bearings
   to the leader and one observation to each of 3 followers, each robot wakes on its sensing,
   spins for its core's hot time (``--leader-us``, ``--follower-us``), puts its command (the world
   and its follower take it), and the world, after all 4 commands, spins ``--world-us``.
   Receiving on the main thread (``zenoh.handlers.RingChannel`` + ``recv()``, as protocol.bus's
   Inbox does). The stand-in compute is the cores' *hot* time; in the deployed system the cores
   run 2x slower than that (caches shared by five processes on two cores).

Prints, as medians over --reps: real-time factor at Tc = 10 ms (steps per second x 0.01) and
CPU per step of every process. Whatever the deployed system does, it cannot beat (2).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time

LEADER = 1
FOLLOWERS = {2: 1, 3: 2, 4: 3}  # follower -> its leader (the paper's chain)
N_BEARINGS = 2


def _busy(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def _session(listen: str | None, connect: str | None):
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([listen] if listen else ["tcp/127.0.0.1:0"]))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps([connect]))
    return zenoh.open(cfg)


def _role_world(ep: str, steps: int, world_us: float, out: str) -> None:
    import zenoh

    s = _session(ep, None)
    blk = zenoh.CongestionControl.BLOCK
    cmds = s.declare_subscriber("floor/*/cmd", zenoh.handlers.RingChannel(4096))
    bearing = s.declare_publisher(f"floor/{LEADER}/bearing", express=False, congestion_control=blk)
    relobs = {f: s.declare_publisher(f"floor/{f}/relobs", express=False, congestion_control=blk) for f in FOLLOWERS}
    ready = s.declare_subscriber("floor/*/ready", zenoh.handlers.RingChannel(64))
    seen: set[str] = set()
    while len(seen) < 1 + len(FOLLOWERS):
        seen.add(str(ready.recv().key_expr))
    time.sleep(1.0)  # routes settle
    frame = b"x" * 40
    c0 = time.process_time()
    t0 = time.perf_counter()
    for _ in range(steps):
        for _ in range(N_BEARINGS):
            bearing.put(frame)
        for p in relobs.values():
            p.put(frame)
        for _ in range(1 + len(FOLLOWERS)):
            cmds.recv()
        _busy(world_us)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    for _ in range(N_BEARINGS):
        bearing.put(b"")
    for p in relobs.values():
        p.put(b"")
    with open(out, "w") as f:
        json.dump({"wall_s": wall, "steps": steps, "cpu_us": cpu / steps * 1e6}, f)
    time.sleep(0.3)
    s.close()


def _role_robot(ep: str, rid: int, core_us: float, out: str) -> None:
    import zenoh

    s = _session(None, ep)
    blk = zenoh.CongestionControl.BLOCK
    sense = s.declare_subscriber(f"floor/{rid}/{'bearing' if rid == LEADER else 'relobs'}",
                                 zenoh.handlers.RingChannel(4096))
    lead = (s.declare_subscriber(f"floor/{FOLLOWERS[rid]}/cmd", zenoh.handlers.RingChannel(4096))
            if rid in FOLLOWERS else None)
    cmd = s.declare_publisher(f"floor/{rid}/cmd", express=True, congestion_control=blk)
    time.sleep(0.5)
    s.put(f"floor/{rid}/ready", b"1")
    need = N_BEARINGS if rid == LEADER else 1
    n = 0
    c0 = None
    frame = b"y" * 40
    while True:
        got = 0
        end = False
        while got < need:
            smp = sense.recv()
            if len(smp.payload) == 0:
                end = True
                break
            got += 1
        if end:
            break
        if c0 is None:
            c0 = time.process_time()
        if lead is not None:
            while lead.try_recv() is not None:
                pass
        _busy(core_us)
        cmd.put(frame)
        n += 1
    with open(out, "w") as f:
        json.dump({"steps": n, "cpu_us": (time.process_time() - (c0 or 0)) / max(n, 1) * 1e6}, f)
    s.close()


def run_zenoh(tmp: str, steps: int, world_us: float, leader_us: float, follower_us: float) -> dict:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{sk.getsockname()[1]}"
    me = [sys.executable, __file__, "--role"]
    procs = {"world": subprocess.Popen(me + ["world", ep, str(steps), str(world_us), f"{tmp}/world.json"])}
    time.sleep(0.3)
    procs["leader1"] = subprocess.Popen(me + [str(LEADER), ep, "0", str(leader_us), f"{tmp}/r{LEADER}.json"])
    for f in FOLLOWERS:
        procs[f"follower{f}"] = subprocess.Popen(me + [str(f), ep, "0", str(follower_us), f"{tmp}/r{f}.json"])
    for p in procs.values():
        p.wait(300)
    w = json.load(open(f"{tmp}/world.json"))
    out = {"x_realtime": 0.01 * w["steps"] / w["wall_s"], "cpu_us": {"world": w["cpu_us"]}}
    for rid in [LEADER, *FOLLOWERS]:
        out["cpu_us"][f"robot{rid}"] = json.load(open(f"{tmp}/r{rid}.json"))["cpu_us"]
    return out


def run_os(n: int = 5000) -> dict:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    pid = os.fork()
    if pid == 0:
        for _ in range(n + 100):
            b.send(b.recv(200))
        os._exit(0)
    for _ in range(100):
        a.send(b"x" * 60)
        a.recv(200)
    lat = []
    c0 = time.process_time()
    for _ in range(n):
        t = time.perf_counter_ns()
        a.send(b"x" * 60)
        a.recv(200)
        lat.append(time.perf_counter_ns() - t)
    cpu = time.process_time() - c0
    os.waitpid(pid, 0)
    return {"rt_p50_us": statistics.median(lat) / 1e3, "cpu_us_per_rt": cpu / n * 1e6}


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--role":
        role, ep, steps, us, out = sys.argv[2:7]
        if role == "world":
            _role_world(ep, int(steps), float(us), out)
        else:
            _role_robot(ep, int(role), float(us), out)
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--world-us", type=float, default=50.0, help="stand-in for the world core (hot: ~50 us)")
    ap.add_argument("--leader-us", type=float, default=130.0, help="stand-in for LeaderCore.step (hot: ~130 us)")
    ap.add_argument("--follower-us", type=float, default=110.0, help="stand-in for FollowerCore.step (hot: ~110 us)")
    args = ap.parse_args()
    import tempfile

    oss, zs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.reps):
            oss.append(run_os())
            zs.append(run_zenoh(tmp, args.steps, args.world_us, args.leader_us, args.follower_us))
            print(f"  os rt p50 {oss[-1]['rt_p50_us']:.0f} us; zenoh floor {zs[-1]['x_realtime']:.2f}x real time, "
                  f"cpu/step {json.dumps({k: round(v) for k, v in zs[-1]['cpu_us'].items()})}", flush=True)
    med = statistics.median
    print(json.dumps({
        "os_socketpair_rt_p50_us": med(o["rt_p50_us"] for o in oss),
        "os_cpu_us_per_rt": med(o["cpu_us_per_rt"] for o in oss),
        "zenoh_floor_x_realtime": med(z["x_realtime"] for z in zs),
        "zenoh_floor_cpu_us_per_step": {k: med(z["cpu_us"][k] for z in zs) for k in zs[0]["cpu_us"]},
        "stand_in_us": {"world": args.world_us, "leader": args.leader_us, "follower": args.follower_us},
        "load_avg": os.getloadavg()[0],
    }, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
