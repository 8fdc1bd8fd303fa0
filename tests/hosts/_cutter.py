"""Cut a host's link at a given simulation time of a running world, and heal it later.

    python tests/hosts/_cutter.py --connect tcp/10.99.0.1:7447 --key-file K --at 4 --for 3 \
        --down "ip -n NS link set V down" --up "ip -n NS link set V up" --out cut.json

A client of a router (run it in the world's host, ``ip netns exec``) that follows the world's
ticks; at the first tick at or after ``--at`` simulation seconds it runs ``--down``, and
``--for`` wall seconds later ``--up`` (``--for 0``: never). It writes the simulation and wall
times of both to ``--out`` (the tick it had seen last when each ran), then exits.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.bus import Bus  # noqa: E402
from protocol.mavlink import Codec  # noqa: E402
from protocol.messages import Tick  # noqa: E402
from protocol.signing import load_key  # noqa: E402
from protocol.transport.zenoh_transport import make_config  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--key-file", required=True)
    ap.add_argument("--swarm", default="formation")
    ap.add_argument("--at", type=float, required=True)
    ap.add_argument("--for", dest="dur", type=float, required=True)
    ap.add_argument("--down", required=True)
    ap.add_argument("--up", default="")
    ap.add_argument("--out", required=True)
    ap.add_argument("--timeout", type=float, default=300.0)
    a = ap.parse_args()
    cfg = make_config(mode="client", connect=[a.connect], connect_timeout_ms=60_000)
    rec: dict = {"at_s": a.at, "for_s": a.dur}
    with Bus.open(Codec(keys.GCS_ID + 1, 7, load_key(a.key_file)), cfg) as bus:
        ticks = bus.inbox(keys.tick(a.swarm), maxlen=4096, types=(Tick,))
        last = -1.0
        t_end = time.monotonic() + a.timeout
        cut_wall = None
        while time.monotonic() < t_end:
            for rx in ticks.drain():
                last = max(last, rx.msg.sim_time_s)
            if cut_wall is None and last >= a.at:
                subprocess.run(shlex.split(a.down), check=True)
                cut_wall = time.monotonic()
                rec.update(cut_sim_s=last, cut_unix_s=time.time())
                if a.dur <= 0:
                    break
            if cut_wall is not None and time.monotonic() >= cut_wall + a.dur:
                subprocess.run(shlex.split(a.up), check=True)
                rec.update(heal_sim_s=last, heal_unix_s=time.time(), heal_wall_after_s=time.monotonic() - cut_wall)
                break
            ticks.wait(0.005)
    Path(a.out).write_text(json.dumps(rec))
    return 0 if cut_wall is not None else 1


if __name__ == "__main__":
    raise SystemExit(main())
