"""The recorder process: copies everything on the swarm's keys into an MCAP file.

    python -m deploy.record --out run.mcap --swarm formation --key-file swarm.key [--connect tcp/HOST:PORT]
    python -m deploy.record --recover cut.mcap --out fixed.mcap

Subscribes (raw) to ``swarm/<s>/**`` and to the swarm's liveliness tokens, then declares its own
token ``swarm/<s>/alive/251`` (so a world started with ``--wait-for 251`` knows nothing will be
missed). Each frame is written as it travelled on a channel named by its key, plus the recorder's
decoding as JSON on ``<key>/json`` (Foxglove reads json/jsonschema). Frames that fail decoding
(garbled, forged, replayed, wrong sender) are still written raw, counted, and their reason goes
in the JSON view and on ``_recorder/rejected``. Layout: :mod:`deploy.mcap_io` and docs/log.md.
The decoded messages also feed the Foxglove scene (:mod:`deploy.foxglove.scene`): ``scene/tf``,
``scene/entities`` and ``scene/formation`` in Foxglove's well-known JSON schemas, every
``--scene-every`` steps (docs/foxglove.md; ``--no-scene`` to leave it out).

Crash safety: zstd chunks, finished and flushed every ``--flush-period`` (0.25 s), so a SIGKILLed
recorder loses at most about that much; ``--recover`` rewrites the cut file into a finished,
indexed one. SIGINT/SIGTERM finish the file cleanly (summary and index written).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import signal
import socket
import sys
import time
from importlib import metadata as _im
from pathlib import Path
from typing import Any

from deploy import mcap_io
from deploy.foxglove.scene import TOPICS as SCENE_TOPICS
from deploy.foxglove.scene import Out, SceneBuilder
from deploy.foxglove.scene import schema as scene_schema
from protocol import keys
from protocol.bus import RAW_RING_FRAMES, Bus
from protocol.cli import (
    ScenarioInBackground,
    StopRequested,
    add_common_args,
    die,
    install_stop_handlers,
    open_bus,
    signing_key,
)
from protocol.errors import DecodeError
from protocol.mavlink import Codec, peek_header
from protocol.messages import AgentStatus, FormationMode, Heartbeat, Tick
from protocol.scenario import ScenarioError, from_msgpack, load, to_dict
from protocol.signing import unix_ns_from_10us

log = logging.getLogger("recorder")

__all__ = ["Recorder", "main", "package_versions", "STATUS_PERIOD_S"]

DEFAULT_SCENE_EVERY = 5
"""The scene's period in steps (``--scene-every``): 20 Hz at the usual dt = 0.01 s, a fifth of the cost of
every step (docs/foxglove.md); Foxglove interpolates the transforms in between."""

STATUS_PERIOD_S = 0.1
"""AGENT_STATUS period: 10 Hz, so that a lockstep world that paces itself on the log's progress
(its ``--recorder-window``) learns it promptly."""

_PACKAGES = ("bearing-formation", "eclipse-zenoh", "pymavlink", "mcap", "zstandard", "numpy", "scipy",
             "filterpy", "msgpack", "fastcrc", "matplotlib")


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in _PACKAGES:
        try:
            out[p] = _im.version(p)
        except _im.PackageNotFoundError:
            out[p] = "not installed"
    return out


def _expected(key: str) -> int | None:
    try:
        return keys.expected_sender(key)
    except ValueError:
        return None


class Recorder:
    """Writes every sample of ``swarm`` seen by ``bus`` into ``writer``. Single-threaded loop.

    Zenoh callbacks push into bounded rings (drops counted in :attr:`dropped`); :meth:`pump`
    decodes and writes what is queued and flushes on the writer's period.
    """

    def __init__(self, bus: Bus, writer: mcap_io.LogWriter, swarm: str, *, json_view: bool = True,
                 ring: int = RAW_RING_FRAMES, batch_s: float = 0.002, scene: SceneBuilder | None = None) -> None:
        self.bus = bus
        self.scene = scene  # the Foxglove scene (deploy/foxglove/scene.py): fed every decoded frame
        self._scene_ch: dict[str, int] = {}
        self.w = writer
        self.swarm = swarm
        self.json_view = json_view
        self.batch_s = batch_s
        self.codec = Codec(keys.RECORDER_ID, 1, bus.codec.key, accept_unsigned=bus.codec.accept_unsigned)
        self.count: dict[str, int] = {}
        self._per_key: dict[str, list[Any]] = {}  # key -> [raw channel id, expected sender, view channel id]
        self.last_tick = 0  # the newest FORMATION_TICK step written
        self.rejected: dict[str, dict[str, int]] = {}
        self.alive_events = 0
        self.sub = bus.inbox_raw(keys.everything(swarm), maxlen=ring)
        self.alive_sub = bus.watch_alive(keys.all_alive(swarm), maxlen=4096, history=True)
        self._rej_ch = writer.rejected_channel()
        self._stats_ch = writer.stats_channel()
        self._last_stats = 0.0

    @property
    def dropped(self) -> int:
        return self.sub.dropped + self.alive_sub.dropped

    @property
    def frames(self) -> int:
        return sum(self.count.values())

    def write_sample(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Log one sample: the raw frame, then its JSON view; a rejected frame also gets a record on
        ``_recorder/rejected``. The per-key facts (channel ids, legitimate sender) are looked up once."""
        per = self._per_key.get(key)
        if per is None:
            per = self._per_key[key] = [self.w.raw_channel(key), _expected(key), None]
        idx = self.count.get(key, 0)
        self.count[key] = idx + 1
        try:
            d = self.codec.decode(payload, per[1], key)
        except DecodeError as e:
            self._write_rejected(key, payload, recv_ns, idx, per[0], e)
            return
        h = d.header
        if type(d.msg) is Tick and d.msg.step > self.last_tick:
            self.last_tick = d.msg.step  # how far the log has got (AGENT_STATUS.last_step)
        ts = h.timestamp_10us
        pub_ns = recv_ns if ts is None else unix_ns_from_10us(ts)
        self.w.add(per[0], payload, recv_ns, pub_ns, idx)
        if self.scene is not None:
            out = self.scene.feed(d.msg, h.sysid, recv_ns)
            if out:
                self._write_scene(out)
        if self.json_view:
            obj = mcap_io.message_to_json(d.msg)
            obj["_msg"] = mcap_io.MESSAGE_NAME.get(h.msgid, str(h.msgid))
            obj["_mavlink"] = mcap_io.header_to_json(h)
            view = per[2]
            if view is None:
                view = per[2] = self.w.view_channel(key, h.msgid if h.msgid in mcap_io.MESSAGE_NAME else None)
            self.w.add_json(view, obj, recv_ns, pub_ns, idx)

    def _write_scene(self, out: list[Out]) -> None:
        for topic, obj, ns in out:
            cid = self._scene_ch.get(topic)
            if cid is None:
                name = SCENE_TOPICS[topic]
                cid = self._scene_ch[topic] = self.w.json_channel(topic, name, scene_schema(name), {"kind": "scene"})
            self.w.add_json(cid, obj, ns, ns)

    def _write_rejected(self, key: str, payload: bytes, recv_ns: int, idx: int, raw_cid: int, e: DecodeError) -> None:
        hdr = peek_header(payload)
        pub_ns = recv_ns
        if hdr is not None and hdr.timestamp_10us is not None:
            pub_ns = unix_ns_from_10us(hdr.timestamp_10us)
        self.w.add(raw_cid, payload, recv_ns, pub_ns, idx)
        per = self.rejected.setdefault(key, {})
        per[e.reason] = per.get(e.reason, 0) + 1
        sysid = hdr.sysid if hdr is not None else None
        self.w.add_json(self._rej_ch, {"key": key, "index": idx, "reason": e.reason, "detail": e.detail,
                                       "sysid": sysid}, recv_ns, pub_ns, idx)
        if self.json_view:
            obj: dict[str, Any] = {"_msg": mcap_io.MESSAGE_NAME.get(hdr.msgid, "?") if hdr else "?",
                                   "_error": {"reason": e.reason, "detail": e.detail}}
            if hdr is not None:
                obj["_mavlink"] = mcap_io.header_to_json(hdr)
            msgid = hdr.msgid if hdr is not None and hdr.msgid in mcap_io.MESSAGE_NAME else None
            self.w.add_json(self.w.view_channel(key, msgid), obj, recv_ns, pub_ns, idx)

    def write_alive(self, key: str, alive: bool, sysid: int | None, recv_ns: int) -> None:
        self.alive_events += 1
        self.w.add_json(self.w.alive_channel(key), {"alive": alive, "sysid": sysid, "key": key}, recv_ns, recv_ns,
                        self.alive_events)

    def stats(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "per_key": dict(self.count),
            "rejected": sum(sum(v.values()) for v in self.rejected.values()),
            "rejected_by_key": {k: dict(v) for k, v in self.rejected.items()},
            "dropped": self.dropped,
            "alive_events": self.alive_events,
            "mcap_messages": self.w.messages,
            "flushes": self.w.flushes,
        }

    def agent_status(self) -> AgentStatus:
        """AGENT_STATUS of the recorder: frames recorded, rejected, lost, ring drops (as
        missed_deadlines), and as last_step the newest FORMATION_TICK step written: a lockstep
        world holds its clock when the log falls too far behind (``python -m world
        --recorder-window``)."""
        clip = lambda v: int(min(max(v, 0), 0xFFFFFFFF))  # noqa: E731
        return AgentStatus(FormationMode.OK, clip(self.frames), clip(sum(sum(v.values()) for v in self.rejected.values())),
                           clip(self.codec.counters()["lost"]), clip(self.bus.codec.tx_frames), clip(self.dropped),
                           clip(self.last_tick))

    def pump(self, timeout_s: float = 0.05) -> int:
        """Write what is queued (waiting up to ``timeout_s`` for the first sample); flush if due."""
        n = 0
        first = self.sub.get(timeout=timeout_s)
        if first is not None:
            self.write_sample(first.key, first.payload, first.recv_ns)
            n += 1
            if self.batch_s > 0:
                time.sleep(self.batch_s)  # let the rest of the burst queue up: one wake-up for all
        for s in self.sub.drain():
            self.write_sample(s.key, s.payload, s.recv_ns)
            n += 1
        for ev in self.alive_sub.drain():
            self.write_alive(ev.key, ev.alive, ev.sysid, ev.recv_ns)
        now = time.monotonic()
        if now - self._last_stats >= 1.0:
            self._last_stats = now
            self.w.add_json(self._stats_ch, self.stats(), time.time_ns())
        self.w.maybe_flush()
        return n

    def drain_all(self) -> None:
        for s in self.sub.drain():
            self.write_sample(s.key, s.payload, s.recv_ns)
        for ev in self.alive_sub.drain():
            self.write_alive(ev.key, ev.alive, ev.sysid, ev.recv_ns)
        if self.scene is not None:
            self._write_scene(self.scene.flush())


