"""The launcher's command line: its options (``build_parser``) and what they mean for the run's
signing key together with the scenario's ``[bus]`` table (``key_policy``). deploy/launch.py runs
the job; this module only reads what was asked for and refuses contradictions in one line.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from protocol.scenario import Scenario
from protocol.signing import key_from_passphrase, load_key

__all__ = ["DEFAULT_LIVE_PORT", "KeyPolicy", "build_parser", "key_policy"]

DEFAULT_LIVE_PORT = 8765  # Foxglove's default WebSocket port (deploy.live.DEFAULT_PORT)


def build_parser(doc: str) -> argparse.ArgumentParser:
    """The launcher's options; ``doc`` (deploy.launch's docstring) is the help's text."""
    p = argparse.ArgumentParser(prog="python -m deploy.launch", description=doc.split("\n\n")[0],
                                epilog=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=None,
                   help="shipped scenario name or TOML file (default paper_2lm; see deploy/scenarios/)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-<time>)")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration (s)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="override the scenario's clock mode")
    p.add_argument("--zenoh-mode", choices=("client", "peer"), default=None,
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
    p.add_argument("--world-nice", type=int, default=None, metavar="N",
                   help="run the world N nice levels from the launcher's (negative: a higher priority). "
                        "Default: -10 with the realtime clock when permitted (root or RLIMIT_NICE), so that "
                        "the world ticks on time when every core is busy: with 16 robots on this 2-core "
                        "machine, late ticks 9-25 %% -> 3-10 %% (docs/scale.md); 0 in lockstep")
    p.add_argument("--sched-fifo", action="store_true",
                   help="run the world and the robots in the real-time class (SCHED_FIFO; the world at 20, "
                        "above the robots at 10; the router, recorder and GCS bridge stay normal), as a "
                        "robot's control loop would run: the world's tick is never late behind robots that "
                        "woke at once, and a robot's step is not preempted by the normal class. Needs root "
                        "or RLIMIT_RTPRIO >= 20; Linux keeps 5 %% of the CPU for the normal class. 16 and 32 "
                        "robots in realtime on this 2-core machine: late ticks 17-26 %% -> 3-8 %% and "
                        "89-92 %% -> 6-7 %% (docs/scale.md). Off by default")
    p.add_argument("--faults", metavar="FILE",
                   help="a fault plan: a TOML file of [[faults]] (and optionally seed, which then replaces the "
                        "scenario's), appended to the scenario's own; docs/faults.md")
    p.add_argument("--keep-going", action="store_true",
                   help="a child that dies unplanned does not end the run: the verdict judges what it did")
    p.add_argument("--live", type=int, nargs="?", const=DEFAULT_LIVE_PORT, default=None, metavar="PORT",
                   help=f"also serve the running swarm to Foxglove on ws://127.0.0.1:PORT (default {DEFAULT_LIVE_PORT}): "
                        "python -m deploy.live, read-only, needs the 'live' extra (foxglove-sdk); docs/foxglove.md")
    p.add_argument("--no-signing", action="store_true", help="unsigned frames (debugging only)")
    p.add_argument("--key-file", metavar="FILE",
                   help="sign with this swarm key (32 raw bytes or 64 hex digits) instead of a new random one: "
                        "processes started by hand with the same file can join the run")
    p.add_argument("--passphrase", metavar="TEXT",
                   help="sign with sha256(TEXT) as key, as MAVProxy's and QGroundControl's signing setup derive it "
                        "(written to DIR/swarm.key)")
    p.add_argument("--gcs", metavar="ENDPOINT",
                   help="also start the ground-station bridge (python -m deploy.gcs) on ENDPOINT, e.g. "
                        "udpout:127.0.0.1:14550 (MAVProxy or QGroundControl listening there see every robot as "
                        "a vehicle; docs/gcs.md)")
    p.add_argument("--gcs-origin", metavar="LAT,LON[,ALT]",
                   help="the bridge's map origin of the world frame (python -m deploy.gcs --origin)")
    h = p.add_argument_group("several hosts (docs/hosts.md)")
    h.add_argument("--inventory", metavar="FILE",
                   help="an inventory (TOML: hosts, addresses, what runs where, Zenoh mode, security; "
                        "deploy/hosts.example.toml): with --host, run that host's share of the experiment; the "
                        "same file on every host is one run, started in any order; the world's host writes the "
                        "log, the report and the verdict. The scenario, clock, duration and seed come from the file")
    h.add_argument("--host", metavar="NAME", help="which host of the inventory this is")
    h.add_argument("--print-commands", nargs="?", const="shell", choices=("shell", "systemd"), default=None,
                   help="print each host's plain commands (or systemd units) instead of running; with --host, "
                        "that host's only")
    p.add_argument("--no-report", action="store_true", help="skip the report, and so the verdict, at the end")
    p.add_argument("--timeout", type=float, metavar="S", help="wall-clock limit for the run (default: generous)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="log level of every process (default INFO)")
    return p


class KeyPolicy:
    """How this run signs: ``kind`` random (a new key in DIR/swarm.key), file (``path``, the user's),
    passphrase (``key`` = sha256, written to DIR/swarm.key) or unsigned; ``why`` says where it came from."""

    def __init__(self, kind: str, why: str, path: Path | None = None, key: bytes | None = None) -> None:
        self.kind, self.why, self.path, self.key = kind, why, path, key


def key_policy(args: argparse.Namespace, sc: Scenario) -> KeyPolicy | str:
    """The run's signing from the command line and the scenario's [bus] table, or a one-line reason
    why they contradict each other (nothing is ignored: a scenario's bus.signing = false makes an
    unsigned run, its bus.key_file the run's key)."""
    cli = [n for n, v in (("--no-signing", args.no_signing), ("--key-file", args.key_file),
                          ("--passphrase", args.passphrase)) if v]
    if len(cli) > 1:
        return f"{' and '.join(cli)} contradict each other: give one"
    name = sc.name
    if not sc.bus.signing:
        if args.key_file or args.passphrase:
            return (f"scenario {name!r} has bus.signing = false but {cli[0]} asks for a signed run: "
                    "drop one of them")
        if sc.bus.key_file:
            return f"scenario {name!r} has bus.signing = false and a bus.key_file: drop one of them"
        return KeyPolicy("unsigned", f"scenario {name!r} has bus.signing = false")
    if args.no_signing:
        if sc.bus.key_file:
            return f"--no-signing, but scenario {name!r} names bus.key_file = {sc.bus.key_file!r}: drop one of them"
        return KeyPolicy("unsigned", "--no-signing")
    path, why = None, ""
    if args.key_file:
        path, why = Path(args.key_file), "--key-file"
        if sc.bus.key_file and Path(sc.bus.key_file).resolve() != path.resolve():
            return (f"--key-file {args.key_file} and scenario {name!r}'s bus.key_file = {sc.bus.key_file!r} "
                    "are different files: drop one of them")
    elif sc.bus.key_file:
        if args.passphrase:
            return f"--passphrase, but scenario {name!r} names bus.key_file = {sc.bus.key_file!r}: drop one of them"
        path, why = Path(sc.bus.key_file), f"scenario {name!r}'s bus.key_file (relative to the current directory)"
    if path is not None:
        try:
            key = load_key(path)
        except FileNotFoundError:
            return f"signing key file not found: {path} ({why})"
        except (ValueError, OSError) as e:
            return f"bad signing key file {path} ({why}): {e}"
        return KeyPolicy("file", why, path.resolve(), key)
    if args.passphrase is not None:
        if not args.passphrase:
            return "--passphrase: an empty passphrase is no secret"
        return KeyPolicy("passphrase", "--passphrase", key=key_from_passphrase(args.passphrase))
    return KeyPolicy("random", "a new random key")
