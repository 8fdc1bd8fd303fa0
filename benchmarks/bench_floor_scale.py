"""Benchmark: the realtime floor of N robot processes at 100 Hz on this machine, nothing of ours.

    .venv/bin/python benchmarks/bench_floor_scale.py [--n 16,32] [--seconds 5] [--transport zenoh,udp]

bench_scale.py runs the deployed swarm (world, recorder, N robots, codec, signing, filters). This
script runs only its message pattern, as bare processes, to say what any implementation with one
OS process per robot can reach here:

- a world ticks at 100 Hz (``--dt``): at each tick it sends every robot one sensing message, then
  takes commands until the next tick; a tick it starts more than 0.2 dt late is a late tick, and a
  robot whose command for step k has not come by the next tick is a stale command (the deployed
  world's definitions, world/node.py);
- robot i (1..N) waits for its sensing, takes its leader's (i - 1's) command if there, spins for
  ``--leader-us`` / ``--follower-us`` (the cores' hot time: LeaderCore.step with the velocity
  profile sends its command before its filter; FollowerCore.step 54 us) and sends its command
  (the world and its follower take it);
- with ``--recorder``: one more process takes every message (as the deployed recorder does).

The world runs at nice -10 when root (``--world-nice``, the launcher's default in realtime).
Transports: ``zenoh`` (zenoh-python peers, the project's runtime layout ZENOH_RUNTIME_DEFAULT,
express, DROP, 40-byte payloads, receive on the main thread with RingChannel.recv() as
protocol.bus does, the world's deadline by an alarm thread that puts a wake-up, as
protocol.transport.zenoh_transport does) and ``udp`` (plain UDP datagrams on 127.0.0.1, blocking recv: one wake-up per
message and nothing else, the operating system's floor).

Prints per transport and N: late-tick fraction, stale commands, tick-to-command latency p50/p99
(the command's send time, carried in its payload, minus the tick's scheduled time), CPU per robot
per step (median robot) and the world's CPU per step.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_CMD = struct.Struct("<iiq")  # robot id, step, send time (ns, CLOCK_MONOTONIC)
_SENSE = struct.Struct("<iq")  # step (-1: stop), padding to a realistic size below
PAD = b"\0" * 28
WAKE = b"W"


def _busy(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


# ---- transports: the same four calls over Zenoh or UDP -------------------------------------------
class ZenohNet:
    def __init__(self, me: str, ep: str, listen: bool):
        import zenoh

        from protocol.transport.zenoh_transport import ZENOH_RUNTIME_DEFAULT

        os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_DEFAULT)
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([ep] if listen else ["tcp/127.0.0.1:0"]))
        if not listen:
            cfg.insert_json5("connect/endpoints", json.dumps([ep]))
        self.z = zenoh
        self.s = zenoh.open(cfg)
        self.pubs = {}
        self.subs = []

    def sub(self, key: str):
        h = self.s.declare_subscriber(key, self.z.handlers.RingChannel(65536))
        self.subs.append(h)
        return h

    def pub(self, key: str):
        return self.s.declare_publisher(key, express=True, congestion_control=self.z.CongestionControl.DROP)

    @staticmethod
    def recv(h):
        return bytes(h.recv().payload)

    @staticmethod
    def try_recv(h):
        s = h.try_recv()
        return None if s is None else bytes(s.payload)

    def close(self):
        self.s.close()


def run_robot(transport: str, ep: str, rid: int, n: int, core_us: float, out: str, recorder: bool) -> None:
    if transport == "zenoh":
        net = ZenohNet(f"r{rid}", ep, False)
        sense = net.sub(f"fl/{rid}/sense")
        lead = net.sub(f"fl/{rid - 1}/cmd") if rid > 1 else None
        cmd = net.pub(f"fl/{rid}/cmd")
        send = cmd.put
        recv, try_recv = net.recv, net.try_recv
        time.sleep(1.0)
        net.s.put(f"fl/{rid}/ready", b"1")
    else:
        base = int(ep)
        sense = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sense.bind(("127.0.0.1", base + rid))
        lead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        lead.bind(("127.0.0.1", base + 1000 + rid))
        lead.setblocking(False)
        out_s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dests = [("127.0.0.1", base)] + ([("127.0.0.1", base + 1000 + rid + 1)] if rid < n else [])
        if recorder:
            dests.append(("127.0.0.1", base + 999))

        def send(b):
            for d in dests:
                out_s.sendto(b, d)

        recv = lambda h: h.recv(256)  # noqa: E731

        def try_recv(h):
            try:
                return h.recv(256)
            except BlockingIOError:
                return None
        out_s.sendto(struct.pack("<i", rid), ("127.0.0.1", base + 998))  # ready
    steps, c0 = 0, None
    while True:
        m = recv(sense)
        k = _SENSE.unpack_from(m)[0]
        if k < 0:
            break
        if c0 is None:
            c0 = time.process_time()
        if lead is not None:
            while try_recv(lead) is not None:
                pass
        _busy(core_us)
        send(_CMD.pack(rid, k, time.monotonic_ns()) + PAD)
        steps += 1
    Path(out).write_text(json.dumps({"steps": steps, "cpu_us": (time.process_time() - (c0 or 0)) / max(steps, 1) * 1e6}))


def run_sink(transport: str, ep: str, out: str) -> None:
    """The recorder's stand-in: take every message, count them."""
    got = 0
    if transport == "zenoh":
        net = ZenohNet("rec", ep, False)
        h = net.sub("fl/**")
        time.sleep(1.0)
        net.s.put("fl/0/ready", b"1")
        while True:
            b = net.recv(h)
            got += 1
            if len(b) == 1 and b == b"E":
                break
    else:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", int(ep) + 999))
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM).sendto(struct.pack("<i", 0), ("127.0.0.1", int(ep) + 998))
        while True:
            b = s.recv(256)
            got += 1
            if b == b"E":
                break
    Path(out).write_text(json.dumps({"messages": got}))


