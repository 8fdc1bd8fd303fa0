"""A host cut off during a run on netns hosts, and what it did to the others (tests and benchmark).

:func:`run` starts one inventory on the hosts (A: world, recorder; B: robots 1-2; C: robots 3-4)
and, with ``cut_for`` set, ``_cutter.py`` on host A, which takes C's link down at simulation time
``cut_at`` for ``cut_for`` wall seconds (0: for good). :func:`measure` reads A's log and C's logs:

- per robot, in the window from the cut to 1 s after the heal: commands late (sent more than one
  step after their tick, signing timestamps: the hosts share this machine's clock) or missing;
- when each of C's followers held (its failsafe line) after the cut;
- the verdict (deploy/verdict.py) with the cut as a fault span and an outage of robots 3 and 4:
  ``recovery`` = every follower within recover_tol_m (5 cm) of rho_des within recover_s (5 s)
  of the heal.
"""

from __future__ import annotations

import datetime as dt
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from _hostrun import ROOT, inventory_text, run_hosts, start_host, write_inventory
from _netns import NetHosts, wait_all

RUNS = {"A": ["world", "recorder"], "B": ["robots:1-2"], "C": ["robots:3-4"]}
CUTTER = Path(__file__).resolve().parent / "_cutter.py"


def run(net: NetHosts, tmp: Path, clock: str, duration: float, cut_at: float | None = None,
        cut_for: float | None = None, host: str = "C", mode: str = "client") -> dict:
    extra = f'clock = "{clock}"\nduration_s = {duration}'
    inv = write_inventory(tmp, inventory_text(net, RUNS, mode=mode, extra=extra))
    procs = {h: start_host(net, h, inv, tmp) for h in ("C", "B", "A")}
    if cut_at is not None:
        veth = net._veth(host)[1]
        down = f"ip -n {net.switch} link set {veth} down"
        procs["cutter"] = net.popen("A", [sys.executable, str(CUTTER), "--connect", f"tcp/{net.address['A']}:7447",
                                          "--key-file", str(tmp / "swarm.key"), "--at", str(cut_at), "--for",
                                          str(cut_for), "--down", down, "--up", down.replace(" down", " up"),
                                          "--out", str(tmp / "cut.json")], tmp / "cutter.log", cwd=ROOT)
    t0 = time.monotonic()
    try:
        rc = wait_all(procs, 300)
    finally:
        if cut_at is not None:
            net.heal(host)  # a cut for good ends with the run: the hosts serve the next one
    return {"rc": rc, "wall_s": time.monotonic() - t0, "inventory": inv,
            "cut": json.loads((tmp / "cut.json").read_text()) if (tmp / "cut.json").exists() else None}


_TIME = re.compile(r"^(\d\d):(\d\d):(\d\d)\.(\d\d\d) ")


def _day_s(line: str) -> float | None:
    m = _TIME.match(line)
    return None if m is None else int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3]) + int(m[4]) / 1e3


def holds_after(tmp: Path, host: str, cut_unix: float) -> dict[str, float | None]:
    """Seconds from the cut to each follower's first failsafe HOLD line on ``host`` (None: none)."""
    t = dt.datetime.fromtimestamp(cut_unix)
    cut_day = t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6
    out: dict[str, float | None] = {}
    for f in sorted((tmp / host / "logs").glob("follower*.log")):
        out[f.stem] = None
        for line in f.read_text(errors="replace").splitlines():
            if "failsafe" in line and "HOLD" in line:
                s = _day_s(line)
                if s is not None and s >= cut_day - 0.05:
                    out[f.stem] = round(s - cut_day, 3)
                    break
    return out


