"""What TLS + usrpwd + ACL cost: opening a client session and a ping-pong round trip through a
router, plain TCP against the configs of ``python -m deploy.secure init``, interleaved.

    .venv/bin/python benchmarks/bench_secure.py [--opens 30] [--rounds 2000] [--blocks 10]

Two routers run as ``deploy.router`` processes on 127.0.0.1: one plain (``tcp/``, no auth), one
from a generated ``router.json5`` (TLS only, mutual TLS, usrpwd, the ACL). Opens alternate
plain / secure; the ping-pong runs in blocks that alternate too (two client sessions in this
process, a 64-byte frame each way, the answer sent from the subscriber's callback), so a change
of machine load weighs on both alike. Prints medians and p99s.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config, open_session  # noqa: E402


def _wait_open(cfg_fn, timeout_s: float = 20.0):
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(cfg_fn())
        except Exception:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.2)


def _pingpong(a, b, rounds: int) -> list[float]:
    """Round trips in us: a puts on ping, b's callback answers on pong, a waits for it."""
    got = threading.Event()
    pong_pub = b.declare_publisher(keys.cmd("formation", 2), express=True)
    sub_b = b.declare_subscriber(keys.cmd("formation", 1), lambda s: pong_pub.put(s.payload))
    sub_a = a.declare_subscriber(keys.cmd("formation", 2), lambda s: got.set())
    ping_pub = a.declare_publisher(keys.cmd("formation", 1), express=True)
    payload = bytes(64)
    time.sleep(0.3)
    for _ in range(50):  # warm up, and wait until the route exists
        got.clear()
        ping_pub.put(payload)
        got.wait(1.0)
    out = []
    for _ in range(rounds):
        got.clear()
        t0 = time.perf_counter_ns()
        ping_pub.put(payload)
        if not got.wait(2.0):
            raise RuntimeError("a ping got no pong")
        out.append((time.perf_counter_ns() - t0) / 1e3)
    for z in (ping_pub, sub_a, sub_b, pong_pub):
        z.undeclare()
    return out


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--opens", type=int, default=30, help="session opens of each kind (default 30)")
    ap.add_argument("--rounds", type=int, default=2000, help="ping-pong rounds of each kind (default 2000)")
    ap.add_argument("--blocks", type=int, default=10, help="alternating blocks the rounds are split into")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_secure_"))
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    d = tmp / "swarm"
    subprocess.run([sys.executable, "-m", "deploy.secure", "init", "--out", str(d), "--hosts", f"A=127.0.0.1:{port}",
                    "--robots", "1-2"], check=True, cwd=ROOT, capture_output=True)
    plain_ep = free_tcp_endpoint()
    py = [sys.executable, "-m", "deploy.router", "--log-level", "WARNING", "--exit-with-parent"]
    routers = [subprocess.Popen(py + ["--listen", plain_ep], cwd=ROOT),
               subprocess.Popen(py + ["--zenoh-config", str(d / "hosts" / "A" / "router.json5")], cwd=ROOT)]
    try:
        plain = lambda: make_config(mode="client", connect=[plain_ep])  # noqa: E731
        secure = lambda user="robot-1": make_config(config_file=d / "hosts" / "A" / f"{user}.json5")  # noqa: E731
        for f in (plain, secure):
            _wait_open(f).close()
        opens: dict[str, list[float]] = {"plain": [], "tls": []}
        for _ in range(args.opens):
            for name, f in (("plain", plain), ("tls", secure)):
                cfg = f()
                t0 = time.perf_counter()
                s = open_session(cfg)
                opens[name].append((time.perf_counter() - t0) * 1e3)
                s.close()
        rtt: dict[str, list[float]] = {"plain": [], "tls": []}
        pairs = {"plain": (open_session(plain()), open_session(plain())),
                 "tls": (open_session(secure("robot-1")), open_session(secure("robot-2")))}
        per = max(1, args.rounds // args.blocks)
        for _ in range(args.blocks):
            for name in ("plain", "tls"):
                rtt[name] += _pingpong(*pairs[name], per)
        for a, b in pairs.values():
            a.close()
            b.close()
    finally:
        for r in routers:
            r.terminate()
            r.wait(10)
    print(f"session open (client -> router on 127.0.0.1), {args.opens} interleaved each:")
    for name, xs in opens.items():
        print(f"  {name:5s} median {statistics.median(xs):6.1f} ms   p90 {_pct(xs, 0.9):6.1f} ms")
    print(f"  tls / plain (medians): {statistics.median(opens['tls']) / statistics.median(opens['plain']):.2f}x")
    print(f"ping-pong 64 B through the router, {per * args.blocks} rounds each in {args.blocks} alternating blocks:")
    for name, xs in rtt.items():
        print(f"  {name:5s} p50 {_pct(xs, 0.5):6.0f} us   p99 {_pct(xs, 0.99):6.0f} us")
    print(f"  tls / plain (p50): {_pct(rtt['tls'], 0.5) / _pct(rtt['plain'], 0.5):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
