"""The inventory: one TOML file that says which hosts an experiment runs on and what runs where.

    python -m deploy.launch --inventory deploy/hosts.example.toml --host B     # on host B
    python -m deploy.launch --inventory deploy/hosts.example.toml --print-commands

The same file on every host is one experiment; each host's launcher runs that host's share
(:func:`host_plan`): its router (linked to the routers of the hosts listed before it), and the
world, recorder and robots the file puts there. ``python -m deploy.secure init --inventory FILE``
reads the same ``[[hosts]]`` (:func:`read_hosts`) to write the TLS files for it.

File format (docs/hosts.md has every key)::

    scenario = "paper_2lm"        # name or TOML file (relative to this file); optional overrides:
    clock = "lockstep"            # duration_s = 8.0, seed = 1
    zenoh_mode = "client"         # client (default: every process a client of a router) | peer
    key_file = "swarm.key"        # the swarm's signing key, relative to this file (same on every host)
    [security]                    # optional: TLS + usrpwd + ACL from deploy.secure init
    dir = "secure"                # its --out folder, relative to this file
    [[hosts]]
    name = "A"                    # a DNS label
    address = "10.99.0.1"         # where the other hosts reach it
    port = 7447                   # its router's port (optional)
    router = true                 # run a router here (default true)
    runs = ["world", "recorder"]  # world, recorder, launcher, robot:N, robots:A-B

Everything here is parsing and planning (no processes, no bus): the launcher
(deploy/launch_hosts.py) runs the plan.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import keys

__all__ = ["InventoryError", "HostSpec", "Inventory", "Command", "HostPlan", "parse_robots", "parse_runs",
           "read_hosts", "load", "host_plan", "format_shell", "format_systemd", "DEFAULT_PORT", "ROLES"]

DEFAULT_PORT = 7447
MULTIHOST_SETTLE_S = 1.0
"""The world's --settle when the run spans several hosts (routes cross routers after tokens do)."""
ROLES = ("world", "recorder", "launcher")
MODES = ("client", "peer")
_NAME_RE = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")
_HOST_KEYS = {"name", "address", "port", "runs", "router"}
_TOP_KEYS = {"scenario", "swarm", "clock", "duration_s", "seed", "zenoh_mode", "key_file", "out",
             "start_timeout_s", "security", "hosts"}


class InventoryError(ValueError):
    """Bad inventory or host list: one line, printed as ``error: ...``."""


@dataclass(frozen=True)
class HostSpec:
    name: str
    address: str
    port: int = DEFAULT_PORT
    runs: tuple[str, ...] = ()
    """``world``, ``recorder``, ``launcher``, ``robot-<id>``."""
    router: bool = True

    def tcp(self) -> str:
        a = f"[{self.address}]" if ":" in self.address else self.address
        return f"tcp/{a}:{self.port}"

    def robots(self) -> tuple[int, ...]:
        return tuple(int(r.split("-", 1)[1]) for r in self.runs if r.startswith("robot-"))


# ------------------------------------------------------------------------------ field checks

def check_name(name: str) -> str:
    if not _NAME_RE.match(name):
        raise InventoryError(f"bad host name {name!r}: letters, digits and '-' (a DNS label), at most 63")
    return name


def check_address(addr: str, name: str) -> str:
    try:
        ipaddress.ip_address(addr)
        return addr
    except ValueError:
        pass
    if not addr or not all(_NAME_RE.match(p) for p in addr.split(".")):
        raise InventoryError(f"bad address {addr!r} for host {name}: an IP address or a DNS name")
    return addr


def check_port(port: Any, name: str) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise InventoryError(f"bad port {port!r} for host {name}: an integer in 1..65535")
    return port


def parse_robots(text: str | list[Any] | int) -> tuple[int, ...]:
    """``"1-4"``, ``"2,4"``, ``[1, "3-5"]`` or ``3`` -> sorted robot ids."""
    items = text if isinstance(text, list) else [text]
    out: set[int] = set()
    for item in items:
        for part in str(item).split(","):
            part = part.strip()
            m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
            if not m:
                raise InventoryError(f"bad robot ids {part!r}: e.g. 3, 2-4 or 2,4")
            lo, hi = int(m[1]), int(m[2] or m[1])
            if not keys.MIN_ROBOT_ID <= lo <= hi <= keys.MAX_ROBOT_ID:
                raise InventoryError(f"bad robot ids {part!r}: ids are {keys.MIN_ROBOT_ID}..{keys.MAX_ROBOT_ID}, "
                                     "low-high")
            out.update(range(lo, hi + 1))
    return tuple(sorted(out))


