"""Protocol benchmarks; prints figures (results are quoted in docs/protocol.md).

    .venv/bin/python benchmarks/bench_protocol.py            # everything
    .venv/bin/python benchmarks/bench_protocol.py --codec    # codec only
    .venv/bin/python benchmarks/bench_protocol.py --rounds 5000

1. Codec: encode+sign+decode+verify of one UNICYCLE_COMMAND, per-operation median
   (goal <= 30 us); also unsigned, encode alone, decode alone, and pymavlink's own
   pack + parse_buffer for comparison.
2. Ping-pong between two processes (this script re-runs itself as the echo process,
   peers on 127.0.0.1, multicast scouting off), 64-byte-class messages:
   * ``raw-cb``: raw Zenoh bytes, echo answers inside the Zenoh callback (the floor);
   * ``framed-cb``: the same with a signed frame decoded/verified and a new one
     encoded/signed inside the callbacks (framing cost without thread hand-offs);
   * ``raw-loop``: raw bytes, both ends hand samples to a loop thread through the Bus
     channel (the shape every agent uses);
   * ``framed-loop``: the same with signed MAVLink frames, encoded and decoded/verified
     at both ends (Bus.publisher / Bus.subscribe).
   * ``framed-inbox``: framed-loop with Bus.inbox at both ends (samples wait in Zenoh's ring
     and are decoded on the loop's thread: no callback thread, no hand-over), the shape the
     world and the robots use for their hot inputs.
   Goal: framing adds <= 50 % to the p50.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from typing import Callable

import zenoh

from protocol import keys
from protocol import messages as m
from protocol.bus import Bus
from protocol.transport.zenoh_transport import free_tcp_endpoint
from protocol.mavlink import Codec, make_pymavlink

SWARM = "bench"
KEY = bytes(range(32))


def _k(name: str) -> str:
    return f"{keys.prefix(SWARM)}/{name}"


# --------------------------------------------------------------------------- codec


def _per_op_median_us(fn, n: int) -> float:
    pc = time.perf_counter_ns
    samples = []
    for _ in range(n):
        t0 = pc()
        fn()
        samples.append(pc() - t0)
    return statistics.median(samples) / 1000.0


def bench_codec(n: int = 20000) -> dict[str, float]:
    msg = m.UnicycleCommand(1234, 3, 0.123456789, -0.987654321)
    out: dict[str, float] = {}
    for label, key in (("signed", KEY), ("unsigned", None)):
        import logging

        logging.getLogger("protocol.mavlink").setLevel(logging.ERROR)
        tx, rx = Codec(3, 1, key), Codec(250, 1, key)
        for _ in range(2000):
            rx.decode(tx.encode(msg))
        out[f"encode+decode {label}"] = _per_op_median_us(lambda: rx.decode(tx.encode(msg)), n)
        frames = [tx.encode(msg) for _ in range(n)]
        it = iter(frames)
        out[f"decode {label}"] = _per_op_median_us(lambda: rx.decode(next(it)), n)
        out[f"encode {label}"] = _per_op_median_us(lambda: tx.encode(msg), n)
    a, b = make_pymavlink(3, 1, KEY), make_pymavlink(250, 1, KEY)

    def pym() -> None:
        b.parse_buffer(a.unicycle_command_encode(1234, 3, 0.123456789, -0.987654321).pack(a))

    for _ in range(2000):
        pym()
    out["pymavlink pack+parse_buffer signed"] = _per_op_median_us(pym, n)
    return out


# --------------------------------------------------------------------------- ping-pong


def echo(endpoint: str) -> int:
    """The echo process: answers on the three modes until told to stop."""
    with Bus.open(Codec(4, 1, KEY), listen=[], connect=[endpoint]) as bus:
        s = bus.transport.session
        pong_cb = s.declare_publisher(_k("raw-cb/pong"), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        s.declare_subscriber(_k("raw-cb/ping"), lambda sample: pong_cb.put(sample.payload))
        cb_codec = Codec(4, 2, KEY)
        pong_fcb = s.declare_publisher(_k("framed-cb/pong"), express=True, congestion_control=zenoh.CongestionControl.BLOCK)

        def framed_cb(sample: zenoh.Sample) -> None:
            c = cb_codec.decode(sample.payload.to_bytes(), 250).msg
            pong_fcb.put(cb_codec.encode(m.UnicycleCommand(c.step, 4, c.v_mps, c.w_radps)))

        s.declare_subscriber(_k("framed-cb/ping"), framed_cb)
        raw_in = bus.subscribe_raw(_k("raw-loop/ping"))
        raw_out = bus.raw_publisher(_k("raw-loop/pong"))
        fr_in = bus.subscribe(_k("framed-loop/ping"), expected_sender=250)
        fr_out = bus.publisher(_k("framed-loop/pong"))
        fi_in = bus.inbox(_k("framed-inbox/ping"), expected_sender=250)
        fi_out = bus.publisher(_k("framed-inbox/pong"))
        stop = bus.subscribe_raw(_k("stop"))
        bus.alive(keys.alive(SWARM, 4))

        def inbox_loop() -> None:
            while not stop.wait(0):
                r = fi_in.get(timeout=0.5)
                if r is not None:
                    c = r.msg
                    fi_out.put(m.UnicycleCommand(c.step, 4, c.v_mps, c.w_radps))

        th_in = threading.Thread(target=inbox_loop, daemon=True)
        th_in.start()

        def raw_loop() -> None:
            while True:
                r = raw_in.get(timeout=0.5)
                if r is not None:
                    raw_out.put(r.payload)
                elif stop.wait(0):
                    return

        th = threading.Thread(target=raw_loop, daemon=True)
        th.start()
        while not stop.wait(0):
            r = fr_in.get(timeout=0.5)
            if r is not None:
                c = r.msg
                fr_out.put(m.UnicycleCommand(c.step, 4, c.v_mps, c.w_radps))
        th.join(2)
        th_in.join(2)
    return 0


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def bench_pingpong(rounds: int, warmup: int = 500) -> dict[str, dict[str, float]]:
    ep = free_tcp_endpoint()
    results: dict[str, dict[str, float]] = {}
    with Bus.open(Codec(250, 1, KEY), listen=[ep]) as bus:
        alive = bus.watch_alive(keys.alive(SWARM, 4))
        proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--echo", ep])
        try:
            ev = alive.get(timeout=20)
            if ev is None:
                raise RuntimeError("echo process did not come up")
            time.sleep(0.5)
            s = bus.transport.session
            payload = Codec(250, 1, KEY).encode(m.UnicycleCommand(1, 3, 0.1, 0.2))  # same size as a frame

            # raw-cb: wait on an Event set from the callback (no channel)
            got = threading.Event()
            s.declare_subscriber(_k("raw-cb/pong"), lambda sample: got.set())
            ping = s.declare_publisher(_k("raw-cb/ping"), express=True, congestion_control=zenoh.CongestionControl.BLOCK)

            def raw_cb_round() -> bool:
                got.clear()
                ping.put(payload)
                return got.wait(2.0)

            # framed-cb: the same, with encode/sign and decode/verify inside the callbacks
            fcb_codec = Codec(250, 2, KEY)
            fgot = threading.Event()
            fbox: list = []

            def on_fpong(sample: zenoh.Sample) -> None:
                fbox.append(fcb_codec.decode(sample.payload.to_bytes(), 4).msg)
                fgot.set()

            s.declare_subscriber(_k("framed-cb/pong"), on_fpong)
            fping = s.declare_publisher(_k("framed-cb/ping"), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            fstep = [0]

            def framed_cb_round() -> bool:
                fgot.clear()
                fstep[0] += 1
                fping.put(fcb_codec.encode(m.UnicycleCommand(fstep[0], 3, 0.1, 0.2)))
                ok = fgot.wait(2.0)
                return ok and fbox.pop().step == fstep[0]

            raw_in = bus.subscribe_raw(_k("raw-loop/pong"))
            raw_out = bus.raw_publisher(_k("raw-loop/ping"))

            def raw_loop_round() -> bool:
                raw_out.put(payload)
                return raw_in.get(timeout=2.0) is not None

            def framed(rx, tx) -> Callable[[], bool]:
                """One round: send a numbered command, wait for the echo's answer of that number."""
                step = [0]

                def round_() -> bool:
                    step[0] += 1
                    tx.put(m.UnicycleCommand(step[0] & 0xFFFFFFFF, 3, 0.1, 0.2))
                    r = rx.get(timeout=2.0)
                    return r is not None and r.msg.step == step[0]

                return round_

            framed_round = framed(bus.subscribe(_k("framed-loop/pong"), expected_sender=4),
                                  bus.publisher(_k("framed-loop/ping")))
            inbox_round = framed(bus.inbox(_k("framed-inbox/pong"), expected_sender=4),
                                 bus.publisher(_k("framed-inbox/ping")))

            time.sleep(0.5)
            modes = [("raw-cb", raw_cb_round), ("framed-cb", framed_cb_round), ("raw-loop", raw_loop_round),
                     ("framed-loop", framed_round), ("framed-inbox", inbox_round)]
            for name, fn in modes:
                for _ in range(warmup):
                    if not fn():
                        raise RuntimeError(f"{name}: no reply during warm-up")
            # interleaved: one round of each mode in turn, so that the load of a shared
            # machine changing during the run weighs on every mode alike
            lat: dict[str, list[float]] = {name: [] for name, _ in modes}
            pc = time.perf_counter_ns
            for _ in range(rounds):
                for name, fn in modes:
                    t0 = pc()
                    ok = fn()
                    lat[name].append((pc() - t0) / 1000.0)
                    if not ok:
                        raise RuntimeError(f"{name}: lost reply")
            for name, xs in lat.items():
                results[name] = {"p50_us": _pct(xs, 50), "p99_us": _pct(xs, 99), "mean_us": statistics.fmean(xs)}
            bus.put_raw(_k("stop"), b"1")
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return results


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    p.add_argument("--codec", action="store_true", help="codec figures only")
    p.add_argument("--rounds", type=int, default=5000)
    p.add_argument("--n", type=int, default=20000, help="codec operations")
    p.add_argument("--json", action="store_true", help="also print a JSON line")
    a = p.parse_args()
    if a.echo:
        return echo(a.echo)
    out: dict = {"codec_us": bench_codec(a.n)}
    print("codec, per-operation median (us):")
    for k, v in out["codec_us"].items():
        print(f"  {k:40s} {v:7.2f}")
    if not a.codec:
        pp = bench_pingpong(a.rounds)
        out["pingpong_us"] = pp
        print(f"ping-pong between two processes, {a.rounds} rounds (us):")
        for k, v in pp.items():
            print(f"  {k:12s} p50 {v['p50_us']:7.1f}  p99 {v['p99_us']:7.1f}  mean {v['mean_us']:7.1f}")
        r_loop = pp["framed-loop"]["p50_us"] / pp["raw-loop"]["p50_us"]
        r_cb = pp["framed-cb"]["p50_us"] / pp["raw-cb"]["p50_us"]
        out["ratio_p50_framed_vs_raw_loop"] = r_loop
        out["ratio_p50_framed_vs_raw_cb"] = r_cb
        print(f"  framing adds {100 * (r_cb - 1):.0f} % to p50 in callbacks (framed-cb vs raw-cb), "
              f"{100 * (r_loop - 1):.0f} % with loop threads (framed-loop vs raw-loop)")
        r_in = pp["framed-inbox"]["p50_us"] / pp["framed-loop"]["p50_us"]
        out["ratio_p50_inbox_vs_framed_loop"] = r_in
        print(f"  Bus.inbox instead of Bus.subscribe: p50 x{r_in:.2f} (framed-inbox vs framed-loop)")
    if a.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
