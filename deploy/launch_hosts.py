"""The launcher on one host of several: ``python -m deploy.launch --inventory FILE --host NAME``.

The inventory (deploy/inventory.py) says what runs where; this runs one host's share:

* on the world's host, :class:`WorldHostLauncher`: the launcher of one machine (deploy/launch.py:
  recorder, world, progress, the report and the verdict at the end) with this host's router and
  robots only, every process connected as the inventory's topology says;
* on any other host, :class:`HostRunner`: its router and its robots, until the robots have
  seen the world stop (they exit 0 on its STOPPED status) or one dies.

Hosts start in any order: a router connects to the others' for ever, robots wait for the world's
scenario and the world for every robot (``start_timeout_s`` of the inventory), and processes of a
host without a router of its own start once a router they connect to answers.
``--print-commands`` prints the same plan as plain commands or systemd units.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import time
from pathlib import Path

from deploy import inventory as inv_mod
from deploy.priorities import FIFO_ROBOT, FIFO_WORLD, fifo_priorities
from deploy.children import Child, check_output_dir, wait_port
from deploy.inventory import HostPlan, Inventory, InventoryError
from deploy.launch_args import KeyPolicy, key_policy
from protocol import keys
from protocol.scenario import Scenario, ScenarioError, load, load_fault_plan
from protocol.transport.zenoh_transport import make_config

log = logging.getLogger("launch")

__all__ = ["main_inventory", "HostRunner", "experiment"]


def _die(msg: str, code: int = 2) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return code


def experiment(inv: Inventory, faults: str | None = None) -> Scenario:
    """The inventory's scenario with its overrides (and a fault plan): the same on every host."""
    sc = load(inv.scenario)
    if faults:
        sc = sc.with_faults(load_fault_plan(faults), faults)
    sc = sc.with_overrides(duration_s=inv.duration_s, clock=inv.clock, seed=inv.seed)
    if inv.swarm:
        sc = sc.replace(bus=dataclasses.replace(sc.bus, swarm=inv.swarm))
    return sc


def _key_args(policy: KeyPolicy, out: Path) -> list[str]:
    if policy.kind == "unsigned":
        return ["--no-signing"]
    return ["--key-file", str(policy.path if policy.kind == "file" else out / "swarm.key")]


def _policy(args: argparse.Namespace, inv: Inventory, sc: Scenario) -> KeyPolicy | str:
    """The run's signing: [security]'s key, --key-file/--passphrase/--no-signing, or the
    inventory's key_file (the same on every host: a random key per host would be no swarm)."""
    if inv.tls:
        if args.key_file or args.passphrase or args.no_signing:
            return "[security] brings the swarm's key (its hosts/<name>/swarm.key): drop --key-file/--passphrase/--no-signing"
        return KeyPolicy("file", "[security]", inv.security_dir / "hosts" / inv.world_host.name / "swarm.key")
    if not (args.key_file or args.passphrase or args.no_signing):
        if inv.key_file is None:
            return ("no signing key: set key_file in the inventory (the same file on every host) or give every "
                    "host the same --passphrase")
        if not inv.key_file.is_file():
            return (f"signing key file not found: {inv.key_file} (the inventory's key_file: make it once with python -c "
                    f"\"from protocol.signing import save_key, generate_key; save_key('{inv.key_file}', generate_key())\" "
                    "and copy it to every host)")
        args.key_file = str(inv.key_file)
    return key_policy(args, sc)


def _children(plan: HostPlan, out: Path, log_level: str, nice: dict[str, int],
              fifo: dict[str, int] | None = None) -> list[Child]:
    """The host's processes; ``nice``: nice increments by process name (recorder, world);
    ``fifo``: SCHED_FIFO priorities by role ("world", "robot": deploy.priorities.fifo_priorities)."""
    fifo = fifo or {}
    logs = out / "logs"
    kids = []
    for c in plan.commands:
        argv = c.argv(sys.executable) + ["--exit-with-parent", "--log-level", log_level]
        kids.append(Child(c.name, argv, logs / f"{c.name}.log", sysid=c.sysid,
                          nice=nice.get(c.name, 0),
                          fifo=fifo.get("world" if c.name == "world" else "robot" if c.module.startswith("agents.") else "", 0),
                          essential=c.name not in ("router", "recorder")))
    return kids


def _wait_router(plan: HostPlan, timeout_s: float) -> bool:
    """A host without a router: wait until one of the routers it connects to answers (the others'
    hosts may start later); its clients would give up after their 10 s connect retry."""
    deadline = time.monotonic() + timeout_s
    told = False
    while time.monotonic() < deadline:
        for ep in plan.connect:
            if wait_port(ep, 0.3):
                return True
        if not told:
            log.info("waiting for a router at %s (up to %.0f s)", ", ".join(plan.connect), timeout_s)
            told = True
    return False


