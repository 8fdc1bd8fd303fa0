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

import zenoh

from protocol.cli import setup_logging
from protocol.transport.zenoh_transport import open_session

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (auth, ACLs, TLS ...)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process dies")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging(args.log_level, "router")
    from protocol.cli import StopRequested, die, install_stop_handlers

    install_stop_handlers(args.exit_with_parent)
    try:
        cfg = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    except Exception as e:
        die(f"bad Zenoh config {args.zenoh_config}: {e}")
    cfg.insert_json5("mode", json.dumps("router"))
    listen = args.listen or (["tcp/127.0.0.1:7447"] if not args.zenoh_config else [])
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if not args.zenoh_config:  # as make_config: every frame is far below shared memory's 3 KB
        cfg.insert_json5("transport/shared_memory/enabled", "false")
    try:
        session = open_session(cfg)
    except Exception as e:
        die(f"cannot start the router on {', '.join(listen)}: {e}")
    stop = threading.Event()
    try:
        log.info("router up: listening on %s%s", ", ".join(listen) or "(config)",
                 f", connected to {', '.join(args.connect)}" if args.connect else "")
        while not stop.wait(3600):
            pass
    except StopRequested as e:
        log.info("router stopping (%s)", e)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
