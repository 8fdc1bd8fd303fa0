"""A Zenoh router in a Python process (no zenohd binary needed).

    python -m deploy.router --listen tcp/127.0.0.1:7447

Robots and the world connect to it in client mode (a star): clients do get data routed between
them through a router, peers do not (zenoh issue 372). Several hosts: one router per host, the
routers connected to each other with --connect.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from protocol.cli import setup_logging
from protocol.transport.sockets import Unlinger
from protocol.transport.zenoh_transport import make_config, open_session

if TYPE_CHECKING:
    import zenoh

__all__ = ["main", "router_config", "DEFAULT_LISTEN"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default: the config file's, else tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (auth, ACLs, TLS ...; python -m deploy.secure init writes them) "
                        "merged over the router's defaults (listen tcp/127.0.0.1:7447, multicast scouting "
                        "and shared memory off): it wins for the keys it sets, --listen/--connect win over it")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process dies")
    p.add_argument("--tcp-linger", choices=("off", "zenoh"), default="off",
                   help="off (default): switch off the 10 s SO_LINGER Zenoh puts on its TCP links, so that closing "
                        "a link to a host that was cut off does not hold a thread of the router for 10 s "
                        "(protocol/transport/sockets.py); zenoh: keep it")
    return p


def router_config(args: argparse.Namespace) -> "zenoh.Config":
    """The router's Zenoh config: make_config's defaults (multicast scouting and shared memory
    off), listening on :data:`DEFAULT_LISTEN` unless the file or ``--listen`` says otherwise, the
    ``--zenoh-config`` file merged over them; connecting to other routers retries for ever
    (Zenoh's router default)."""
    return make_config(mode="router", listen=args.listen or None, connect=args.connect,
                       config_file=args.zenoh_config, connect_timeout_ms=None, default_listen=[DEFAULT_LISTEN])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging(args.log_level, "router")
    from protocol.cli import StopRequested, die, install_stop_handlers

    install_stop_handlers(args.exit_with_parent)
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        die(f"Zenoh config file not found: {args.zenoh_config}")
    try:
        cfg = router_config(args)
    except (ValueError, OSError) as e:
        die(f"bad Zenoh config: {e}")
    listen = json.loads(cfg.get_json("listen/endpoints"))
    connect = json.loads(cfg.get_json("connect/endpoints"))
    try:
        session = open_session(cfg)
    except Exception as e:
        from protocol.transport.zenoh_diagnose import explain_open_failure

        die(f"cannot start the router (listening on {', '.join(listen) or 'nothing'}): {explain_open_failure(cfg, e)}")
    stop = threading.Event()
    unlinger = Unlinger().start() if args.tcp_linger == "off" else None
    try:
        log.info("router up: listening on %s%s", ", ".join(listen) or "nothing",
                 f", connecting to {', '.join(connect)}" if connect else "")
        while not stop.wait(3600):
            pass
    except StopRequested as e:
        log.info("router stopping (%s)", e)
    finally:
        if unlinger is not None:
            unlinger.stop()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