def _make_world_launcher(args: argparse.Namespace, inv: Inventory, sc: Scenario, out: Path, policy: KeyPolicy,
                         plan_of) -> "object":
    from deploy.launch import Launcher

    class _WorldHost(Launcher):
        # robots on other hosts: a link between hosts can fail, and the world detects it (its
        # failsafe events); the verdict judges such an outage as a fault, not as lost robots
        judge_detected_outages = any(h.robots() for h in inv.hosts if h.name != inv.world_host.name)

        def plan(self) -> None:
            self.host_plan = plan_of(_key_args(self.keys, self.out), str(self.out / "scenario.toml"))
            if self.host_plan.router_endpoint:
                self.endpoint = self.host_plan.router_endpoint
            self.children = _children(self.host_plan, self.out, self.args.log_level,
                                      {"recorder": self._recorder_nice(), "world": self._world_nice()},
                                      fifo_priorities(getattr(self.args, "sched_fifo", False)))

        def start_children(self) -> bool:
            hp = self.host_plan
            names = [c.name for c in self.children]
            if "router" in names:
                router = self.child("router")
                router.start(self.out)
                if not wait_port(hp.host.tcp(), 20.0):
                    self._report_death(router, "did not open its port")
                    return False
            elif not _wait_router(hp, inv.start_timeout_s):
                log.error("no router answered at %s within %.0f s", ", ".join(hp.connect), inv.start_timeout_s)
                return False
            for c in self.children:
                if c.name != "router":
                    c.start(self.out)
            log.info("host %s (%s): %s; topology %s", hp.host.name, hp.host.address,
                     ", ".join(c.name for c in self.children), inv.topology())
            return True

        def launcher_config(self):
            hp = self.host_plan
            if hp.launcher_config is not None:
                return make_config(config_file=hp.launcher_config)
            return make_config(mode="client", connect=list(hp.connect))

    return _WorldHost(args, sc, out, policy)


class HostRunner:
    """A host without the world: its router and robots, until the robots are done."""

    def __init__(self, args: argparse.Namespace, inv: Inventory, sc: Scenario, out: Path, plan: HostPlan) -> None:
        self.args, self.inv, self.sc, self.out, self.plan = args, inv, sc, out, plan
        self.children = _children(plan, out, args.log_level, {}, fifo_priorities(getattr(args, "sched_fifo", False)))

    def _report(self, c: Child, what: str) -> None:
        log.error("%s %s; last lines of %s:\n%s", c.name, what, c.log_path, c.tail())

    def run(self) -> int:
        (self.out / "state").mkdir(parents=True, exist_ok=True)
        names = [c.name for c in self.children]
        hp = self.plan
        if "router" in names:
            router = self.children[names.index("router")]
            router.start(self.out)
            if not wait_port(hp.host.tcp(), 20.0):
                self._report(router, "did not open its port")
                self.stop_all()
                return 1
        elif not _wait_router(hp, self.inv.start_timeout_s):
            log.error("no router answered at %s within %.0f s", ", ".join(hp.connect), self.inv.start_timeout_s)
            return 1
        robots = [c for c in self.children if c.name != "router"]
        for c in robots:
            c.start(self.out)
        log.info("host %s (%s): %s; topology %s; waiting for the world on host %s", hp.host.name, hp.host.address,
                 ", ".join(names) or "nothing", self.inv.topology(), self.inv.world_host.name)
        if not robots:
            log.info("a relay host: its router runs until stopped (Ctrl-C)")
        limit = self.args.timeout or (self.inv.start_timeout_s + 60.0 + 30.0 * self.sc.clock.duration_s)
        t0 = time.monotonic()
        rc = 0
        while robots:
            done = True
            for c in self.children:
                if c.returncode is not None or c.poll() is None:
                    done = done and (c.name == "router" or c.returncode is not None)
                    continue
                if c.name == "router":
                    self._report(c, f"exited with code {c.returncode}: this host's robots are cut off")
                elif c.returncode != 0:
                    self._report(c, f"exited with code {c.returncode}")
                    rc = 1
            if rc or done:
                break
            if time.monotonic() - t0 > limit:
                log.error("host %s: run exceeded its wall-clock limit of %.0f s", hp.host.name, limit)
                rc = 1
                break
            time.sleep(0.1)
        if not robots:
            while True:
                time.sleep(3600)
        self.stop_all()
        if rc == 0:
            log.info("host %s: every robot saw the world stop; logs in %s", hp.host.name, self.out / "logs")
        return rc

    def stop_all(self) -> None:
        live = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for c in reversed(live):
            c.signal(signal.SIGCONT)
            c.signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for c in live:
            if c.wait(max(0.05, deadline - time.monotonic())) is None:
                c.signal(signal.SIGKILL)
                c.wait(2.0)

    def kill_all(self) -> None:
        for c in self.children:
            c.signal(signal.SIGCONT)
            c.signal(signal.SIGKILL)


