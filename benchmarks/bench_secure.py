"""What TLS + usrpwd + ACL cost: opening a client session and a ping-pong round trip through a
router, plain TCP against the configs of ``python -m deploy.secure init``, interleaved.

    .venv/bin/python benchmarks/bench_secure.py [--opens 30] [--rounds 2000] [--blocks 10] [--runs 0]

Two routers run as ``deploy.router`` processes on 127.0.0.1: one plain (``tcp/``, no auth), one
from a generated ``router.json5`` (TLS only, mutual TLS, usrpwd, the ACL). Opens alternate
plain / secure; the ping-pong runs in blocks that alternate too (two client sessions in this
process, a 64-byte frame each way, the answer sent from the subscriber's callback), so a change
of machine load weighs on both alike. Prints medians and p99s.

``--runs N``: also N interleaved pairs of a whole lockstep run of the paper scenario (3 s) on three
"hosts" of 127.0.0.1 (A: router, world, recorder; B: router, robots 1-2; C: router, robots 3-4;
every process a client of its host's router): plain TCP, the generated configs with the ACL
disabled (TLS + usrpwd), and the generated configs; the world's speed and tick-to-command latency
from its ``--summary``.
"""

from __future__ import annotations

import argparse
import json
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


def _plain(tree: dict) -> dict:
    """A generated config without TLS, credentials and ACL: the same topology over tcp/."""
    t = json.loads(json.dumps(tree))
    for part in ("listen", "connect"):
        if part in t:
            t[part]["endpoints"] = [e.replace("tls/", "tcp/") for e in t[part]["endpoints"]]
    t.pop("access_control", None)
    t["transport"].pop("auth", None)
    t["transport"].pop("link", None)
    return t


def _lockstep_run(d: Path, tag: str, out: Path) -> dict:
    """One 3-host lockstep run from the configs under d/hosts (``tag``: secure, noacl (TLS and
    usrpwd, access_control disabled) or plain)."""
    from protocol.transport.zenoh_transport import load_config_file

    h = d / "hosts"
    cfg = {}
    for f in h.glob("*/*.json5"):
        tree = load_config_file(f)
        dst = out / f"{tag}-{f.parent.name}-{f.name}"
        if tag == "noacl" and "access_control" in tree:
            tree["access_control"]["enabled"] = False
        dst.write_text(json.dumps(_plain(tree) if tag == "plain" else tree))
        cfg[(f.parent.name, f.stem)] = str(dst)
    py = ["nice", "-n", "19", sys.executable, "-m"]
    key = ["--key-file", str(d / "swarm.key"), "--exit-with-parent"]
    log = open(out / f"{tag}.log", "ab")
    procs = [subprocess.Popen(py + ["deploy.router", "--zenoh-config", cfg[(n, "router")], "--exit-with-parent"],
                              stdout=log, stderr=log, cwd=ROOT) for n in ("A", "B", "C")]
    procs.append(subprocess.Popen(py + ["deploy.record", "--out", str(out / f"{tag}.mcap"), "--zenoh-config",
                                        cfg[("A", "recorder")], *key], stdout=log, stderr=log, cwd=ROOT))
    for rid, host in ((1, "B"), (2, "B"), (3, "C"), (4, "C")):
        role = "agents.leader" if rid == 1 else "agents.follower"
        procs.append(subprocess.Popen(py + [role, "--id", str(rid), "--zenoh-config", cfg[(host, f"robot-{rid}")],
                                            *key], stdout=log, stderr=log, cwd=ROOT))
    summary = out / f"{tag}-summary.json"
    try:
        rc = subprocess.run(py + ["world", "--scenario", "paper_2lm", "--duration", "3", "--wait-for", "251",
                                  "--zenoh-config", cfg[("A", "world")], "--summary", str(summary), *key],
                            stdout=log, stderr=log, cwd=ROOT, timeout=180).returncode
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:  # seen once: a TLS router slow to close; say so, go on
                print(f"  ({tag}) {' '.join(p.args[4:6])} still running 20 s after SIGTERM: killed", flush=True)
                p.kill()
                p.wait(10)
        (out / f"{tag}.mcap").unlink(missing_ok=True)
    if rc != 0:
        raise RuntimeError(f"{tag} run failed (world exit {rc}): {out / (tag + '.log')}")
    return json.loads(summary.read_text())


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--opens", type=int, default=30, help="session opens of each kind (default 30)")
    ap.add_argument("--rounds", type=int, default=2000, help="ping-pong rounds of each kind (default 2000)")
    ap.add_argument("--blocks", type=int, default=10, help="alternating blocks the rounds are split into")
    ap.add_argument("--runs", type=int, default=0, help="interleaved pairs of a 3-host lockstep run (default 0)")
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
    if args.runs:
        d3 = tmp / "three"
        ports = [free_tcp_endpoint().rsplit(":", 1)[1] for _ in range(3)]
        inv = tmp / "inv.toml"
        inv.write_text("".join(f'[[hosts]]\nname = "{n}"\naddress = "127.0.0.1"\nport = {p}\nruns = {r}\n'
                               for n, p, r in zip("ABC", ports, ('["world", "recorder"]', '["robots:1-2"]',
                                                                 '["robots:3-4"]'))))
        subprocess.run([sys.executable, "-m", "deploy.secure", "init", "--out", str(d3), "--inventory", str(inv)],
                       check=True, cwd=ROOT, capture_output=True)
        res: dict[str, list[dict]] = {"plain": [], "noacl": [], "secure": []}
        order = list(res)
        for i in range(args.runs):
            for tag in (order if i % 2 == 0 else order[::-1]):
                res[tag].append(_lockstep_run(d3, tag, tmp))
        print(f"lockstep paper_2lm 3 s, 3 hosts on 127.0.0.1 (router each; world+recorder / robots 1-2 / 3-4), "
              f"{args.runs} interleaved pairs:")
        for name, rs in res.items():
            sp = [r["speed_x_realtime"] for r in rs]
            lat = [r["latency_tick_to_cmd_us"]["p50"] for r in rs]
            print(f"  {name:6s} speed median {statistics.median(sp):5.2f}x ({', '.join(f'{x:.2f}' for x in sp)})   "
                  f"tick->cmd p50 median {statistics.median(lat):6.0f} us   missed deadlines "
                  f"{sum(r['missed_deadlines'] for r in rs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
