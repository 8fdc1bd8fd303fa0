"""Command-line plumbing every process shares: bus options, logging, scenario source, signing key.

One set of flags for every process, so a user on several hosts starts each the same way:

    --connect tcp/HOST:PORT   join a Zenoh router or peer (repeatable)
    --listen tcp/HOST:PORT    accept connections (repeatable)
    --mode peer|client        Zenoh session mode (client for a star around a router)
    --zenoh-config FILE       a Zenoh JSON5 config merged over the project's defaults (flags win)
    --key-file FILE           the swarm's 32-byte MAVLink signing key
    --no-signing              debugging only, loudly logged
    --log-level LEVEL
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

from protocol.bus import Bus
from protocol.transport.zenoh_diagnose import explain_open_failure
from protocol.transport.zenoh_transport import make_config
from protocol.mavlink import Codec
from protocol.scenario import Scenario, ScenarioError, from_msgpack, load
from protocol.signing import load_key

__all__ = [
    "add_bus_args",
    "add_common_args",
    "setup_logging",
    "open_bus",
    "resolve_scenario",
    "die",
    "install_stop_handlers",
]

log = logging.getLogger(__name__)


class StopRequested(Exception):
    """Raised in the main thread by SIGTERM/SIGINT handlers so `with` blocks close the bus."""


def add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus (Zenoh)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0 for peers)")
    g.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh session mode: 'client' for a star around a router (default: the "
                        "--zenoh-config file's, else peer)")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (TLS, credentials, ...; python -m deploy.secure init writes "
                        "them) merged over the project's defaults: it wins for the keys it sets; "
                        "--mode/--listen/--connect/--lease-ms win over it; relative file paths in it are "
                        "relative to the file")
    g.add_argument("--lease-ms", type=int, default=None,
                   help="Zenoh lease: how fast others notice this process hang (default: Zenoh's 10 s)")
    g.add_argument("--key-file", metavar="FILE", help="the swarm's 32-byte MAVLink 2 signing key")
    g.add_argument("--no-signing", action="store_true",
                   help="send and accept unsigned frames (debugging only; logged as a warning)")
    g.add_argument("--signing-clock-offset", type=float, default=0.0, metavar="S",
                   help="shift this process's signing timestamps by S seconds, as if its host's clock were "
                        "off (tests of the clock tolerance: receivers refuse a sender more than 60 s behind)")


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="log level (default INFO)")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the parent process dies (set by the launcher)")
    add_bus_args(p)


def setup_logging(level: str, name: str) -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(name)


def die(msg: str, code: int = 2) -> NoReturn:
    """One-line error for a bad argument or missing file, then exit."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def signing_key(args: argparse.Namespace, scenario: Scenario | None = None) -> bytes | None:
    if args.no_signing:
        return None
    path = args.key_file or (scenario.bus.key_file if scenario is not None else None)
    if not path:
        die("no signing key: pass --key-file FILE (the swarm's key) or --no-signing for a debugging run")
    try:
        return load_key(path)
    except FileNotFoundError:
        die(f"signing key file not found: {path}")
    except (ValueError, OSError) as e:
        die(f"bad signing key file {path}: {e}")


def open_bus(args: argparse.Namespace, sysid: int, key: bytes | None) -> Bus:
    offset = getattr(args, "signing_clock_offset", 0.0)
    if not math.isfinite(offset):
        die(f"--signing-clock-offset must be a finite number of seconds, got {offset}")
    codec = Codec(sysid, 1, key, clock_offset_s=offset)
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        die(f"Zenoh config file not found: {args.zenoh_config}")
    try:
        cfg = make_config(
            mode=args.mode,
            listen=args.listen,
            connect=args.connect,
            lease_ms=args.lease_ms,
            config_file=args.zenoh_config,
        )
    except (ValueError, OSError) as e:
        die(f"bad Zenoh options: {e}")
    except Exception as e:  # zenoh raises its own ZError for a bad file or endpoint
        die(f"bad Zenoh config: {e}")
    args.mode = json.loads(cfg.get_json("mode"))  # the effective mode (the file's when no --mode)
    try:
        return Bus.open(codec, cfg)
    except Exception as e:  # one line naming the endpoint and the likely cause (TLS, credentials, ...)
        die(f"cannot open the Zenoh session: {explain_open_failure(cfg, e)}")


def set_stream_clock(bus: Bus, mode: str) -> None:
    """Tell the bus's transport the run's clock before any publisher is declared: in realtime the
    periodic streams drop on a full link rather than block (STREAM_QOS in
    protocol/transport/zenoh_transport.py; docs/hosts.md)."""
    t = bus.transport
    while not hasattr(t, "clock") and hasattr(t, "inner"):
        t = t.inner
    if hasattr(t, "clock"):
        t.clock = mode