def lateness(mcap: Path, t0: float, t1: float) -> dict[int, dict[str, float]]:
    """Per robot, over the steps with sim time in [t0, t1): commands missing, late (sent more than
    one step after their tick) and the p99 of tick -> command (ms)."""
    from deploy.logread import load_log, sent_ns
    from protocol import keys
    from protocol import messages as m

    log = load_log(mcap)
    sc = log.scenario()
    dt_s = sc.clock.dt_s
    tick = {}
    for f in log.frames.get(keys.tick(sc.bus.swarm), ()):
        if isinstance(f.msg, m.Tick):
            tick.setdefault(f.msg.step, sent_ns(f))
    # the steps the world ran (a stalled world skips steps, realtime: those have no tick)
    steps = [k for k in range(sc.n_steps) if t0 <= k * dt_s < t1 and k in tick]
    out = {}
    for r in sc.robots:
        sent = {}
        for f in log.frames.get(keys.cmd(sc.bus.swarm, r.id), ()):
            if isinstance(f.msg, m.UnicycleCommand):
                sent.setdefault(f.msg.step, sent_ns(f))
        lat = [(sent[k] - tick[k]) / 1e6 for k in steps if k in sent and k in tick]
        out[r.id] = {"steps": len(steps), "missing": sum(1 for k in steps if k not in sent),
                     "late": sum(1 for v in lat if v > dt_s * 1e3),
                     "p99_ms": float(np.percentile(lat, 99)) if lat else float("nan")}
    return out


def verdict(mcap: Path, cut: tuple[float, float] | None, cut_ids: tuple[int, ...] = (3, 4)):
    from deploy.logread import load_log, run_from_log, bus_health
    from deploy.verdict import Series, evaluate

    log = load_log(mcap)
    run_ = run_from_log(log)
    series = Series.from_run(run_, bus_health(log))
    if cut is None:
        return evaluate(series, run_.scenario)
    return evaluate(series, run_.scenario, fault_spans=[cut], outages={r: [cut] for r in cut_ids})


def longest_gap_s(mcap: Path, rid: int, t0: float, t1: float) -> float:
    """The longest stretch of simulation time in [t0, t1) with no command of robot ``rid`` in the log
    (steps the world skipped, a realtime stall, count too: the robot was not heard either)."""
    from deploy.logread import load_run

    run = load_run(mcap)
    col = run.ids.index(rid)
    win = (run.t_s >= t0) & (run.t_s < t1)
    best = cur = 0
    for missing in np.isnan(run.commands[win, col, 0]):
        cur = cur + 1 if missing else 0
        best = max(best, cur)
    return best * run.scenario.clock.dt_s


def commands_again_after(mcap: Path, rids: tuple[int, ...], heal_s: float) -> dict[int, float | None]:
    """Per robot, simulation seconds from the heal to its first command in the log after it."""
    from deploy.logread import load_run

    run = load_run(mcap)
    out: dict[int, float | None] = {}
    for rid in rids:
        col = run.ids.index(rid)
        after = np.flatnonzero((run.t_s >= heal_s) & ~np.isnan(run.commands[:, col, 0]))
        out[rid] = round(float(run.t_s[after[0]] - heal_s), 2) if len(after) else None
    return out


def frames_lost(mcap: Path) -> int:
    """Frames missing from the log by MAVLink sequence numbers (deploy.logread.bus_health), all keys."""
    from deploy.logread import bus_health, load_log

    return int(bus_health(load_log(mcap))["lost"])


def wall_gap_s(mcap: Path, rid: int, from_unix_s: float) -> float:
    """The longest wall-clock stretch between two commands of robot ``rid`` sent after
    ``from_unix_s`` - 1 s (their signing timestamps; the hosts share this machine's clock). In
    lockstep simulation time waits with the world, so a stall shows here, not in steps."""
    from deploy.logread import load_log, sent_ns
    from protocol import keys
    from protocol import messages as m

    log = load_log(mcap)
    sw = log.scenario().bus.swarm
    t0 = (from_unix_s - 1.0) * 1e9
    ts = sorted(t for t in (sent_ns(f) for f in log.frames.get(keys.cmd(sw, rid), ())
                            if isinstance(f.msg, m.UnicycleCommand)) if t >= t0)
    return round(max((b - a for a, b in zip(ts, ts[1:])), default=0) / 1e9, 2)