def main_inventory(args: argparse.Namespace, current: list) -> int:
    """deploy.launch with --inventory: print the plan, or run this host's share."""
    if not args.inventory:
        return _die("--host and --print-commands need --inventory FILE")
    given = [f for f, v in (("--scenario", args.scenario), ("--duration", args.duration), ("--clock", args.clock),
                            ("--seed", args.seed), ("--zenoh-mode", args.zenoh_mode)) if v is not None]
    if given:
        return _die(f"{', '.join(given)} with --inventory: set it in the inventory, so that every host runs the "
                    "same experiment")
    try:
        inv = inv_mod.load(args.inventory)
        sc = experiment(inv, args.faults)
        inv_mod.check_scenario(inv, sc)
        inv_mod.check_security(inv)
    except (InventoryError, ScenarioError) as e:
        return _die(str(e))
    args.scenario, args.zenoh_mode = inv.scenario, inv.zenoh_mode
    hosts = [h.name for h in inv.hosts]
    if args.host is not None and args.host not in hosts:
        return _die(f"--host {args.host}: not in {inv.path} (hosts: {', '.join(hosts)})")
    if sc.faults:
        world = inv.world_host
        for i, f in enumerate(sc.faults):
            if f.is_link:
                continue
            on = [inv.where("world"), inv.where("recorder") or world] if f.target in ("world", "recorder") else \
                [inv.where(f"robot-{r}") for r in f.robot_ids(sc)] if f.target_kind() == "robot" else [world]
            if any(h is None or h.name != world.name for h in on):
                return _die(f"fault plan entry {i} ({f.action} {f.target}) acts on a process of another host than the "
                            f"world's ({world.name}): only link faults and the world host's processes can be faulted")
    policy = _policy(args, inv, sc)
    if isinstance(policy, str):
        return _die(policy)

    def out_of(name: str, stamp: bool) -> Path:
        if args.out:
            return Path(args.out)
        base = inv.out or Path("runs")
        return base / (f"{inv.path.stem}-{name}" + (time.strftime("-%Y%m%d-%H%M%S") if stamp else ""))

    if args.print_commands:
        plans = []
        try:
            for name in ([args.host] if args.host else hosts):
                o = out_of(name, False).resolve()
                plans.append(inv_mod.host_plan(inv, sc, name, o, _key_args(policy, o), by_hand=True))
        except InventoryError as e:
            return _die(str(e))
        if args.print_commands == "systemd":
            # the units' scheduling is the target hosts' business: no privilege check here
            fifo = {"world": FIFO_WORLD, "robot": FIFO_ROBOT} if getattr(args, "sched_fifo", False) else {}
            print(inv_mod.format_systemd(inv, plans, sys.executable, Path.cwd(), fifo), end="")
        else:
            print(inv_mod.format_shell(inv, plans), end="")
        return 0
    if args.host is None:
        return _die(f"--inventory needs --host NAME (this host: one of {', '.join(hosts)}) or --print-commands")
    out = out_of(args.host, True)
    problem = check_output_dir(out)
    if problem:
        return _die(problem)
    out = out.resolve()
    if policy.kind == "passphrase":
        from protocol.signing import save_key

        (out / "swarm.key").unlink(missing_ok=True)
        save_key(out / "swarm.key", policy.key)

    def plan_of(key_args: list[str], scenario_arg: str | None = None) -> HostPlan:
        return inv_mod.host_plan(inv, sc, args.host, out, key_args, scenario_arg)

    try:
        plan = plan_of(_key_args(policy, out))
    except InventoryError as e:
        return _die(str(e))
    if args.host == inv.world_host.name:
        runner = _make_world_launcher(args, inv, sc, out, policy, plan_of)
    else:
        runner = HostRunner(args, inv, sc, out, plan)
    current[0] = runner
    try:
        rc = runner.run()
    except KeyboardInterrupt:
        log.warning("interrupted: stopping this host's processes (Ctrl-C again to kill them at once)")
        if hasattr(runner, "finish_recorder"):
            runner.finish_recorder()
        runner.stop_all()
        return 130
    if rc == 0:
        print(f"done: host {args.host}: {out}", file=sys.stderr)
    return rc
