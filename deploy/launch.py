"""The main job: one OS process per robot, plus the world, a Zenoh router and the bus recorder.

    python -m deploy.launch [--scenario NAME|FILE] [--out DIR] [--duration S] [--seed N] [--clock MODE]

On one machine nothing else is needed: the launcher starts a Zenoh router (a Python process), the
recorder, the world and every robot as separate processes (Zenoh peers that the router introduces
and that then link directly; ``--zenoh-mode client`` for a star through the router), shows the
world's progress, and at the end writes to DIR:

    bus.mcap        every frame the bus carried (plus decoded JSON views, liveliness, status)
    metrics.json    the run's figures (same keys as the in-process reproduction, plus bus figures)
    *.png           the report's figures
    logs/*.log      each process's log
    swarm.key       the run's MAVLink signing key (generated)

Exit code 0 only if every process exited cleanly, the report was written and the run passed its
verdict (the scenario's ``[expect]``, printed at the end; docs/verdict.md); 1 otherwise, naming the
failed checks of a failed verdict; 2 for bad arguments or scenario; 130 on Ctrl-C. Ctrl-C stops every
child and still leaves a readable log. A child that dies is named, with its exit code and the last
lines of its log.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol import keys
from protocol.bus import Bus
from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config
from protocol.mavlink import Codec
from protocol.messages import AgentStatus, Heartbeat
from protocol.scenario import Scenario, ScenarioError, load, to_dict
from protocol.signing import generate_key, load_key, save_key

log = logging.getLogger("launch")

__all__ = ["main", "Child", "Launcher"]


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    essential: bool = True
    nice: int = 0
    returncode: int | None = None
    _fh: object = field(default=None, repr=False)

    def start(self, cwd: Path) -> None:
        self._fh = open(self.log_path, "wb")
        incr = self.nice
        self.proc = subprocess.Popen(self.argv, stdout=self._fh, stderr=subprocess.STDOUT, cwd=cwd,
                                     stdin=subprocess.DEVNULL, preexec_fn=(lambda: os.nice(incr)) if incr else None)

    def poll(self) -> int | None:
        if self.proc is None:
            return None
        rc = self.proc.poll()
        if rc is not None and self.returncode is None:
            self.returncode = rc
            self._fh.close()
        return rc

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        if self.proc is None:
            return None
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        return self.poll()

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join("    " + line for line in lines[-n:])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.launch", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="paper_2lm",
                   help="shipped scenario name or TOML file (default paper_2lm; see deploy/scenarios/)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-<time>)")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration (s)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="override the scenario's clock mode")
    p.add_argument("--zenoh-mode", choices=("client", "peer"), default="peer",
                   help="world, robots and recorder as Zenoh peers that link to each other directly (default; "
                        "the router only introduces them), or as clients of the router (a star: every frame "
                        "crosses the router, as between hosts that only reach each other through routers; "
                        "slower: docs/processes.md)")
    p.add_argument("--recorder-nice", type=int, default=None, metavar="N",
                   help="run the recorder N nice levels lower, so that a robot or the world that wakes always "
                        "gets a core first; the recorder's frames wait in Zenoh's ring (131,072 frames; an "
                        "overflow shows as lost frames) until a core is idle. Default: 19 in lockstep (the "
                        "run is faster; the recorder lags behind it, and a killed recorder loses that lag on "
                        "top of its last flush period; the world holds its clock while the log is more than "
                        "500 steps behind, so the ring never overflows), 10 with the realtime clock (the "
                        "machine idles between ticks, so the recorder keeps up and the robots' tick-to-command "
                        "latency drops). Figures: docs/processes.md")
    p.add_argument("--no-signing", action="store_true", help="unsigned frames (debugging only)")
    p.add_argument("--no-report", action="store_true", help="skip the report, and so the verdict, at the end")
    p.add_argument("--timeout", type=float, metavar="S", help="wall-clock limit for the run (default: generous)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="log level of every process (default INFO)")
    return p


def _die(msg: str, code: int = 2) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return code


def _wait_port(endpoint: str, timeout_s: float) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


class Launcher:
    def __init__(self, args: argparse.Namespace, sc: Scenario, out: Path) -> None:
        self.args = args
        self.sc = sc
        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self.py = sys.executable
        self.endpoint = free_tcp_endpoint()
        self.key_path = out / "swarm.key"
        self.max_rss: dict[str, int] = {}

    # ---- argv --------------------------------------------------------------------------------
    def _bus_args(self, mode: str) -> list[str]:
        a = ["--connect", self.endpoint, "--mode", mode, "--exit-with-parent", "--log-level", self.args.log_level]
        if mode == "peer":
            a += ["--listen", "tcp/127.0.0.1:0"]
        a += ["--no-signing"] if self.args.no_signing else ["--key-file", str(self.key_path)]
        return a

    def _world_argv(self) -> list[str]:
        a = [self.py, "-m", "world", "--scenario", str(self.args.scenario_path), "--wait-for", str(keys.RECORDER_ID),
             "--summary", str(self.out / "world_summary.json")]
        if self.args.duration is not None:
            a += ["--duration", repr(self.args.duration)]
        if self.args.seed is not None:
            a += ["--seed", str(self.args.seed)]
        if self.args.clock:
            a += ["--clock", self.args.clock]
        return a + self._bus_args(self.args.zenoh_mode)

    def _recorder_nice(self) -> int:
        if self.args.recorder_nice is not None:
            return max(0, self.args.recorder_nice)
        return 10 if self.sc.clock.mode == "realtime" else 19

    def plan(self) -> None:
        mode = self.args.zenoh_mode
        L = self.logs
        self.children.append(Child("router", [self.py, "-m", "deploy.router", "--listen", self.endpoint,
                                              "--exit-with-parent", "--log-level", self.args.log_level],
                                   L / "router.log"))
        self.children.append(Child("recorder", [self.py, "-m", "deploy.record", "--out", str(self.out / "bus.mcap"),
                                                "--swarm", self.sc.bus.swarm] + self._bus_args(mode),
                                   L / "recorder.log", nice=self._recorder_nice()))
        self.children.append(Child("world", self._world_argv(), L / "world.log"))
        for r in self.sc.robots:
            mod = "agents.leader" if r.role == "leader" else "agents.follower"
            name = f"{'leader' if r.role == 'leader' else 'follower'}{r.id}"
            self.children.append(Child(name, [self.py, "-m", mod, "--id", str(r.id), "--swarm", self.sc.bus.swarm]
                                       + self._bus_args(mode), L / f"{name}.log"))

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    # ---- run ---------------------------------------------------------------------------------
    def run(self) -> int:
        if not self.args.no_signing:
            self.key_path.unlink(missing_ok=True)  # a new run into the same --out gets a new key
            save_key(self.key_path, generate_key())
        self.plan()
        (self.out / "scenario.json").write_text(json.dumps(to_dict(self.sc), indent=1))
        t0 = time.monotonic()
        router = self.child("router")
        router.start(self.out)
        if not _wait_port(self.endpoint, 20.0):
            self._report_death(router, "did not open its port")
            self.stop_all()
            return 1
        for c in self.children[1:]:
            c.start(self.out)
        log.info("started %s; router at %s; output in %s", ", ".join(c.name for c in self.children),
                 self.endpoint, self.out)
        rc = self.supervise(t0)
        self.finish_recorder()
        wall = time.monotonic() - t0
        self.stop_all()
        if rc == 0 and any(c.returncode != 0 for c in self.children):
            bad = {c.name: c.returncode for c in self.children if c.returncode != 0}
            log.error("processes did not stop cleanly: %s", bad)
            rc = 1
        if rc == 0 and not self.args.no_report:
            rc = self.report(wall)
        return rc

    def supervise(self, t0: float) -> int:
        sc = self.sc
        n = sc.n_steps
        limit = self.args.timeout or (60.0 + 30.0 * sc.clock.duration_s)
        bar = None
        if not self.args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=n, unit="step", desc=f"{sc.name} ({sc.clock.mode})", file=sys.stderr,
                       dynamic_ncols=True, mininterval=0.2)
        key = None if self.args.no_signing else load_key(self.key_path)
        codec = Codec(keys.LAUNCHER_ID, 1, key)
        cfg = make_config(mode="client", connect=[self.endpoint])
        try:
            with Bus.open(codec, cfg) as bus:
                # Progress from the world's AGENT_STATUS (1 Hz, last_step), not from its ticks: a
                # subscriber of every tick is one more sample per step through the router, decoded
                # and verified here, on a machine whose cores the run itself needs.
                status = bus.subscribe(keys.status(sc.bus.swarm, keys.WORLD_ID), maxlen=64, types=(AgentStatus,))
                bus.start_heartbeat(keys.heartbeat(sc.bus.swarm, keys.LAUNCHER_ID), lambda: Heartbeat.ground())
                done_steps = 0
                world = self.child("world")
                last_rss = 0.0
                while True:
                    if time.monotonic() - last_rss > 1.0:
                        self._sample_rss()
                        last_rss = time.monotonic()
                    for rx in status.drain():
                        done = min(n, rx.msg.last_step + 1)
                        if bar is not None and done > done_steps:
                            bar.update(done - done_steps)
                            done_steps = done
                    for c in self.children:
                        if c is world or c.poll() is None:
                            continue
                        # A robot exits 0 only once it has seen the world's STOPPED status; anything
                        # else ending before the world is a failure.
                        if c.returncode != 0 or c.name in ("router", "recorder"):
                            self._report_death(c, f"exited with code {c.returncode} before the world finished")
                            return 1
                    if world.poll() is not None:
                        if world.returncode != 0:
                            self._report_death(world, f"exited with code {world.returncode}")
                            return 1
                        break
                    if time.monotonic() - t0 > limit:
                        log.error("run exceeded its wall-clock limit of %.0f s", limit)
                        return 1
                    time.sleep(0.05)
                # The world is done: robots stop on its STOPPED status.
                deadline = time.monotonic() + 15.0
                robots = [c for c in self.children if c.name not in ("router", "recorder", "world")]
                for c in robots:
                    rc = c.wait(max(0.1, deadline - time.monotonic()))
                    if rc is None:
                        log.error("%s did not stop after the world finished", c.name)
                        return 1
                    if rc != 0:
                        self._report_death(c, f"exited with code {rc}")
                        return 1
        finally:
            if bar is not None:
                bar.close()
        return 0

    def _sample_rss(self) -> None:
        import psutil

        for c in self.children:
            if c.proc is None or c.proc.poll() is not None:
                continue
            try:
                rss = psutil.Process(c.proc.pid).memory_info().rss
            except psutil.Error:
                continue
            self.max_rss[c.name] = max(self.max_rss.get(c.name, 0), rss)

    def _report_death(self, c: Child, what: str) -> None:
        log.error("%s %s; last lines of %s:\n%s", c.name, what, c.log_path, c.tail())

    def finish_recorder(self) -> None:
        rec = self.child("recorder")
        rec.signal(signal.SIGINT)
        if rec.wait(20.0) is None:
            log.error("recorder did not finish its file in 20 s: killing it (recover with "
                      "python -m deploy.record --recover)")
            rec.signal(signal.SIGKILL)
            rec.wait(5.0)

    def stop_all(self) -> None:
        live = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for c in reversed(live):
            c.signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for c in live:
            if c.wait(max(0.05, deadline - time.monotonic())) is None:
                c.signal(signal.SIGKILL)
                c.wait(2.0)
        for c in self.children:
            c.poll()

    def report(self, wall_s: float) -> int:
        from deploy.report import make_report

        mcap = self.out / "bus.mcap"
        try:
            metrics = make_report(mcap, self.out)
        except Exception as e:
            log.exception("report from %s failed: %s", mcap, e)
            return 1
        metrics["launch"] = {
            "wall_s": wall_s,
            "clock": self.sc.clock.mode,
            "zenoh_mode": self.args.zenoh_mode,
            "processes": {c.name: c.returncode for c in self.children},
            "speed_x_realtime_incl_startup": self.sc.clock.duration_s / wall_s if wall_s > 0 else math.inf,
            "max_rss_mb": {k: round(v / 2**20, 1) for k, v in self.max_rss.items()},
        }
        summary = self.out / "world_summary.json"
        if summary.exists():
            metrics["launch"]["world"] = json.loads(summary.read_text())
        (self.out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
        log.info("wrote %s", self.out / "metrics.json")
        from deploy.verdict import Verdict

        verdict = Verdict.from_dict(metrics["verdict"])
        print(verdict.format(), flush=True)
        if not verdict.passed:
            log.error("verdict failed: %s (limits: the scenario's [expect]; output in %s)",
                      ", ".join(verdict.failed), self.out)
            return 1
        return 0


def _sigterm_as_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s launch %(levelname)s %(message)s", datefmt="%H:%M:%S")
    try:
        sc = load(args.scenario).with_overrides(duration_s=args.duration, clock=args.clock, seed=args.seed)
    except ScenarioError as e:
        return _die(str(e))
    args.scenario_path = Path(args.scenario).resolve() if Path(args.scenario).is_file() else args.scenario
    out = Path(args.out) if args.out else Path("runs") / f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return _die(f"cannot create output directory {out}: {e}")
    out = out.resolve()
    launcher = Launcher(args, sc, out)
    try:
        rc = launcher.run()
    except KeyboardInterrupt:
        log.warning("interrupted: stopping every process")
        launcher.finish_recorder()
        launcher.stop_all()
        print(f"interrupted; the log so far is in {out / 'bus.mcap'}", file=sys.stderr)
        return 130
    if rc == 0:
        print(f"done: {out}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
