"""Helpers to start the real processes on 127.0.0.1 for integration tests (no mocks)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from protocol import keys
from protocol.bus import Bus, free_tcp_endpoint, make_config
from protocol.mavlink import Codec
from protocol.messages import TruePose
from protocol.signing import generate_key, save_key

ROOT = Path(__file__).resolve().parents[2]


class Procs:
    """Start processes, collect their output, and make sure none outlives the test."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.key_file = tmp / "swarm.key"
        save_key(self.key_file, generate_key())
        self.endpoint = free_tcp_endpoint()

    def start(self, name: str, module: str, *args: str, listen: bool = False) -> subprocess.Popen:
        bus = ["--listen", self.endpoint] if listen else ["--connect", self.endpoint]
        argv = [sys.executable, "-m", module, *args, *bus, "--key-file", str(self.key_file), "--exit-with-parent"]
        log = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, stdin=subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def start_all_robots(self, scenario_ids: Iterable[tuple[int, str]]) -> None:
        for rid, role in scenario_ids:
            if role == "leader":
                self.start(f"leader{rid}", "agents.leader", "--id", str(rid))
            else:
                self.start(f"follower{rid}", "agents.follower", "--id", str(rid))

    def wait(self, timeout: float) -> dict[str, int | None]:
        deadline = time.monotonic() + timeout
        out = {}
        for name, p in self.procs.items():
            try:
                out[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                out[name] = None
        return out

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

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


class TruthTap:
    """A test's own Zenoh session that collects the world's TRUE_POSE frames."""

    def __init__(self, procs: Procs, swarm: str = "formation", listen: bool = False) -> None:
        from protocol.signing import load_key

        codec = Codec(keys.LAUNCHER_ID, 9, load_key(procs.key_file))
        cfg = make_config(mode="peer", listen=[procs.endpoint] if listen else None,
                          connect=[] if listen else [procs.endpoint])
        self.bus = Bus.open(codec, cfg)
        self.sub = self.bus.subscribe(keys.all_truth(swarm), maxlen=1_000_000, types=(TruePose,))
        self.poses: dict[tuple[int, int], tuple[float, float, float]] = {}

    def collect(self) -> None:
        for rx in self.sub.drain():
            m = rx.msg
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
