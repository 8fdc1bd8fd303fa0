"""Serve the running swarm to Foxglove over its WebSocket protocol (foxglove-sdk): the scene, live.

    python -m deploy.live --port 8765 --key-file swarm.key --connect tcp/HOST:PORT [--scenario NAME|FILE]
    # then in Foxglove: Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765

A process of its own on the bus, like the recorder, and read-only: it subscribes to
``swarm/<s>/**``, verifies and decodes every frame with the swarm key, feeds the decoded messages
to the same :class:`deploy.foxglove.scene.SceneBuilder` the recorder uses, and serves its output
on the channels ``scene/tf`` (foxglove.FrameTransforms), ``scene/entities`` (foxglove.SceneUpdate)
and ``scene/formation`` (formation errors), JSON-encoded with the schemas written in bus.mcap
(docs/foxglove.md). It publishes no frame and declares no liveliness token: nobody waits for it,
and a slow Foxglove client costs the robots nothing (the SDK drops the oldest messages of a client
that falls behind). The scenario (landmarks, desired formation) is fetched from the world's
queryable, or given with ``--scenario``.

Needs the optional extra ``live`` (``pip install -e '.[live]'``: foxglove-sdk, one 19 MB wheel with
no dependencies). ``python -m deploy.launch --live [PORT]`` starts it beside a run.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from typing import Any

from deploy.foxglove.scene import TOPICS, SceneBuilder, schema
from protocol import keys
from protocol.cli import (ScenarioInBackground, StopRequested, add_common_args, die, install_stop_handlers,
                          open_bus, signing_key)
from protocol.messages import (
    LandmarkBearing,
    PoseEstimate,
    RelativeObservation,
    RelativeStateEstimate,
    Tick,
    TruePose,
    TruePoses,
)
from protocol.scenario import ScenarioError, from_msgpack, load

log = logging.getLogger("live")

__all__ = ["LiveServer", "main", "DEFAULT_PORT", "SCENE_TYPES", "require_sdk"]

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""

SCENE_TYPES = (Tick, TruePoses, TruePose, PoseEstimate, RelativeStateEstimate, LandmarkBearing, RelativeObservation)
"""The messages the scene is made of (the others are not decoded further)."""

SDK_MISSING = "foxglove-sdk is not installed: pip install -e '.[live]' (the 'live' extra)"


def require_sdk() -> Any:
    """The foxglove module, or a one-line error naming the extra."""
    try:
        import foxglove
    except ImportError:
        die(SDK_MISSING)
    return foxglove


class LiveServer:
    """The scene's channels on a Foxglove WebSocket server of its own context (no global state)."""

    def __init__(self, foxglove: Any, host: str, port: int, builder: SceneBuilder) -> None:
        self.ctx = foxglove.Context()
        self.builder = builder
        self.channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="jsonschema", data=schema(name)),
                                    message_encoding="json", context=self.ctx, metadata={"kind": "scene"})
            for topic, name in TOPICS.items()
        }
        self.server = foxglove.start_server(name="bearing-formation", host=host, port=port, context=self.ctx)
        self.sent = 0

    @property
    def port(self) -> int:
        return self.server.port

    def feed(self, msg: Any, sender: int, recv_ns: int) -> None:
        for topic, obj, ns in self.builder.feed(msg, sender, recv_ns):
            self.channels[topic].log(json.dumps(obj, separators=(",", ":")).encode(), log_time=ns)
            self.sent += 1

    def stop(self) -> None:
        self.server.stop()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.live", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port to serve on (default {DEFAULT_PORT}, Foxglove's; 0: any free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--swarm", default="formation", help="swarm name (default formation)")
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="take landmarks and the desired formation from this scenario instead of the world's queryable")
    p.add_argument("--scene-every", type=int, default=2, metavar="N",
                   help="send the scene of every N-th step (default 2: 50 Hz at dt = 0.01 s; 1: every step)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds")
    add_common_args(p)
    return p


def _run(args: argparse.Namespace, foxglove: Any) -> int:
    key = signing_key(args)
    try:
        keys.prefix(args.swarm)
    except ValueError as e:
        die(str(e))
    if not 0 <= args.port <= 65535:
        die(f"--port must be 0..65535, got {args.port}")
    if args.scene_every < 1:
        die(f"--scene-every must be >= 1, got {args.scene_every}")
    sc = None
    if args.scenario:
        try:
            sc = load(args.scenario)
        except ScenarioError as e:
            die(str(e))
    builder = SceneBuilder(sc, scene_every=args.scene_every, lag_steps=10)
    try:
        live = LiveServer(foxglove, args.host, args.port, builder)
    except Exception as e:  # the SDK raises its own error for a port in use or a bad address
        die(f"cannot serve on {args.host}:{args.port}: {e}")
    try:
        # the launcher's own sysid: a read-only process that never sends a frame
        with open_bus(args, keys.LAUNCHER_ID, key) as bus:
            inbox = bus.inbox(keys.everything(args.swarm), maxlen=65536, expected_sender="auto", types=SCENE_TYPES)
            fetch = ScenarioInBackground(bus, keys.scenario(args.swarm)) if sc is None else None
            print(f"serving swarm {args.swarm} to Foxglove on ws://{args.host}:{live.port}", file=sys.stderr, flush=True)
            t0 = time.monotonic()
            try:
                while args.duration is None or time.monotonic() - t0 < args.duration:
                    first = inbox.get(timeout=0.05)
                    if first is not None:
                        live.feed(first.msg, first.header.sysid, first.recv_ns)
                        for rx in inbox.drain():
                            live.feed(rx.msg, rx.header.sysid, rx.recv_ns)
                    payload = fetch.take() if sc is None and fetch is not None else None
                    if payload is not None:
                        try:
                            sc = from_msgpack(payload)
                            builder.set_scenario(sc)
                            log.info("scenario %s: %d landmarks", sc.name, len(sc.landmarks))
                        except ScenarioError as e:
                            log.warning("scenario served on the bus is invalid: %s", e)
            except StopRequested as e:
                log.info("stopped by %s", e)
            finally:
                if fetch is not None:
                    fetch.stop()
                log.info("sent %d scene messages", live.sent)
    finally:
        live.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s.%(msecs)03d live %(levelname)s %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)
    foxglove = require_sdk()
    try:
        install_stop_handlers(args.exit_with_parent)
        return _run(args, foxglove)
    except StopRequested as e:
        log.info("stopped by %s", e)
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
