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
    swarm.key       the run's MAVLink signing key (generated, or derived from --passphrase; with
                    --key-file or the scenario's bus.key_file that file is used and none is written)

    faults_executed.json  with a fault plan: every event as executed (step, times), and those the
                    run did not reach

``--live [PORT]`` also starts ``python -m deploy.live``: the running swarm served to Foxglove on
ws://127.0.0.1:PORT (8765 by default; the 'live' extra, foxglove-sdk; docs/foxglove.md).

A fault plan (``--faults FILE``, or the scenario's own ``[[faults]]``; docs/faults.md) kills,
stops, restarts, clones or misconfigures processes at given simulation times; its link faults
are applied by the processes themselves. Each event is logged here and published as a
FAULT_EVENT, so bus.mcap and the report show it.

Exit code 0 only if every process exited as expected, the report was written and the run passed
its verdict (the scenario's ``[expect]``, printed at the end; docs/verdict.md); 1 otherwise
(naming the failed checks of a failed verdict, or the process that died); 2 for bad arguments,
scenario, fault plan or output paths (checked before anything starts); 130 on Ctrl-C. Ctrl-C stops
every child and still leaves a readable log; a second Ctrl-C kills them and exits at once. A child
that dies is named, with its exit code and the last lines of its log; it ends the run unless the
plan caused it or ``--keep-going`` is given. A dead router, recorder, live server or
ground-station bridge never ends the run: the robots and the world go on, and a cut log is
recovered into bus.mcap (the cut file kept as bus.cut.mcap).

``--gcs ENDPOINT`` starts the ground-station bridge (``python -m deploy.gcs``) as one more child:
MAVProxy or QGroundControl on ENDPOINT (e.g. udpout:127.0.0.1:14550) see every robot as a vehicle
and can hold or resume it (docs/gcs.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import signal
import sys
import time
from pathlib import Path

from deploy import mcap_io
from deploy.faultplan import FaultRunner, child_name, robot_child_name
from deploy.launch_args import KeyPolicy, build_parser as _build_parser, key_policy
from deploy.children import RUNNING, Child, arm_second_interrupt, check_output_dir, install_interrupts, wait_port
from deploy.priorities import fifo_priorities, recorder_nice, world_nice
from protocol import keys
from protocol.bus import Bus
from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config
from protocol.mavlink import Codec
from protocol.messages import AgentStatus, Heartbeat, Tick
from protocol.scenario import Scenario, ScenarioError, load, load_fault_plan, to_dict, to_toml
from protocol.signing import generate_key, load_key, save_key

log = logging.getLogger("launch")

__all__ = ["main", "Launcher"]

_SIDE = ("router", "recorder", "live", "gcs")
"""Children whose death never ends the run: the robots and the world go on without them."""


def build_parser() -> argparse.ArgumentParser:
    return _build_parser(__doc__)


def _die(msg: str, code: int = 2) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return code


class Launcher:
    def __init__(self, args: argparse.Namespace, sc: Scenario, out: Path, keys_: KeyPolicy | None = None) -> None:
        self.args = args
        self.keys = keys_ or KeyPolicy("unsigned" if args.no_signing else "random", "")
        self.unsigned = self.keys.kind == "unsigned"
        self.sc = sc
        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        # the followers' warm-restart estimates: of this run only (a rerun into --out starts cold)
        shutil.rmtree(out / "state", ignore_errors=True)
        (out / "state").mkdir()
        self.children: list[Child] = []
        self.py = sys.executable
        self.endpoint = free_tcp_endpoint()
        self.key_path = self.keys.path if self.keys.kind == "file" else out / "swarm.key"
        self.wrong_key_path = out / "wrong.key"  # a misconfigure fault's key: not the swarm's
        self.max_rss: dict[str, int] = {}
        self.faults: FaultRunner | None = None
        self.unplanned: list[str] = []  # children that died without the plan's doing
        self.alive_ids: set[int] = set()
        self._alive_sub = None
        self.log_note = ""

    # ---- argv --------------------------------------------------------------------------------
    def _bus_args(self, mode: str) -> list[str]:
        a = ["--connect", self.endpoint, "--mode", mode, "--exit-with-parent", "--log-level", self.args.log_level]
        if mode == "peer":
            a += ["--listen", "tcp/127.0.0.1:0"]
        a += ["--no-signing"] if self.unsigned else ["--key-file", str(self.key_path)]
        return a

    def _world_argv(self) -> list[str]:
        # The scenario as this launcher resolved it (overrides and fault plan included), written
        # as TOML: what the world serves is what every process, the log and the report see.
        a = [self.py, "-m", "world", "--scenario", str(self.out / "scenario.toml"), "--wait-for", str(keys.RECORDER_ID),
             "--summary", str(self.out / "world_summary.json")]
        return a + self._bus_args(self.args.zenoh_mode)

    def _world_nice(self) -> int:
        return world_nice(self.args.world_nice, self.sc.clock.mode)

    def _recorder_nice(self) -> int:
        return recorder_nice(self.args.recorder_nice, self.sc.clock.mode)

    def plan(self) -> None:
        mode = self.args.zenoh_mode
        fifo = fifo_priorities(getattr(self.args, "sched_fifo", False))
        L = self.logs
        self.children.append(Child("router", [self.py, "-m", "deploy.router", "--listen", self.endpoint,
                                              "--exit-with-parent", "--log-level", self.args.log_level],
                                   L / "router.log"))
        self.children.append(Child("recorder", [self.py, "-m", "deploy.record", "--out", str(self.out / "bus.mcap"),
                                                "--swarm", self.sc.bus.swarm] + self._bus_args(mode),
                                   L / "recorder.log", nice=self._recorder_nice(), sysid=keys.RECORDER_ID))
        if self.args.live is not None:
            self.children.append(Child("live", [self.py, "-m", "deploy.live", "--port", str(self.args.live),
                                                "--swarm", self.sc.bus.swarm, "--scenario", str(self.out / "scenario.toml")]
                                       + self._bus_args(mode), L / "live.log", essential=False))
        self.children.append(Child("world", self._world_argv(), L / "world.log", sysid=keys.WORLD_ID,
                                   nice=self._world_nice(), fifo=fifo.get("world", 0)))
        if getattr(self.args, "gcs", None):
            origin = ["--origin", self.args.gcs_origin] if self.args.gcs_origin else []
            argv = [self.py, "-m", "deploy.gcs", self.args.gcs, "--swarm", self.sc.bus.swarm] + origin
            self.children.append(Child("gcs", argv + self._bus_args(mode), L / "gcs.log", essential=False,
                                       nice=self._recorder_nice(), sysid=keys.GCS_ID))
        for r in self.sc.robots:
            mod = "agents.leader" if r.role == "leader" else "agents.follower"
            name = robot_child_name(self.sc, r.id)
            state = ["--state-file", str(self.out / "state" / f"{name}.state")] if r.role == "follower" else []
            self.children.append(Child(name, [self.py, "-m", mod, "--id", str(r.id), "--swarm", self.sc.bus.swarm]
                                       + state + self._bus_args(mode), L / f"{name}.log", sysid=r.id,
                                       fifo=fifo.get("robot", 0)))

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    # ---- the fault plan's hooks (deploy/faultplan.py) ----------------------------------------
    def _poll_alive(self) -> None:
        if self._alive_sub is None:
            return
        for ev in self._alive_sub.drain():
            if ev.sysid is not None:
                (self.alive_ids.add if ev.alive else self.alive_ids.discard)(ev.sysid)

    def _wait_token_gone(self, sysid: int, timeout_s: float = 3.0) -> None:
        """Wait until the liveliness token of ``sysid`` is gone: a process started again with that
        id before would see it and refuse to run beside it (exit 5)."""
        deadline = time.monotonic() + timeout_s
        self._poll_alive()
        while sysid in self.alive_ids and time.monotonic() < deadline:
            time.sleep(0.02)
            self._poll_alive()

    def signal(self, name: str, sig: int, planned: bool) -> None:
        c = self.child(name)
        c.planned_exit = c.planned_exit or planned
        c.faulted = sig == signal.SIGSTOP
        c.signal(sig)

    def kill(self, name: str, planned: bool, wait: bool = False) -> None:
        c = self.child(name)
        c.planned_exit = c.planned_exit or planned
        c.signal(signal.SIGCONT)  # a stopped process dies on SIGKILL too; this keeps its state clear
        c.signal(signal.SIGKILL)
        if wait:
            c.wait(5.0)
            if c.sysid:
                self._wait_token_gone(c.sysid)

    def start_again(self, name: str, wrong_key: bool) -> None:
        c = self.child(name)
        if c.proc is not None and c.proc.poll() is None:
            self.kill(name, planned=True, wait=True)
        c.poll()
        if c.sysid:
            self._wait_token_gone(c.sysid)
        argv = list(c.argv)
        if wrong_key:
            if not self.wrong_key_path.exists():
                save_key(self.wrong_key_path, generate_key())
            if "--key-file" in argv:
                argv[argv.index("--key-file") + 1] = str(self.wrong_key_path)
            else:  # an unsigned run: a key the others do not have
                argv = [a for a in argv if a != "--no-signing"] + ["--key-file", str(self.wrong_key_path)]
        c.start(self.out, argv)
        c.planned_exit = False
        c.faulted = wrong_key

    def clone(self, name: str) -> None:
        c = self.child(name)
        n = sum(1 for x in self.children if x.name.startswith(f"{name}.clone"))
        clone = Child(f"{name}.clone{n + 1}", list(c.argv), self.logs / f"{name}.clone{n + 1}.log", essential=False,
                      planned_exit=True, expect_rc=5)
        self.children.append(clone)
        clone.start(self.out)

    # ---- run ---------------------------------------------------------------------------------
    def run(self) -> int:
        if self.keys.kind in ("random", "passphrase"):
            self.key_path.unlink(missing_ok=True)  # a new run into the same --out gets a new key
            save_key(self.key_path, generate_key() if self.keys.kind == "random" else self.keys.key)
        if self.unsigned:
            log.warning("signing OFF (%s): frames are not authenticated", self.keys.why)
        elif self.keys.kind != "random":
            log.info("signing with the key of %s", self.keys.why)
        self.plan()
        (self.out / "scenario.json").write_text(json.dumps(to_dict(self.sc), indent=1))
        (self.out / "scenario.toml").write_text(to_toml(self.sc))
        t0 = time.monotonic()
        if not self.start_children():
            self.stop_all()
            return 1
        log.info("started %s; router at %s; output in %s", ", ".join(c.name for c in self.children),
                 self.endpoint, self.out)
        rc = self.supervise(t0)
        self.finish_recorder()
        wall = time.monotonic() - t0
        self.stop_all()
        self.write_faults_executed()
        bad = {c.name: c.returncode for c in self.children if not self._exited_as_expected(c)}
        if rc == 0 and bad:
            log.error("processes did not stop cleanly: %s", bad)
            rc = 1
        if rc == 0 and not self.args.no_report:
            rc = self.report(wall)
        if self.unplanned and not self.args.keep_going:
            # the run went on (a router or recorder) and was reported, but it is not a pass
            log.error("died during the run, not by the fault plan: %s", ", ".join(self.unplanned))
            rc = rc or 1
        return rc

    def start_children(self) -> bool:
        """The router first (False if it never opens its port), then every other child."""
        router = self.child("router")
        router.start(self.out)
        if not wait_port(self.endpoint, 20.0):
            self._report_death(router, "did not open its port")
            return False
        for c in self.children:
            if c is not router:
                c.start(self.out)
        return True

    def launcher_config(self):
        """The launcher's own Zenoh session (progress, the fault plan's events)."""
        if self.sc.faults and self.args.zenoh_mode == "peer":
            # With a plan, a peer that links to the world and the recorder directly: the plan goes
            # on (clock, events into the log) when it kills the router. Without one, a client of
            # the router, as measured in docs/processes.md.
            return make_config(mode="peer", connect=[self.endpoint], listen=["tcp/127.0.0.1:0"])
        return make_config(mode="client", connect=[self.endpoint])

    def _exited_as_expected(self, c: Child) -> bool:
        """Exit 0, or the plan's doing, or a death already named (self.unplanned)."""
        if c.name in self.unplanned:
            return True
        if c.expect_rc is not None:
            return c.returncode == c.expect_rc
        return c.returncode == 0 or c.planned_exit or c.faulted

    def write_faults_executed(self) -> None:
        if self.faults is None:
            return
        doc = {"executed": self.faults.executed, "not_reached": self.faults.not_reached(),
               "plan": [to_dict(f) for f in self.sc.faults]}
        (self.out / "faults_executed.json").write_text(json.dumps(doc, indent=1))

    def supervise(self, t0: float) -> int:
        sc = self.sc
        n = sc.n_steps
        limit = self.args.timeout or (60.0 + 30.0 * sc.clock.duration_s)
        bar = None
        if not self.args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=n, unit="step", desc=f"{sc.name} ({sc.clock.mode})", file=sys.stderr,
                       dynamic_ncols=True, mininterval=0.2)
        key = None if self.unsigned else load_key(self.key_path)
        codec = Codec(keys.LAUNCHER_ID, 1, key)
        cfg = self.launcher_config()
        try:
            with Bus.open(codec, cfg) as bus:
                # Progress from the world's AGENT_STATUS (1 Hz, last_step), not from its ticks: a
                # subscriber of every tick is one more sample per step through the router, decoded
                # and verified here, on a machine whose cores the run itself needs. A fault plan
                # needs the step it happens at, so it reads the ticks.
                status = bus.subscribe(keys.status(sc.bus.swarm, keys.WORLD_ID), maxlen=64, types=(AgentStatus,))
                ticks = None
                if sc.faults:
                    ticks = bus.inbox(keys.tick(sc.bus.swarm), maxlen=4096, types=(Tick,))
                    self._alive_sub = bus.watch_alive(keys.all_alive(sc.bus.swarm))
                    pub = bus.publisher(keys.fault(sc.bus.swarm))
                    self.faults = FaultRunner(sc, lambda f, rid: child_name(sc, f, rid), self, pub.put)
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
                    if ticks is not None:
                        for rx in ticks.drain():
                            self.faults.see(rx.msg.step, rx.msg.sim_time_s)
                        self._poll_alive()
                        self.faults.run_due()
                    rc = self._check_children(world)
                    if rc is not None:
                        return rc
                    if world.poll() is not None:
                        if world.returncode != 0 and not world.planned_exit:
                            self._report_death(world, f"exited with code {world.returncode}")
                            return 1
                        break
                    if time.monotonic() - t0 > limit:
                        log.error("run exceeded its wall-clock limit of %.0f s", limit)
                        return 1
                    if ticks is not None:
                        ticks.wait(0.02)  # wake on the next tick: the plan's events at their step
                    else:
                        time.sleep(0.05)
                return self._wait_robots(world)
        finally:
            if bar is not None:
                bar.close()

    def _check_children(self, world: Child) -> int | None:
        """A child that has exited since the last look: a fault of the run if the plan caused it,
        with --keep-going, or if it is the router or the recorder (the robots go on); else the
        run's end (1)."""
        for c in self.children:
            if c is world or c.returncode is not None or c.poll() is None:
                continue
            if c.expect_rc is not None:  # a clone
                if c.returncode == c.expect_rc:
                    log.warning("%s exited with code %d: refused, as it should be", c.name, c.returncode)
                else:
                    self._report_death(c, f"exited with code {c.returncode}, not {c.expect_rc}: a second process "
                                          "with a live robot's id was not refused")
                    self.unplanned.append(c.name)
                continue
            if c.planned_exit:
                log.warning("%s exited with code %d (the fault plan)", c.name, c.returncode)
                continue
            # A robot exits 0 only once it has seen the world's STOPPED status; anything else
            # ending before the world is a failure.
            if c.returncode == 0 and c.name not in _SIDE:
                continue
            self._report_death(c, f"exited with code {c.returncode} before the world finished")
            self.unplanned.append(c.name)
            if c.name in _SIDE:
                log.error("the run goes on without the %s%s", c.name,
                          " (the log is cut: recovered at the end)" if c.name == "recorder" else "")
                continue
            if not self.args.keep_going:
                return 1
        return None

    def _wait_robots(self, world: Child) -> int:
        """The world is done: robots stop on its STOPPED status. Those the plan stopped or
        misconfigured cannot see it: they are stopped here; a world the plan killed sent none."""
        robots = [c for c in self.children if c.name not in (*_SIDE, "world") and c.proc is not None]
        if world.planned_exit:
            # let the robots notice the world is gone and hold (their failsafe, and its log line)
            time.sleep(self.sc.failsafe.world_timeout_s + 0.5)
        for c in robots:
            if c.poll() is None and (c.faulted or c.expect_rc is not None or world.planned_exit):
                c.planned_exit = True
                c.signal(signal.SIGCONT)
                c.signal(signal.SIGTERM)
        deadline = time.monotonic() + 15.0
        for c in robots:
            rc = c.wait(max(0.1, deadline - time.monotonic()))
            if rc is None:
                log.error("%s did not stop after the world finished", c.name)
                return 1
            if not self._exited_as_expected(c) and c.name not in self.unplanned:
                self._report_death(c, f"exited with code {rc}")
                return 1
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
        if rec.proc is None:
            return
        if rec.proc.poll() is None:
            rec.signal(signal.SIGCONT)  # stopped by the plan: it must run to finish its file
            rec.signal(signal.SIGINT)
            if rec.wait(20.0) is None:
                log.error("recorder did not finish its file in 20 s: killing it")
                rec.signal(signal.SIGKILL)
                rec.wait(5.0)
            else:
                return
        if rec.poll() == 0:
            return  # it finished its file before it exited (SIGTERM, SIGINT): nothing to recover
        self.recover_log()

    def recover_log(self) -> None:
        """The recorder was killed: its file is cut. Rewrite it into a finished bus.mcap and keep
        the cut one as bus.cut.mcap; if that fails, say how to do it by hand."""
        mcap = self.out / "bus.mcap"
        cut = self.out / "bus.cut.mcap"
        if not mcap.exists():
            log.error("the recorder died before writing %s", mcap)
            return
        try:
            mcap.replace(cut)
            info = mcap_io.recover(cut, mcap)
        except Exception as e:
            if cut.exists() and not mcap.exists():
                cut.replace(mcap)
            log.error("the recorder was killed and its log %s is cut; recovering it failed (%s): try "
                      "python -m deploy.record --recover %s --out FIXED.mcap", mcap, e, mcap)
            return
        self.log_note = f"recovered from the cut log {cut.name}"
        log.warning("the recorder was killed: recovered %d messages of the cut log into %s (the cut file is %s; "
                    "the same as python -m deploy.record --recover)", info["messages"], mcap, cut)

    def stop_all(self) -> None:
        live = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for c in reversed(live):
            c.signal(signal.SIGCONT)  # a process the plan stopped only handles SIGTERM once continued
            c.signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for c in live:
            if c.wait(max(0.05, deadline - time.monotonic())) is None:
                c.signal(signal.SIGKILL)
                c.wait(2.0)
        for c in self.children:
            c.poll()

    def kill_all(self) -> None:
        """A second Ctrl-C: no more waiting."""
        for c in self.children:
            c.signal(signal.SIGCONT)
            c.signal(signal.SIGKILL)

    judge_detected_outages = False
    """The verdict judges the outages the world detected outside the fault plan as faults (a run
    across several hosts, whose links can fail: deploy/launch_hosts.py sets it; docs/hosts.md)."""

    def report(self, wall_s: float) -> int:
        from deploy.report import make_report

        mcap = self.out / "bus.mcap"
        try:
            # the launcher's own list of fault events: complete even when the recorder was cut
            metrics = make_report(mcap, self.out, self.faults.executed if self.faults is not None else None,
                                  judge_detected=self.judge_detected_outages)
        except Exception as e:
            log.exception("report from %s failed: %s", mcap, e)
            return 1
        metrics["launch"] = {
            "wall_s": wall_s,
            "clock": self.sc.clock.mode,
            "zenoh_mode": self.args.zenoh_mode,
            "processes": {c.name: c.returncode for c in self.children},
            "unplanned_deaths": list(self.unplanned),
            "speed_x_realtime_incl_startup": self.sc.clock.duration_s / wall_s if wall_s > 0 else math.inf,
            "max_rss_mb": {k: round(v / 2**20, 1) for k, v in self.max_rss.items()},
        }
        if self.log_note:
            metrics["launch"]["log"] = self.log_note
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    install_interrupts()
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s launch %(levelname)s %(message)s", datefmt="%H:%M:%S")
    if args.inventory or args.host or args.print_commands:
        from deploy.launch_hosts import main_inventory  # several hosts from one inventory: docs/hosts.md

        return main_inventory(args, RUNNING)
    args.scenario = args.scenario or "paper_2lm"
    args.zenoh_mode = args.zenoh_mode or "peer"
    try:
        sc = load(args.scenario)
        if args.faults:
            sc = sc.with_faults(load_fault_plan(args.faults), args.faults)
        sc = sc.with_overrides(duration_s=args.duration, clock=args.clock, seed=args.seed)
    except ScenarioError as e:
        return _die(str(e))
    if args.live is not None:
        if not 0 < args.live <= 65535:
            return _die(f"--live: PORT must be 1..65535, got {args.live}")
        try:
            import foxglove  # noqa: F401  (the live server's own process imports it again)
        except ImportError:
            return _die("--live: foxglove-sdk is not installed: pip install -e '.[live]' (the 'live' extra)")
    late = [i for i, f in enumerate(sc.faults) if f.at_s >= sc.clock.duration_s]
    if late:
        log.warning("fault plan: entries %s start at or after the run's end (%.2f s): never executed", late,
                    sc.clock.duration_s)
    out = Path(args.out) if args.out else Path("runs") / f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    problem = check_output_dir(out)
    if problem:
        return _die(problem)
    out = out.resolve()
    policy = key_policy(args, sc)
    if isinstance(policy, str):
        return _die(policy)
    if args.gcs:
        from deploy.gcs_core import parse_endpoint, parse_origin

        try:
            parse_endpoint(args.gcs)
            if args.gcs_origin is not None:
                parse_origin(args.gcs_origin)
        except ValueError as e:
            return _die(f"--gcs: {e}")
    elif args.gcs_origin is not None:
        return _die("--gcs-origin needs --gcs ENDPOINT")
    launcher = Launcher(args, sc, out, policy)
    RUNNING[0] = launcher
    try:
        rc = launcher.run()
    except KeyboardInterrupt:
        arm_second_interrupt()  # also if the first came in another way
        log.warning("interrupted: stopping every process (Ctrl-C again to kill them at once)")
        launcher.finish_recorder()
        launcher.stop_all()
        launcher.write_faults_executed()
        print(f"interrupted; the log so far is in {out / 'bus.mcap'}", file=sys.stderr)
        return 130
    if rc == 0:
        print(f"done: {out}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