def parse_runs(value: Any, host: str) -> tuple[str, ...]:
    """A host's ``runs`` list -> ``world``, ``recorder``, ``launcher``, ``robot-<id>`` (in order, once)."""
    if not isinstance(value, list):
        raise InventoryError(f"host {host}: runs must be a list, e.g. [\"world\", \"recorder\", \"robots:1-2\"]")
    out: list[str] = []
    for item in value:
        s = str(item)
        if s in ROLES:
            out.append(s)
        elif s.startswith(("robot:", "robots:")):
            out.extend(f"robot-{i}" for i in parse_robots(s.split(":", 1)[1]))
        else:
            raise InventoryError(f"host {host}: unknown entry {s!r} in runs (world, recorder, launcher, robot:N, "
                                 f"robots:A-B)")
    return tuple(dict.fromkeys(out))


def default_ports(specs: list[HostSpec], given: list[bool]) -> list[HostSpec]:
    """Hosts on the same address without a port of their own get 7447, 7448, ... in order."""
    used: dict[str, int] = {}
    out = []
    for h, has_port in zip(specs, given):
        if not has_port:
            h = HostSpec(h.name, h.address, DEFAULT_PORT + used.get(h.address, 0), h.runs, h.router)
        used[h.address] = used.get(h.address, 0) + 1
        out.append(h)
    return out