def run_world(transport: str, ep: str, n: int, steps: int, dt: float, world_us: float, recorder: bool, out: str) -> None:
    need = n + (1 if recorder else 0)
    if transport == "zenoh":
        net = ZenohNet("world", ep, True)
        cmds = net.sub("fl/*/cmd")
        ready = net.sub("fl/*/ready")
        sens = [net.pub(f"fl/{r}/sense") for r in range(1, n + 1)]
        puts = [p.put for p in sens]
        seen = set()
        while len(seen) < need:
            seen.add(str(ready.recv().key_expr))
        try_recv = net.try_recv
        # a blocking receive with a deadline, as protocol.transport.zenoh_transport does it (Zenoh's
        # recv has no timeout): an alarm thread puts a wake-up on the commands' key at the deadline
        wake_pub = net.pub("fl/0/cmd")
        cond = threading.Condition()
        alarm = {"deadline": None}

        def alarm_loop():
            with cond:
                while True:
                    d = alarm["deadline"]
                    if d is None:
                        cond.wait()
                        continue
                    t = d - time.monotonic()
                    if t > 0:
                        cond.wait(t)
                        continue
                    alarm["deadline"] = None
                    wake_pub.put(WAKE)
        threading.Thread(target=alarm_loop, daemon=True).start()

        def recv_until(deadline):
            b = try_recv(cmds)
            if b is not None and b != WAKE:
                return b
            if time.monotonic() >= deadline:
                return None
            with cond:
                alarm["deadline"] = deadline
                cond.notify()
            while True:
                b = net.recv(cmds)
                if b == WAKE:
                    if time.monotonic() >= deadline:
                        return None
                    continue  # an earlier deadline's
                return b
        stop_sink = (lambda: net.s.put("fl/0/end", b"E")) if recorder else (lambda: None)
    else:
        base = int(ep)
        rs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rs.bind(("127.0.0.1", base + 998))
        cs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cs.bind(("127.0.0.1", base))
        seen = set()
        while len(seen) < need:
            seen.add(rs.recv(16))
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dests = [("127.0.0.1", base + r) for r in range(1, n + 1)]
        rec = ("127.0.0.1", base + 999)
        puts = []
        for d in dests:
            def put(b, d=d):
                tx.sendto(b, d)
                if recorder:
                    tx.sendto(b, rec)
            puts.append(put)

        def recv_until(deadline):
            t = deadline - time.monotonic()
            if t <= 0:
                cs.setblocking(False)
                try:
                    return cs.recv(256)
                except BlockingIOError:
                    return None
            cs.settimeout(t)
            try:
                return cs.recv(256)
            except (socket.timeout, BlockingIOError):
                return None
        stop_sink = (lambda: tx.sendto(b"E", rec)) if recorder else (lambda: None)
    time.sleep(1.0)
    newest = [-1] * (n + 1)
    late = stale = 0
    lat = []
    t0 = time.monotonic() + 0.1
    def take_until(deadline: float) -> None:
        """Take commands until ``deadline``: each robot's newest step, and each one's latency."""
        while True:
            b = recv_until(deadline)
            if b is None:
                return
            rid, ks, ts = _CMD.unpack_from(b)
            newest[rid] = max(newest[rid], ks)
            lat.append(ts - int((t0 + ks * dt) * 1e9))

    c0 = time.process_time()
    for k in range(steps):
        t_tick = t0 + k * dt
        now = time.monotonic()
        if now < t_tick:
            take_until(t_tick)  # sleep to the tick (the deployed world waits in its command receive)
        elif now - t_tick > 0.2 * dt:
            late += 1
        msg = _SENSE.pack(k, 0) + PAD
        for p in puts:
            p(msg)
        _busy(world_us)
        take_until(t_tick + dt)
        stale += sum(1 for r in range(1, n + 1) if newest[r] < k)
    cpu = (time.process_time() - c0) / steps * 1e6
    for _ in range(3):  # DROP may drop one
        for p in puts:
            p(_SENSE.pack(-1, 0) + PAD)
        time.sleep(0.05)
    stop_sink()
    lat.sort()
    q = lambda f: lat[min(len(lat) - 1, int(f * len(lat)))] / 1e6 if lat else float("nan")  # noqa: E731
    Path(out).write_text(json.dumps({"late": late / steps, "stale": stale, "cmds": n * steps, "p50_ms": q(0.5),
                                     "p99_ms": q(0.99), "cpu_world_us": cpu}))
    time.sleep(0.5)


