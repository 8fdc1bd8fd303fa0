"""Helpers to start the real processes on 127.0.0.1 for integration tests (no mocks)."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from protocol import keys
from protocol.bus import Bus
from protocol.transport.zenoh_transport import make_config
from protocol.mavlink import Codec
from protocol.messages import TruePose, TruePoses
from _busproc import Procs as _BaseProcs  # noqa: E402  (same folder, on sys.path under pytest)

ROOT = Path(__file__).resolve().parents[2]


class Procs(_BaseProcs):
    """The recorder tests' process helper (start, log, kill_all), plus robots by role and wait()."""

    def start_all_robots(self, scenario_ids: Iterable[tuple[int, str]]) -> None:
        for rid, role in scenario_ids:
            if role == "leader":
                self.module(f"leader{rid}", "agents.leader", "--id", str(rid))
            else:
                self.module(f"follower{rid}", "agents.follower", "--id", str(rid))

    def wait(self, timeout: float) -> dict[str, int | None]:
        deadline = time.monotonic() + timeout
        out = {}
        for name, p in self.procs.items():
            try:
                out[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                out[name] = None
        return out


class TruthTap:
    """A test's own Zenoh session that collects the world's truth frames (TRUE_POSES; TRUE_POSE too)."""

    def __init__(self, procs: Procs, swarm: str = "formation", listen: bool = False) -> None:
        from protocol.signing import load_key

        codec = Codec(keys.LAUNCHER_ID, 9, load_key(procs.key_file))
        cfg = make_config(mode="peer", listen=[procs.endpoint] if listen else None,
                          connect=[] if listen else [procs.endpoint])
        self.bus = Bus.open(codec, cfg)
        self.sub = self.bus.subscribe(keys.all_truth(swarm), maxlen=1_000_000, types=(TruePoses, TruePose))
        self.poses: dict[tuple[int, int], tuple[float, float, float]] = {}

    def collect(self) -> None:
        for rx in self.sub.drain():
            m = rx.msg
            if isinstance(m, TruePoses):
                for rid, x, y, th in m.entries():
                    self.poses[(m.step, rid)] = (x, y, th)
            else:
                self.poses[(m.step, m.robot_id)] = (m.x_m, m.y_m, m.theta_rad)

    def array(self, ids: tuple[int, ...], n_steps: int) -> np.ndarray:
        self.collect()
        out = np.full((n_steps + 1, len(ids), 3), np.nan)
        for (k, rid), p in self.poses.items():
            if k <= n_steps and rid in ids:
                out[k, ids.index(rid)] = p
        return out

    def close(self) -> None:
        self.bus.close()


def no_orphans(marker: str) -> list[int]:
    """PIDs of live processes whose command line contains `marker` (e.g. the test's tmp dir)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split()[2]
        except OSError:
            continue
        if marker in cmd and state != "Z":
            pids.append(int(d.name))
    return pids