def read_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise InventoryError(f"inventory file not found: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise InventoryError(f"inventory {p} is not valid TOML: {e}") from None


def read_hosts(doc: dict[str, Any], where: str) -> list[HostSpec]:
    """The ``[[hosts]]`` tables of an inventory (``where`` names the file in errors)."""
    if not isinstance(doc.get("hosts"), list) or not doc["hosts"]:
        raise InventoryError(f"inventory {where}: no [[hosts]] tables")
    specs, given = [], []
    for i, h in enumerate(doc["hosts"]):
        bad = set(h) - _HOST_KEYS
        if bad or "name" not in h or "address" not in h:
            raise InventoryError(f"inventory {where}: host {i + 1} needs name and address (optional: port, runs, "
                                 "router)" + (f"; unknown {', '.join(sorted(bad))}" if bad else ""))
        name = check_name(str(h["name"]))
        port = check_port(h["port"], name) if "port" in h else DEFAULT_PORT
        router = h.get("router", True)
        if not isinstance(router, bool):
            raise InventoryError(f"host {name}: router must be true or false, got {router!r}")
        runs = parse_runs(h["runs"], name) if "runs" in h else ()
        specs.append(HostSpec(name, check_address(str(h["address"]), name), port, runs, router))
        given.append("port" in h)
    return default_ports(specs, given)


# ------------------------------------------------------------------------------- the inventory

@dataclass(frozen=True)
class Inventory:
    path: Path
    hosts: tuple[HostSpec, ...]
    scenario: str = "paper_2lm"
    """A shipped name, or a file path made absolute against the inventory's folder."""
    swarm: str | None = None
    clock: str | None = None
    duration_s: float | None = None
    seed: int | None = None
    zenoh_mode: str = "client"
    key_file: Path | None = None
    out: Path | None = None
    start_timeout_s: float = 300.0
    security_dir: Path | None = None
    """deploy.secure init's --out folder: TLS, usrpwd and the ACL on every router."""

    def host(self, name: str) -> HostSpec:
        for h in self.hosts:
            if h.name == name:
                return h
        raise InventoryError(f"host {name!r} is not in {self.path} (hosts: {', '.join(h.name for h in self.hosts)})")

    def where(self, role: str) -> HostSpec | None:
        return next((h for h in self.hosts if role in h.runs), None)

    @property
    def world_host(self) -> HostSpec:
        h = self.where("world")
        assert h is not None  # load() checks it
        return h

    @property
    def routers(self) -> tuple[HostSpec, ...]:
        return tuple(h for h in self.hosts if h.router)

    @property
    def tls(self) -> bool:
        return self.security_dir is not None

    def topology(self) -> str:
        """One of the four topologies docs/hosts.md compares."""
        everywhere = all(h.router for h in self.hosts if h.runs)
        return f"{'router-per-host' if everywhere else 'central-router'}/{self.zenoh_mode}s"


def _rel(base: Path, value: Any, what: str) -> Path:
    if not isinstance(value, str) or not value:
        raise InventoryError(f"{what} must be a path (a string), got {value!r}")
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


def load(path: str | os.PathLike[str]) -> Inventory:
    """Read and check an inventory (one-line :class:`InventoryError` for anything wrong)."""
    p = Path(path).resolve()
    doc = read_toml(p)
    bad = set(doc) - _TOP_KEYS
    if bad:
        raise InventoryError(f"inventory {p}: unknown key(s) {', '.join(sorted(bad))} (known: "
                             f"{', '.join(sorted(_TOP_KEYS))})")
    hosts = read_hosts(doc, str(p))
    base = p.parent
    names = [h.name for h in hosts]
    if len(set(names)) != len(names):
        raise InventoryError(f"host names must differ (got {', '.join(names)})")
    eps = [(h.address, h.port) for h in hosts if h.router]
    if len(set(eps)) != len(eps):
        raise InventoryError("two routers on the same address and port: give the hosts different ports")
    kw: dict[str, Any] = {}
    sc = doc.get("scenario", "paper_2lm")
    if not isinstance(sc, str) or not sc:
        raise InventoryError(f"scenario must be a shipped name or a file, got {sc!r}")
    kw["scenario"] = str(_rel(base, sc, "scenario")) if sc.endswith(".toml") or "/" in sc else sc
    if "swarm" in doc:
        try:
            keys.prefix(str(doc["swarm"]))
        except ValueError as e:
            raise InventoryError(f"swarm: {e}") from None
        kw["swarm"] = str(doc["swarm"])
    if "clock" in doc:
        if doc["clock"] not in ("lockstep", "realtime"):
            raise InventoryError(f"clock must be lockstep or realtime, got {doc['clock']!r}")
        kw["clock"] = doc["clock"]
    for k in ("duration_s", "start_timeout_s"):
        if k in doc:
            v = doc[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise InventoryError(f"{k} must be a number > 0, got {v!r}")
            kw[k] = float(v)
    if "seed" in doc:
        if isinstance(doc["seed"], bool) or not isinstance(doc["seed"], int):
            raise InventoryError(f"seed must be an integer, got {doc['seed']!r}")
        kw["seed"] = doc["seed"]
    mode = doc.get("zenoh_mode", "client")
    if mode not in MODES:
        raise InventoryError(f"zenoh_mode must be client or peer, got {mode!r}")
    kw["zenoh_mode"] = mode
    if "key_file" in doc:
        kw["key_file"] = _rel(base, doc["key_file"], "key_file")
    if "out" in doc:
        kw["out"] = _rel(base, doc["out"], "out")
    if "security" in doc:
        sec = doc["security"]
        if not isinstance(sec, dict) or set(sec) - {"dir"} or "dir" not in sec:
            raise InventoryError("[security] takes one key, dir = the folder python -m deploy.secure init "
                                 "--inventory THIS_FILE --out DIR wrote")
        kw["security_dir"] = _rel(base, sec["dir"], "security.dir")
    inv = Inventory(p, tuple(hosts), **kw)
    _check_placement(inv)
    _check_topology(inv)
    return inv


def _check_placement(inv: Inventory) -> None:
    if not any(h.runs for h in inv.hosts):
        raise InventoryError(f"inventory {inv.path}: no host runs anything: give the hosts runs = [...]")
    for role in sorted({r for h in inv.hosts for r in h.runs}):
        at = [h.name for h in inv.hosts if role in h.runs]
        if len(at) > 1:
            raise InventoryError(f"{role} runs on several hosts ({', '.join(at)}); each process runs once")
    world = inv.where("world")
    if world is None:
        raise InventoryError(f"inventory {inv.path}: no host runs the world (add \"world\" to one host's runs)")
    rec = inv.where("recorder")
    if rec is not None and rec.name != world.name:
        raise InventoryError(f"the recorder runs on host {rec.name}, the world on {world.name}: put them on one "
                             "host (it writes the log, the report and the verdict)")


def _check_topology(inv: Inventory) -> None:
    if not inv.routers:
        raise InventoryError("no host runs a router (router = false on every host): the processes meet through "
                             "the routers; give at least one host router = true")
    if inv.tls:
        if inv.zenoh_mode == "peer":
            raise InventoryError("[security] with zenoh_mode = \"peer\": only routers enforce the ACL and peers talk "
                                 "past them (docs/security.md); use zenoh_mode = \"client\"")
        bare = [h.name for h in inv.hosts if h.runs and not h.router]
        if bare:
            raise InventoryError(f"[security] needs a router on every host that runs something ({', '.join(bare)} has "
                                 "router = false): each router admits only its own host's processes")
    loop = [h.name for h in inv.hosts if ipaddress_is_loopback(h.address)]
    if inv.zenoh_mode == "peer" and loop and len(loop) < len(inv.hosts) and any(h.runs for h in inv.hosts
                                                                              if h.name in loop):
        raise InventoryError(f"zenoh_mode = \"peer\": host(s) {', '.join(loop)} have a loopback address, which peers "
                             "on the other hosts cannot reach; give their real address")


def ipaddress_is_loopback(addr: str) -> bool:
    try:
        return ipaddress.ip_address(addr).is_loopback
    except ValueError:
        return addr == "localhost"


def check_scenario(inv: Inventory, sc: Any) -> None:
    """Every robot of the scenario on exactly one host, and no robot the scenario does not have."""
    ids = [r.id for r in sc.robots]
    placed = {r for h in inv.hosts for r in h.robots()}
    unknown = sorted(placed - set(ids))
    if unknown:
        raise InventoryError(f"robot(s) {', '.join(map(str, unknown))} in the inventory are not in scenario "
                             f"{sc.name!r} (robots {ids})")
    missing = [i for i in ids if i not in placed]
    if missing:
        raise InventoryError(f"robot(s) {', '.join(map(str, missing))} of scenario {sc.name!r} run on no host: add "
                             "them to a host's runs (robot:N or robots:A-B)")


def check_security(inv: Inventory) -> dict[str, Any] | None:
    """The manifest of [security] dir, checked against the inventory; None without [security]."""
    if inv.security_dir is None:
        return None
    m = inv.security_dir / "manifest.json"
    if not m.is_file():
        raise InventoryError(f"[security] dir {inv.security_dir} has no manifest.json: write it with python -m "
                             f"deploy.secure init --inventory {inv.path} --out {inv.security_dir}")
    manifest = json.loads(m.read_text())
    for h in inv.hosts:
        got = manifest.get("hosts", {}).get(h.name)
        if got is None:
            raise InventoryError(f"[security] dir {inv.security_dir} has no files for host {h.name}: run deploy.secure "
                                 "init again with this inventory")
        missing = [r for r in h.runs if r not in got.get("runs", ())]
        if missing:
            raise InventoryError(f"[security] dir {inv.security_dir}: host {h.name} has no config for "
                                 f"{', '.join(missing)}: run deploy.secure init again with this inventory")
    return manifest


# ------------------------------------------------------------------------------- what runs where

@dataclass(frozen=True)
class Command:
    """One long-running process of a host: ``python -m module *args``."""

    name: str
    """router, world, recorder, leader1, follower2, ... (the launcher's child names)."""
    module: str
    args: tuple[str, ...]
    sysid: int = 0
    nice: int = 0

    def argv(self, python: str = "python") -> list[str]:
        return [python, "-m", self.module, *self.args]


@dataclass(frozen=True)
class HostPlan:
    host: HostSpec
    commands: tuple[Command, ...]
    router_endpoint: str | None
    """Where this host's processes connect (its own router, else the first router's)."""
    connect: tuple[str, ...]
    launcher_config: Path | None = None
    """The launcher's own Zenoh config (TLS runs), else None: a client of ``connect``."""
    notes: tuple[str, ...] = field(default=())


def _security_file(inv: Inventory, host: HostSpec, name: str) -> Path:
    assert inv.security_dir is not None
    return inv.security_dir / "hosts" / host.name / name


def bus_args(inv: Inventory, host: HostSpec, user: str, key_args: list[str]) -> list[str]:
    """The bus flags of process ``user`` (world, recorder, robot-3, ...) on ``host``."""
    if inv.tls:
        return ["--zenoh-config", str(_security_file(inv, host, f"{user}.json5")),
                "--key-file", str(_security_file(inv, host, "swarm.key"))]
    a = ["--mode", inv.zenoh_mode]
    for ep in connects(inv, host):
        a += ["--connect", ep]
    if inv.zenoh_mode == "peer":
        # a peer must listen where the other hosts' peers reach it: Zenoh's peers link to each
        # other directly (the routers only introduce them); on loopback they never could
        addr = f"[{host.address}]" if ":" in host.address else host.address
        a += ["--listen", f"tcp/{addr}:0"]
    return a + key_args


def connects(inv: Inventory, host: HostSpec) -> list[str]:
    """A process connects to its host's router, or to every router when its host has none (a
    client takes the first that answers, a peer links to each)."""
    if inv.tls:
        return [f"tls/{host.address}:{host.port}"]
    return [host.tcp()] if host.router else [r.tcp() for r in inv.routers]


def host_plan(inv: Inventory, sc: Any, name: str, out: Path, key_args: list[str],
              scenario_arg: str | None = None, by_hand: bool = False) -> HostPlan:
    """Host ``name``'s share of the experiment: the processes to start and their arguments.

    ``out``: where this host writes (logs, the followers' state; the world's host also the log
    and the report); ``key_args``: the signing flags of a plain run (``--key-file FILE``);
    ``scenario_arg``: what the world is given as --scenario (default: the inventory's scenario
    with its overrides as flags); ``by_hand``: commands for a person, not the launcher (the
    recorder then finishes its file by itself once the world stops; the launcher stops it)."""
    host = inv.host(name)
    swarm = sc.bus.swarm
    cmds: list[Command] = []
    notes: list[str] = []
    if host.router:
        if inv.tls:
            cmds.append(Command("router", "deploy.router",
                                ("--zenoh-config", str(_security_file(inv, host, "router.json5")))))
        else:
            before = inv.hosts[:[h.name for h in inv.hosts].index(host.name)]
            # one link per pair of routers: host i connects to the routers of hosts 1..i-1
            # (links both ways would make Zenoh refuse the second and retry it for ever)
            args = ["--listen", host.tcp()]
            for h in before:
                if h.router:
                    args += ["--connect", h.tcp()]
            cmds.append(Command("router", "deploy.router", tuple(args)))
    wait = ["--start-timeout", f"{inv.start_timeout_s:g}"]
    if "recorder" in host.runs or (host.name == inv.world_host.name and inv.where("recorder") is None):
        cmds.append(Command("recorder", "deploy.record",
                            ("--out", str(out / "bus.mcap"), "--swarm", swarm,
                             *(["--stop-when-world-stops"] if by_hand else []),
                             *bus_args(inv, host, "recorder", key_args)),
                            keys.RECORDER_ID))
    if "world" in host.runs:
        if scenario_arg is None:
            scenario_arg = inv.scenario
            over = []
            if inv.clock:
                over += ["--clock", inv.clock]
            if inv.duration_s:
                over += ["--duration", f"{inv.duration_s:g}"]
            if inv.seed is not None:
                over += ["--seed", str(inv.seed)]
        else:
            over = []
        # across hosts, a robot's subscriptions reach the other hosts' routers after its token
        # does: the world waits a little between everyone alive and step 0 so that the first
        # steps' sensing and commands are not lost on the way (a missed deadline at step 5 of a
        # three-host run without it)
        several = sum(1 for h in inv.hosts if h.runs) > 1
        settle = ("--settle", f"{MULTIHOST_SETTLE_S:g}") if several else ()
        cmds.append(Command("world", "world",
                            ("--scenario", scenario_arg, *over, "--wait-for", str(keys.RECORDER_ID),
                             "--summary", str(out / "world_summary.json"), *wait, *settle,
                             *bus_args(inv, host, "world", key_args)),
                            keys.WORLD_ID))
    for rid in host.robots():
        r = sc.robot(rid)
        role = "leader" if r.role == "leader" else "follower"
        state = ("--state-file", str(out / "state" / f"{role}{rid}.state")) if role == "follower" else ()
        cmds.append(Command(f"{role}{rid}", f"agents.{role}",
                            ("--id", str(rid), "--swarm", swarm, *state, "--fetch-timeout", f"{inv.start_timeout_s:g}",
                             *bus_args(inv, host, f"robot-{rid}", key_args)),
                            rid))
    launcher_cfg = None
    if inv.tls and host.name == inv.world_host.name:
        launcher_cfg = _security_file(inv, host, "launcher.json5")
        if not launcher_cfg.is_file():
            raise InventoryError(f"[security]: no {launcher_cfg}: add \"launcher\" to host {host.name}'s runs and run "
                                 "deploy.secure init again (the world's launcher watches the run on the bus)")
    if not host.runs and host.router:
        notes.append("this host only relays (a router, nothing else): it runs until stopped")
    eps = connects(inv, host)
    return HostPlan(host, tuple(cmds), eps[0] if eps else None, tuple(eps), launcher_cfg, tuple(notes))


# ---------------------------------------------------------------------------------- printing

def format_shell(inv: Inventory, plans: list[HostPlan], python: str = "python") -> str:
    """Each host's commands, for starting them by hand (one terminal or ``&`` each)."""
    lines = [f"# {inv.path.name}: {len(inv.hosts)} host(s), topology {inv.topology()}, the log and report on "
             f"host {inv.world_host.name}",
             "# start the hosts in any order; on each host, start its router first, then the rest"]
    for plan in plans:
        lines.append("")
        lines.append(f"# ---- host {plan.host.name} ({plan.host.address})")
        lines.extend(f"# {n}" for n in plan.notes)
        for c in plan.commands:
            lines.append(shlex.join(c.argv(python)) + " &")
        if any(c.name == "world" for c in plan.commands):
            rec = next((c for c in plan.commands if c.name == "recorder"), None)
            if rec is not None:
                mcap = rec.args[rec.args.index("--out") + 1]
                lines.append(f"# when the world is done: python -m deploy.report {shlex.quote(mcap)} --out "
                             f"{shlex.quote(str(Path(mcap).parent / 'report'))}")
    return "\n".join(lines) + "\n"


def _systemd_fifo(prio: int) -> str:
    return f"CPUSchedulingPolicy=fifo\nCPUSchedulingPriority={prio}\n" if prio else ""


def format_systemd(inv: Inventory, plans: list[HostPlan], python: str, workdir: Path,
                   fifo: dict[str, int] | None = None) -> str:
    """One systemd unit per process (``bf-<host>-<name>.service``), each after its host's router;
    ``fifo``: SCHED_FIFO priorities by role ("world", "robot"; the launcher's --sched-fifo)."""
    fifo = fifo or {}
    out = []
    for plan in plans:
        router = f"bf-{plan.host.name}-router.service"
        for c in plan.commands:
            unit = f"bf-{plan.host.name}-{c.name}.service"
            after = "" if c.name == "router" else f"After={router}\nWants={router}\n"
            restart = "on-failure" if c.name == "router" else "no"
            out.append(f"# ---- host {plan.host.name}: /etc/systemd/system/{unit}\n"
                       f"[Unit]\nDescription=bearing-formation {c.name} ({inv.path.name}, host {plan.host.name})\n"
                       f"After=network-online.target\n{after}\n"
                       f"[Service]\nWorkingDirectory={workdir}\nExecStart={shlex.join(c.argv(python))}\n"
                       f"Restart={restart}\nKillSignal=SIGINT\n"
                       + (f"Nice={c.nice}\n" if c.nice else "")
                       + _systemd_fifo(fifo.get("world" if c.name == "world"
                                                else "robot" if c.module.startswith("agents.") else "", 0))
                       + "\n[Install]\nWantedBy=multi-user.target\n")
    return "\n".join(out)