def one(transport: str, n: int, seconds: float, dt: float, recorder: bool, a) -> dict:
    with tempfile.TemporaryDirectory(prefix="floor_scale_") as d:
        if transport == "zenoh":
            with socket.socket() as sk:
                sk.bind(("127.0.0.1", 0))
                ep = f"tcp/127.0.0.1:{sk.getsockname()[1]}"
        else:
            ep = str(20000 + (os.getpid() % 20) * 2000)
        me = [sys.executable, __file__, "--role"]
        steps = int(round(seconds / dt))
        nice = a.world_nice if os.geteuid() == 0 else 0
        procs = [subprocess.Popen(me + ["world", transport, ep, str(n), str(steps), str(dt), str(a.world_us),
                                        str(int(recorder)), f"{d}/world.json"],
                                  preexec_fn=(lambda: os.nice(nice)) if nice else None)]
        time.sleep(0.5)
        if recorder:
            procs.append(subprocess.Popen(me + ["sink", transport, ep, f"{d}/sink.json"]))
        for r in range(1, n + 1):
            us = a.leader_us if r == 1 else a.follower_us
            procs.append(subprocess.Popen(me + ["robot", transport, ep, str(r), str(n), str(us), f"{d}/r{r}.json",
                                                str(int(recorder))]))
        try:
            for p in procs:
                p.wait(120 + seconds * 5)
        except subprocess.TimeoutExpired:
            return {"late": float("nan"), "stale": -1, "cmds": 0, "p50_ms": float("nan"), "p99_ms": float("nan"),
                    "cpu_world_us": float("nan"), "cpu_robot_us": float("nan")}
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
        w = json.loads(Path(f"{d}/world.json").read_text())
        robots = [json.loads(Path(f"{d}/r{r}.json").read_text())["cpu_us"] for r in range(1, n + 1)]
        w["cpu_robot_us"] = statistics.median(robots)
        return w


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--role":
        role, transport, ep = sys.argv[2:5]
        rest = sys.argv[5:]
        if role == "world":
            run_world(transport, ep, int(rest[0]), int(rest[1]), float(rest[2]), float(rest[3]), rest[4] == "1", rest[5])
        elif role == "sink":
            run_sink(transport, ep, rest[0])
        else:
            run_robot(transport, ep, int(rest[0]), int(rest[1]), float(rest[2]), rest[3], rest[4] == "1")
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", default="16,32", help="robot counts, comma-separated (default 16,32)")
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds per run (default 5)")
    ap.add_argument("--dt", type=float, default=0.01, help="tick period, s (default 0.01: 100 Hz)")
    ap.add_argument("--transport", default="zenoh,udp", help="zenoh, udp or both, interleaved (default both)")
    ap.add_argument("--recorder", action="store_true", help="also a process that takes every message")
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--world-nice", type=int, default=-10,
                    help="the world's nice increment when root (default -10, the launcher's in realtime)")
    ap.add_argument("--world-us", type=float, default=300.0, help="the world's work per tick after sending (us)")
    ap.add_argument("--leader-us", type=float, default=60.0, help="the leader's work per step (us)")
    ap.add_argument("--follower-us", type=float, default=54.0, help="a follower's work per step (us)")
    a = ap.parse_args()
    print(f"# {time.strftime('%Y-%m-%d %H:%M')}, load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores, "
          f"recorder {'yes' if a.recorder else 'no'}")
    print("| transport | N | late ticks | stale cmds | p50 ms | p99 ms | CPU/robot/step us | world us/step |")
    print("|---|---|---|---|---|---|---|---|")
    for _ in range(a.reps):
        for n in [int(x) for x in a.n.split(",")]:
            for t in a.transport.split(","):
                r = one(t, n, a.seconds, a.dt, a.recorder, a)
                print(f"| {t} | {n} | {100 * r['late']:.2f} % | {r['stale']} / {r['cmds']} | {r['p50_ms']:.2f} "
                      f"| {r['p99_ms']:.2f} | {r['cpu_robot_us']:.0f} | {r['cpu_world_us']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