class _StopFlag:
    """Set from a signal handler, read by the loop. No lock on purpose: a threading.Event's set()
    takes a non-reentrant lock, and a second signal (Ctrl-C reaches the recorder both from the
    terminal's process group and from the launcher, microseconds apart) handled while the first
    handler holds it deadlocks the main thread, and the file is never finished (docs/log.md)."""

    why = ""
    flag = False

    def set_why(self, why: str) -> None:
        if not self.flag:
            self.why = why
        self.flag = True

    def is_set(self) -> bool:
        return self.flag


_STOP = _StopFlag()


def _on_signal(signum: int, frame: Any) -> None:
    _STOP.set_why(signal.Signals(signum).name)


def _parse_meta(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            die(f"--meta expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v
    return out


def scenario_metadata(sc: Any, source: str) -> dict[str, str]:
    return {"name": sc.name, "seed": str(sc.seed), "source": source, "json": json.dumps(to_dict(sc))}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.record", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, metavar="FILE", help="MCAP file to write")
    p.add_argument("--recover", metavar="CUT.mcap",
                   help="instead of recording: rewrite a cut log (killed recorder) into --out, finished and indexed")
    p.add_argument("--swarm", default="formation", help="swarm name (default formation)")
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="record this scenario in the metadata instead of fetching it from the world's queryable")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                   help="extra run metadata (repeatable; written in the 'launcher' metadata record)")
    p.add_argument("--flush-period", type=float, default=mcap_io.DEFAULT_FLUSH_PERIOD_S, metavar="S",
                   help="finish the chunk and flush the file this often (default 0.25 s: what a kill can lose)")
    p.add_argument("--chunk-size", type=int, default=mcap_io.DEFAULT_CHUNK_SIZE, metavar="BYTES",
                   help="maximum uncompressed chunk size (default 256 KiB)")
    p.add_argument("--batch-period", type=float, default=0.002, metavar="S",
                   help="after a frame wakes the recorder, let this long's frames queue up and take them "
                        "in one go (default 0.002 s: one wake-up per burst instead of per frame; a frame's "
                        "log time is when the recorder took it, at most about this much after it arrived)")
    p.add_argument("--no-json", action="store_true", help="do not write the decoded JSON view (raw frames only)")
    p.add_argument("--no-scene", action="store_true",
                   help="do not write the Foxglove scene (scene/tf, scene/entities, scene/formation: docs/foxglove.md)")
    p.add_argument("--scene-every", type=int, default=DEFAULT_SCENE_EVERY, metavar="N",
                   help=f"write the scene (transforms, SceneUpdate, errors) of every N-th step (default "
                        f"{DEFAULT_SCENE_EVERY}: 20 Hz at dt = 0.01 s; 1: every step)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds")
    p.add_argument("--stop-when-world-stops", action="store_true",
                   help="finish the file 1 s after the world reports STOPPED")
    add_common_args(p)
    return p


