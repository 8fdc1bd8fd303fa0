"""Helpers for the recorder/replay/report tests and the recorder benchmark (real processes, no mocks).

Also a script: a traffic generator that publishes what a run's processes would (truth, bearings,
relobs, tick, cmd, estimate; each frame signed by the system that would send it) and writes what
it sent to a JSON file:

    python tests/integration/_busproc.py --connect tcp/127.0.0.1:PORT --key-file K --out sent.json \
        --robots 4 --landmarks 2 --rate 200 --steps 400 [--forged 10] [--garbled 5] [--skip 3] [--wait-for 251]

It waits for the liveliness token of each ``--wait-for`` sysid (the recorder's, 251) before the
first frame, as the world does.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.bus import Bus  # noqa: E402
from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config  # noqa: E402
from protocol.mavlink import Codec  # noqa: E402
from protocol.messages import (  # noqa: E402
    LandmarkBearing,
    PoseEstimate,
    RelativeObservation,
    RelativeStateEstimate,
    Tick,
    TRUE_POSES_MAX,
    TruePoses,
    UnicycleCommand,
)
from protocol.signing import generate_key, load_key, save_key  # noqa: E402

SCRIPT = Path(__file__).resolve()


# --------------------------------------------------------------------------- process helpers


class Procs:
    """Start processes with their output in files; none outlives the test (``kill_all``)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = Path(tmp)
        self.key_file = self.tmp / "swarm.key"
        if not self.key_file.exists():
            save_key(self.key_file, generate_key())
        self.key = load_key(self.key_file)
        self.endpoint = free_tcp_endpoint()
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        out = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen([sys.executable, *argv], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT,
                             stdin=subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def module(self, name: str, module: str, *args: str, listen: bool = False, sign: bool = True) -> subprocess.Popen:
        bus = ["--listen", self.endpoint] if listen else ["--connect", self.endpoint]
        auth = ["--key-file", str(self.key_file)] if sign else ["--no-signing"]
        return self.start(name, ["-m", module, *args, *bus, *auth, "--exit-with-parent"])

    def generator(self, name: str, out: Path, *args: str, listen: bool = False) -> subprocess.Popen:
        bus = ["--listen", self.endpoint] if listen else ["--connect", self.endpoint]
        return self.start(name, [str(SCRIPT), *bus, "--key-file", str(self.key_file), "--out", str(out), *args])

    def log(self, name: str) -> str:
        p = self.tmp / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def logs(self) -> str:
        return "\n".join(f"==== {n}\n{self.log(n)[-3000:]}" for n in self.procs)

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def open_test_bus(sysid: int, key: bytes | None, *, listen: str | None = None, connect: str | None = None) -> Bus:
    cfg = make_config(mode="peer", listen=[listen] if listen else None, connect=[connect] if connect else [])
    return Bus.open(Codec(sysid, 1, key), cfg)


def until(cond, timeout: float = 5.0) -> bool:
    """True as soon as ``cond()`` is, polling every 10 ms; its last value after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def wait_alive(bus: Bus, key: str, timeout_s: float) -> bool:
    sub = bus.watch_alive(key, history=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ev = sub.get(timeout=0.1)
        if ev is not None and ev.alive:
            sub.close()
            return True
    sub.close()
    return False


# --------------------------------------------------------------------------- traffic generator


def step_messages(k: int, robots: int, landmarks: int) -> list[tuple[int, str, object]]:
    """(sender sysid, key, message) of one step, in the world's order, then every robot's."""
    s = _SWARM
    out: list[tuple[int, str, object]] = []
    ids = list(range(1, robots + 1))
    for g in range(0, robots, TRUE_POSES_MAX):  # one TRUE_POSES per group of up to 10 robots, as the world
        group = ids[g : g + TRUE_POSES_MAX]
        out.append((keys.WORLD_ID, keys.truth(s, group[0]),
                    TruePoses.of(k, [(r, 0.01 * k + r, -0.5 * r, 0.001 * k) for r in group])))
    for j in range(landmarks):
        out.append((keys.WORLD_ID, keys.bearing(s, 1), LandmarkBearing(k, 1, j + 1, 0.1 * j + 1e-4 * k, 0.0025, True)))
    for r in ids[1:]:
        out.append((keys.WORLD_ID, keys.relobs(s, r), RelativeObservation(k, r, r - 1, 0.7, 0.01, 4e-4, 4e-4, True)))
    out.append((keys.WORLD_ID, keys.tick(s), Tick(k, 0.01 * k, 0.01)))
    for r in ids:
        out.append((r, keys.cmd(s, r), UnicycleCommand(k, r, 0.4, 0.01 * r)))
        if r == 1:
            est: object = PoseEstimate(k, 0.01 * k, 0.0, 0.0, (0.01, 0.0, 0.0, 0.01, 0.0, 0.001), 300.0, 0.5)
        else:
            est = RelativeStateEstimate(k, r - 1, 0.45, 0.7, 0.0, (0.001, 0.0, 0.0, 0.001, 0.0, 0.001))
        out.append((r, keys.estimate(s, r), est))
    return out


_SWARM = "formation"


def _generate(args: argparse.Namespace) -> int:
    global _SWARM
    _SWARM = args.swarm
    key = load_key(args.key_file)
    cfg = make_config(mode="peer", listen=args.listen or None, connect=args.connect)
    codecs: dict[int, Codec] = {}
    with Bus.open(Codec(keys.LAUNCHER_ID, 7, key), cfg) as bus:
        for sysid in args.wait_for:
            if not wait_alive(bus, keys.alive(_SWARM, sysid), 60.0):
                print(f"sysid {sysid} never came alive", file=sys.stderr)
                return 4
        pubs: dict[str, object] = {}
        counts: dict[str, int] = {}
        sent: dict[str, list[int]] = {}  # key -> send time (ns) of each frame, in order
        t0 = time.perf_counter()
        dt = 1.0 / args.rate
        garbled_left, forged_left, skip_left = args.garbled, args.forged, args.skip
        skip_key = keys.cmd(_SWARM, 2)
        for k in range(args.steps):
            target = t0 + k * dt
            while True:
                now = time.perf_counter()
                if now >= target:
                    break
                if target - now > 0.002:
                    time.sleep(target - now - 0.001)
            for sysid, key_expr, msg in step_messages(k, args.robots, args.landmarks):
                c = codecs.get(sysid)
                if c is None:
                    c = codecs[sysid] = Codec(sysid, 1, key)
                frame = c.encode(msg, key_expr)
                if skip_left and key_expr == skip_key and k % 20 == 7:
                    skip_left -= 1  # encoded (the sequence number advances) but never sent: a loss
                    continue
                p = pubs.get(key_expr)
                if p is None:
                    p = pubs[key_expr] = bus.raw_publisher(key_expr)
                p.put(frame)  # type: ignore[attr-defined]
                counts[key_expr] = counts.get(key_expr, 0) + 1
                sent.setdefault(key_expr, []).append(time.time_ns())
            if k % 10 == 5 and (forged_left or garbled_left):
                kk = keys.cmd(_SWARM, 1)
                frame = Codec(1, 1, key).encode(UnicycleCommand(k, 1, 9.9, 9.9), kk)
                if forged_left:  # wrong key: bad_signature
                    forged_left -= 1
                    bad = Codec(1, 1, bytes(32)).encode(UnicycleCommand(k, 1, 9.9, 9.9), kk)
                else:  # flipped payload byte: bad_crc
                    garbled_left -= 1
                    bad = bytearray(frame)
                    bad[12] ^= 0xFF
                    bad = bytes(bad)
                p = pubs.get(kk)
                if p is None:
                    p = pubs[kk] = bus.raw_publisher(kk)
                p.put(bad)  # type: ignore[attr-defined]
                counts[kk] = counts.get(kk, 0) + 1
                sent.setdefault(kk, []).append(time.time_ns())
        wall = time.perf_counter() - t0
        time.sleep(args.linger)
    Path(args.out).write_text(json.dumps({"counts": counts, "sent_ns": sent, "wall_s": wall,
                                          "forged": args.forged, "garbled": args.garbled}))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="traffic generator for the recorder tests/benchmark")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--key-file", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--swarm", default="formation")
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--landmarks", type=int, default=2)
    p.add_argument("--rate", type=float, default=100.0, help="steps per second")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--forged", type=int, default=0, help="frames signed with a wrong key (on robot 1's cmd)")
    p.add_argument("--garbled", type=int, default=0, help="frames with a flipped byte (on robot 1's cmd)")
    p.add_argument("--skip", type=int, default=0, help="frames of robot 2's cmd encoded but not sent (losses)")
    p.add_argument("--wait-for", type=int, action="append", default=[])
    p.add_argument("--linger", type=float, default=0.3)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *a: os._exit(143))
    return _generate(args)


if __name__ == "__main__":
    raise SystemExit(main())
