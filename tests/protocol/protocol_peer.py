"""Helper process for the multi-process protocol test (star: the world is a Zenoh router
in this Python process, robot and intruder are clients): ``python -m protocol_peer ROLE ...``.

Roles (all print one JSON line with their counters on stdout at the end):

* ``world``: listens; publishes FORMATION_TICK k, waits for robot 3's UNICYCLE_COMMAND for
  step k (lockstep), ``--steps`` times; then waits until ``--expect-rejects`` frames were
  rejected (or a timeout) and reports.
* ``robot``: connects; answers every tick with a command for that step; stops after the
  last step.
* ``intruder``: connects with the wrong key; once it sees traffic it sends ``--forged``
  wrongly signed commands claiming to be robot 3 (and 4), and replays ``--replays``
  genuine frames of robot 3 captured raw off the bus.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from protocol import keys
from protocol import messages as m
from protocol.bus import Bus
from protocol.mavlink import Codec

SWARM = "mp"


def _key(hexkey: str) -> bytes:
    return bytes.fromhex(hexkey)


def world(a: argparse.Namespace) -> dict:
    with Bus.open(Codec(keys.WORLD_ID, 1, _key(a.key)), mode="router", listen=[a.endpoint]) as bus:
        cmds = bus.subscribe(keys.all_of_topic(SWARM, keys.TOPIC_CMD), maxlen=1024)
        tick = bus.publisher(keys.tick(SWARM))
        alive = bus.watch_alive(keys.all_alive(SWARM))
        # wait for the robot's liveliness token before starting the clock
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            ev = alive.get(timeout=0.5)
            if ev is not None and ev.alive and ev.sysid == 3:
                break
        else:
            return {"error": "robot never came up"}
        time.sleep(0.3)  # let the robot's subscription to the tick propagate
        got: list[tuple[int, float, float]] = []
        missed = 0
        for k in range(a.steps):
            tick.put(m.Tick(k, k * 0.1, 0.1))
            t_end = time.monotonic() + 2.0
            while True:
                r = cmds.get(timeout=max(0.0, t_end - time.monotonic()))
                if r is None:
                    missed += 1
                    break
                if isinstance(r.msg, m.UnicycleCommand) and r.msg.step == k and r.header.sysid == 3:
                    got.append((r.msg.step, r.msg.v_mps, r.msg.w_radps))
                    break
        tick.put(m.Tick(a.steps, a.steps * 0.1, 0.1))  # tells the robot to stop
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            link = bus.counters()["links"].get(keys.all_of_topic(SWARM, keys.TOPIC_CMD), {})
            if link.get("rejected", 0) >= a.expect_rejects:
                break
            time.sleep(0.05)
        time.sleep(0.3)
        # every accepted command was robot 3's answer to a tick: all must equal the formula
        ok = all(v == 0.5 + s * 1e-3 and w == -0.25 * s for s, v, w in got)
        late = [r.msg for r in cmds.drain()]
        return {"role": "world", "received": len(got), "missed": missed, "values_ok": ok,
                "late_accepted": len(late), "counters": bus.counters()}


def robot(a: argparse.Namespace) -> dict:
    with Bus.open(Codec(3, 1, _key(a.key)), mode="client", connect=[a.endpoint]) as bus:
        ticks = bus.subscribe(keys.tick(SWARM), maxlen=64)
        cmd = bus.publisher(keys.cmd(SWARM, 3))
        answered = 0
        with bus.alive(keys.alive(SWARM, 3)):
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                r = ticks.get(timeout=1.0)
                if r is None:
                    continue
                s = r.msg.step
                if s >= a.steps:
                    break
                cmd.put(m.UnicycleCommand(s, 3, 0.5 + s * 1e-3, -0.25 * s))
                answered += 1
            time.sleep(0.5)
        return {"role": "robot", "answered": answered, "counters": bus.counters()}


def intruder(a: argparse.Namespace) -> dict:
    with Bus.open(Codec(3, 1, _key(a.key)), mode="client", connect=[a.endpoint]) as bus:
        seen = bus.subscribe_raw(keys.cmd(SWARM, 3), maxlen=4096)
        ticks = bus.subscribe(keys.tick(SWARM), maxlen=64)  # all rejected: wrong key
        fake3 = bus.publisher(keys.cmd(SWARM, 3))
        other = Codec(4, 1, _key(a.key))
        raw4 = bus.raw_publisher(keys.cmd(SWARM, 4))
        raw3 = bus.raw_publisher(keys.cmd(SWARM, 3))
        captured: list[bytes] = []
        deadline = time.monotonic() + 30
        while len(captured) < a.replays and time.monotonic() < deadline:
            r = seen.get(timeout=0.5)
            if r is not None:
                captured.append(r.payload)
        sent = 0
        for i in range(a.forged):
            fake3.put(m.UnicycleCommand(i, 3, 9.0, 9.0))
            raw4.put(other.encode(m.UnicycleCommand(i, 4, 9.0, 9.0)))
            sent += 2
        time.sleep(0.2)
        for f in captured:
            raw3.put(f)
        time.sleep(0.5)
        tick_link = bus.counters()["links"][keys.tick(SWARM)]
        return {"role": "intruder", "forged_sent": sent, "replayed": len(captured),
                "ticks_rejected": tick_link["rejected"], "ticks_accepted": tick_link["rx"]}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["world", "robot", "intruder"])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--key", required=True, help="signing key, hex")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--forged", type=int, default=50)
    p.add_argument("--replays", type=int, default=10)
    p.add_argument("--expect-rejects", type=int, default=0)
    a = p.parse_args()
    out = {"world": world, "robot": robot, "intruder": intruder}[a.role](a)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