def _run(args: argparse.Namespace) -> int:
    key = signing_key(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    swarm = args.swarm
    try:
        keys.prefix(swarm)
    except ValueError as e:
        die(str(e))
    if args.scene_every < 1:
        die(f"--scene-every must be >= 1, got {args.scene_every}")
    if not args.batch_period >= 0:
        die(f"--batch-period must be >= 0 s, got {args.batch_period}")
    local_sc = None
    if args.scenario:
        try:
            local_sc = load(args.scenario)
        except ScenarioError as e:
            die(str(e))
    start_ns = time.time_ns()
    writer = mcap_io.LogWriter(out, chunk_size=args.chunk_size, flush_period_s=args.flush_period)
    try:
        writer.add_metadata("run", {
            "swarm": swarm,
            "start_time_ns": str(start_ns),
            "start_time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start_ns / 1e9)),
            "hostname": socket.gethostname(),
            "pid": str(os.getpid()),
            "argv": json.dumps(sys.argv),
            "signing": "on" if key is not None else "off",
            "flush_period_s": str(args.flush_period),
            "chunk_size": str(args.chunk_size),
        })
        writer.add_metadata("versions", package_versions())
        if args.meta:
            writer.add_metadata("launcher", _parse_meta(args.meta))
        if local_sc is not None:
            writer.add_metadata("scenario", scenario_metadata(local_sc, f"file:{args.scenario}"))
        with open_bus(args, keys.RECORDER_ID, key) as bus:
            scene = None if args.no_scene else SceneBuilder(local_sc, scene_every=args.scene_every)
            rec = Recorder(bus, writer, swarm, json_view=not args.no_json, batch_s=args.batch_period, scene=scene)
            world_status = bus.subscribe(keys.status(swarm, keys.WORLD_ID), maxlen=16)
            fetch = ScenarioInBackground(bus, keys.scenario(swarm)) if local_sc is None else None
            pub_status = bus.publisher(keys.status(swarm, keys.RECORDER_ID), block=False)
            hb = bus.start_heartbeat(keys.heartbeat(swarm, keys.RECORDER_ID), lambda: Heartbeat.ground(onboard=True))
            bus.alive(keys.alive(swarm, keys.RECORDER_ID))  # only now: every subscription is up
            hb.beat()  # the world admits a process on its token and a signed frame
            log.info("recording swarm %s to %s", swarm, out)
            t0 = time.monotonic()
            last_status = 0.0
            world_stopped_at: float | None = None
            have_scenario = local_sc is not None
            try:
                while not _STOP.is_set():
                    rec.pump(0.05)
                    now = time.monotonic()
                    payload = fetch.take() if not have_scenario and fetch is not None else None
                    if payload is not None:
                        have_scenario = True
                        try:
                            sc = from_msgpack(payload)
                            writer.add_metadata("scenario", scenario_metadata(sc, f"queryable:{keys.scenario(swarm)}"))
                            if scene is not None:
                                scene.set_scenario(sc)
                            log.info("scenario %s (seed %d) recorded in the metadata", sc.name, sc.seed)
                        except ScenarioError as e:
                            log.warning("scenario served on the bus is invalid: %s", e)
                    if now - last_status >= STATUS_PERIOD_S:
                        last_status = now
                        try:
                            pub_status.put(rec.agent_status())
                        except Exception as e:  # pragma: no cover
                            log.debug("status: %s", e)
                    if args.stop_when_world_stops and world_stopped_at is None:
                        if any(getattr(rx.msg, "mode", None) == FormationMode.STOPPED for rx in world_status.drain()):
                            world_stopped_at = now
                    if world_stopped_at is not None and now - world_stopped_at >= 1.0:
                        log.info("world stopped: finishing")
                        break
                    if args.duration is not None and now - t0 >= args.duration:
                        break
                if _STOP.is_set():
                    log.info("stopped by %s: finishing %s", _STOP.why, out)
            except StopRequested as e:
                log.info("stopped by %s: finishing %s", e, out)
            finally:
                if fetch is not None:
                    fetch.stop()
                rec.drain_all()
                st = rec.stats()
                st["end_time_ns"] = time.time_ns()
                writer.add_metadata("recorder.summary", st)
                log.info("recorded %d frames on %d keys (%d rejected, %d dropped) in %s",
                         st["frames"], len(st["per_key"]), st["rejected"], st["dropped"], out)
    finally:
        writer.finish()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s.%(msecs)03d recorder %(levelname)s %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)
    if args.recover:
        if Path(args.recover).resolve() == Path(args.out).resolve():
            die("--recover: --out must be a different file")
        if not Path(args.recover).is_file():
            die(f"no such file: {args.recover}")
        info = mcap_io.recover(args.recover, args.out)
        print(f"salvaged {info['messages']} messages on {info['channels']} channels "
              f"({info['metadata_records']} metadata records) from {args.recover} into {args.out}"
              + (f"; source stopped at: {info['stopped_at']}" if info["stopped_at"] else ""))
        return 0
    try:
        install_stop_handlers(args.exit_with_parent)
    except StopRequested:
        _STOP.set_why("parent gone")
    # a signal only sets a flag: the loop then finishes the file (never interrupted mid-record)
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    try:
        return _run(args)
    except StopRequested as e:  # a signal before the loop started: the file is finished by _run
        log.info("stopped by %s", e)
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
