"""Benchmark: the swarm at scale, one OS process per robot, on this machine.

    .venv/bin/python benchmarks/bench_scale.py [--n 4,8,16,32,64] [--duration 5] [--reps 1]

For each N, an echelon of N robots (``python -m deploy.scenarios make echelon --n N``) runs through
the launcher (router, recorder, world, N robots as Zenoh peers; --no-report):

- realtime, 100 Hz: late-tick fraction, stale commands (of N x steps), tick-to-command latency
  p50/p99 (from the world's --summary), CPU per robot per step (user + system, sampled from /proc
  over the world's stepping only, start-up excluded; median over robots), the world's and the
  recorder's CPU per step, and max RSS per process (median robot, world, recorder);
- with ``--estimate-every 1,10``: each N once with every estimate and once with every 10th
  (bus.estimate_every_steps), interleaved: what the estimates cost;
- with ``--variant NAME="LAUNCHER ARGS"`` (repeatable): each N is run once per variant, the
  variants interleaved, the launcher given those extra arguments (e.g. ``--variant base=""
  --variant client="--zenoh-mode client"``): an A/B of a launcher option on one machine phase;
- lockstep: the world's stepping speed (x real time) against the in-process run of the same
  scenario (deploy.sim.run_in_process, the same cores in one loop, no bus) timed in the same
  benchmark run, right before it: the ratio launcher / in-process.

Prints one table row per N (and per rep); docs/scale.md keeps the results. The machine has 2 cores
shared with others: quote the ratio, and compare rows measured in one run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _role(cmdline: list[str]) -> str | None:
    s = " ".join(cmdline)
    for mod, role in (("agents.follower", "robot"), ("agents.leader", "robot"), ("-m world", "world"),
                      ("deploy.record", "recorder"), ("deploy.router", "router")):
        if mod in s:
            return role
    return None


class Sampler(threading.Thread):
    """Samples CPU times and RSS of every descendant of ``pid`` every ``period`` s."""

    def __init__(self, pid: int, period: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.root = psutil.Process(pid)
        self.period = period
        self.samples: list[tuple[float, dict[int, tuple[str, float]]]] = []  # (t, {pid: (role, cpu_s)})
        self.rss: dict[int, tuple[str, int]] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            now = time.monotonic()
            snap: dict[int, tuple[str, float]] = {}
            try:
                kids = self.root.children(recursive=True)
            except psutil.Error:
                break
            for p in kids:
                try:
                    role = _role(p.cmdline())
                    if role is None:
                        continue
                    ct = p.cpu_times()
                    snap[p.pid] = (role, ct.user + ct.system)
                    rss = p.memory_info().rss
                    if rss > self.rss.get(p.pid, (role, 0))[1]:
                        self.rss[p.pid] = (role, rss)
                except psutil.Error:
                    continue
            self.samples.append((now, snap))
            self.stop.wait(self.period)

    def cpu_between(self, t0: float, t1: float) -> dict[int, tuple[str, float]]:
        """CPU seconds per process between the samples nearest t0 and t1."""
        def nearest(t: float) -> dict[int, tuple[str, float]]:
            return min(self.samples, key=lambda s: abs(s[0] - t))[1]
        a, b = nearest(t0), nearest(t1)
        return {pid: (b[pid][0], b[pid][1] - a[pid][1]) for pid in b if pid in a}


def make_scenario(n: int, duration: float, out: Path, est_every: int = 1) -> Path:
    path = out / f"echelon_{n}_e{est_every}.toml"
    subprocess.run([PY, "-m", "deploy.scenarios", "make", "echelon", "--n", str(n), "--duration", str(duration),
                    "--estimate-every", str(est_every), "--out", str(path)], cwd=ROOT, check=True, capture_output=True)
    return path


def launch(scenario: Path, clock: str, out: Path, extra: list[str] = ()) -> tuple[dict, Sampler, float]:
    """One launcher run; returns the world's summary, the sampler and when the world finished."""
    cmd = [PY, "-m", "deploy.launch", "--scenario", str(scenario), "--clock", clock, "--out", str(out),
           "--no-report", "--quiet", "--log-level", "WARNING", *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    s = Sampler(proc.pid)
    s.start()
    world_done = None
    while proc.poll() is None:
        if world_done is None and (out / "world_summary.json").exists():
            world_done = time.monotonic()
        time.sleep(0.05)
    s.stop.set()
    s.join()
    if proc.returncode != 0:
        raise RuntimeError(f"launcher exited {proc.returncode}: {proc.stderr.read()[-2000:]}")
    summary = json.loads((out / "world_summary.json").read_text())
    return summary, s, world_done if world_done is not None else time.monotonic()


def in_process_speed(scenario: Path) -> float:
    """Simulated seconds per wall second of deploy.sim.run_in_process on the same scenario."""
    code = ("import sys, time; from protocol.scenario import load; from deploy.sim import run_in_process; "
            "sc = load(sys.argv[1]); t = time.perf_counter(); run_in_process(sc); "
            "print(sc.clock.duration_s / (time.perf_counter() - t))")
    r = subprocess.run([PY, "-c", code, str(scenario)], cwd=ROOT, check=True, capture_output=True, text=True)
    return float(r.stdout.strip().splitlines()[-1])


def row(n: int, duration: float, tmp: Path, rep: int, est_every: int = 1, lockstep: bool = True,
        variant: tuple[str, list[str]] = ("", [])) -> dict:
    sc = make_scenario(n, duration, tmp, est_every)
    summ, s, done = launch(sc, "realtime", tmp / f"rt_{n}_{est_every}_{rep}_{variant[0]}", variant[1])
    steps = summ["steps"]
    # the world's stepping, less its last 0.3 s (the robots exit as soon as it stops); per step of it
    span = max(summ["wall_s"] - 0.3, 0.1)
    cpu = s.cpu_between(done - summ["wall_s"], done - 0.3)
    robots = [c for r, c in cpu.values() if r == "robot"]
    world = [c for r, c in cpu.values() if r == "world"]
    rec = [c for r, c in cpu.values() if r == "recorder"]
    rss = {}
    for role in ("robot", "world", "recorder"):
        v = [b for r, b in s.rss.values() if r == role]
        rss[role] = statistics.median(v) / 2**20 if v else float("nan")
    if lockstep:
        ip = in_process_speed(sc)
        ls, _, _ = launch(sc, "lockstep", tmp / f"ls_{n}_{est_every}_{rep}_{variant[0]}", variant[1])
    else:
        ip, ls = float("nan"), {"speed_x_realtime": float("nan")}
    lat = summ["latency_tick_to_cmd_us"]
    return dict(variant=variant[0], n=n, k=est_every, rep=rep, steps=steps, late=summ["late_tick_fraction"], stale=summ["stale_commands"],
                cmds=n * steps, p50_ms=lat["p50"] / 1e3, p99_ms=lat["p99"] / 1e3,
                cpu_robot_us=statistics.median(robots) / (span / summ["dt_s"]) * 1e6 if robots else float("nan"),
                cpu_world_us=world[0] / (span / summ["dt_s"]) * 1e6 if world else float("nan"),
                cpu_rec_us=rec[0] / (span / summ["dt_s"]) * 1e6 if rec else float("nan"),
                rss_robot_mb=rss["robot"], rss_world_mb=rss["world"], rss_rec_mb=rss["recorder"],
                lockstep_x=ls["speed_x_realtime"], inproc_x=ip, ratio=ls["speed_x_realtime"] / ip)


HEADER = ("| variant | N | est. every | late ticks | stale cmds | p50 ms | p99 ms | CPU/robot/step us | world us/step | recorder us/step "
          "| RSS robot / world / recorder MB | lockstep x | in-process x | ratio |")


def fmt(r: dict) -> str:
    return (f"| {r['variant']} | {r['n']} | {r['k']} | {100 * r['late']:.2f} % | {r['stale']} / {r['cmds']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} "
            f"| {r['cpu_robot_us']:.0f} | {r['cpu_world_us']:.0f} | {r['cpu_rec_us']:.0f} "
            f"| {r['rss_robot_mb']:.0f} / {r['rss_world_mb']:.0f} / {r['rss_rec_mb']:.0f} "
            f"| {r['lockstep_x']:.2f} | {r['inproc_x']:.2f} | {r['ratio']:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", default="4,8,16,32,64", help="robot counts, comma-separated (default 4,8,16,32,64)")
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run (default 5)")
    ap.add_argument("--reps", type=int, default=1, help="runs per N (default 1)")
    ap.add_argument("--estimate-every", default="1", metavar="K[,K]",
                    help="bus.estimate_every_steps of the runs; several (e.g. 1,10): each N is run with each, "
                         "interleaved (default 1)")
    ap.add_argument("--variant", action="append", default=[], metavar='NAME="ARGS"',
                    help="extra launcher arguments of a variant (repeatable); each N runs every variant, "
                         "interleaved (default: one variant, no extra arguments)")
    ap.add_argument("--no-lockstep", action="store_true", help="realtime only (no lockstep, no in-process run)")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    a = ap.parse_args()
    ns = [int(x) for x in a.n.split(",")]
    variants = []
    for v in a.variant or ["-="]:
        name, sep, args = v.partition("=")
        if not sep or not name:
            ap.error(f"--variant {v!r}: expected NAME=\"LAUNCHER ARGS\"")
        variants.append((name, shlex.split(args)))
    rows = []
    print(f"# {time.strftime('%Y-%m-%d %H:%M')}, load average {psutil.getloadavg()[0]:.1f}, {psutil.cpu_count()} cores")
    print(HEADER)
    print("|" + "---|" * 14)
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as d:
        for rep in range(a.reps):
            for n in ns:
                for k in [int(x) for x in a.estimate_every.split(",")]:
                    for v in variants:
                        r = row(n, a.duration, Path(d), rep, k, not a.no_lockstep, v)
                        rows.append(r)
                        print(fmt(r), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