def install_link_faults(bus: Bus, sc: Scenario, sysid: int, log: logging.Logger, extrapolate: bool = True) -> Any:
    """Wrap ``bus``'s transport in the scenario's link faults that concern this process
    (protocol/transport/faulty.py; each process applies them to what it receives), before any
    subscription is declared. Returns the :class:`SimClock` the node must feed with its steps'
    times, or None when no rule concerns this process (then nothing is wrapped). ``extrapolate``:
    see :class:`SimClock` (False for the world, which owns the clock). Every process calls it
    once it knows its scenario, before its node declares anything: it also sets the transport's
    clock (:func:`set_stream_clock`)."""
    set_stream_clock(bus, sc.clock.mode)
    rules = [f.link_fault() for f in sc.faults if f.is_link]
    if not rules:
        return None
    from protocol.transport.faulty import with_link_faults
    from protocol.transport.link_faults import SimClock

    clock = SimClock(extrapolate=extrapolate)
    told: set[tuple[int, str]] = set()

    def on_event(rule: Any, what: str, key: str) -> None:  # on transport threads
        i = rules.index(rule)
        if (i, what) not in told:  # the first of each kind per rule; the counters have the rest
            told.add((i, what))
            log.warning("link fault %d (%s from %.2f s for %.2f s): %s, e.g. on %s", i, rule.action, rule.at_s,
                        rule.duration_s, what, key)

    t = with_link_faults(bus.transport, rules, sc.rng("faults", sysid), clock, sysid, on_event)
    if t is bus.transport:
        return None
    bus.transport = t
    log.info("%d link fault rule(s) of the scenario apply to this process", len(rules))
    return clock


def resolve_scenario(path_or_name: str | None) -> Scenario | None:
    if path_or_name is None:
        return None
    try:
        return load(path_or_name)
    except ScenarioError as e:
        die(str(e))


def fetch_scenario(bus: Bus, key: str, wait_s: float) -> Scenario:
    try:
        payload = bus.fetch_bytes(key, timeout_s=1.0, retry_until_s=wait_s)
    except TimeoutError:
        die(f"no scenario served on {key} within {wait_s:.0f} s: is the world running and reachable? "
            f"(or pass --scenario FILE)", code=3)
    try:
        return from_msgpack(payload)
    except ScenarioError as e:
        die(f"scenario fetched from {key} is invalid: {e}", code=3)


class ScenarioInBackground:
    """Fetch the scenario a world serves on ``key`` on a thread, retrying until it answers, for a
    process that must not wait for it (the recorder, the live server start before the world).
    ``take()`` returns the payload once, when it has come; ``stop()`` ends the retries."""

    def __init__(self, bus: Bus, key: str) -> None:
        import threading

        self._bus, self._key = bus, key
        self._got: list[bytes] = []
        self._stop = threading.Event()
        threading.Thread(target=self._run, name="scenario fetch", daemon=True).start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._got.append(self._bus.fetch_bytes(self._key, timeout_s=1.0))
                return
            except TimeoutError:
                self._stop.wait(0.2)
            except Exception as e:  # session closing
                logging.getLogger(__name__).debug("scenario fetch: %s", e)
                return

    def take(self) -> bytes | None:
        return self._got.pop() if self._got else None

    def stop(self) -> None:
        self._stop.set()


def install_stop_handlers(exit_with_parent: bool = False) -> None:
    """SIGTERM and SIGINT raise StopRequested in the main thread (clean close, no orphan sessions).

    exit_with_parent: ask Linux for SIGTERM when the parent dies (the launcher sets it, so a killed
    launcher leaves no orphans; a process started by hand from a shell does not want it).
    """

    def handler(signum: int, frame: Any) -> None:
        raise StopRequested(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    if not exit_with_parent:
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() == 1:  # the parent died before we asked
            raise StopRequested("parent gone")
    except (OSError, AttributeError):  # not Linux: the launcher's process-group kill still applies
        pass


def agent_status(bus: Bus, mode: Any, missed_deadlines: int, last_step: int) -> Any:
    """AGENT_STATUS of this process from its bus's link counters."""
    from protocol.messages import AgentStatus

    c = bus.counters()["codec"]
    clip = lambda v: int(min(max(v, 0), 0xFFFFFFFF))  # noqa: E731  (uint32 on the wire)
    return AgentStatus(mode, clip(c["rx"]), clip(c["rejected"]), clip(c["lost"]), clip(c["tx"]),
                       clip(missed_deadlines), clip(last_step))
