"""Replay a recorded run onto the bus: the raw frames on their original keys, with their timing.

    python -m deploy.replay run.mcap [--speed 4] [--connect tcp/HOST:PORT] [--resign KEY-FILE]

Every frame of every raw (``mavlink2``) channel is published byte for byte on the key it was
recorded from, at its recorded receive time (``log_time``) relative to the first one, divided by
``--speed``. A consumer cannot tell the replay from the run on the wire (same keys, same bytes,
same order, same spacing).

Signing and replay protection: the frames carry the signing timestamps of the run. A receiver
accepts a new stream only if its timestamp is at most 60 s behind the receiver's clock
(:mod:`protocol.signing`), so a log older than about a minute is refused as ``stale_timestamp`` by
every signed consumer started now — as it should be: that is exactly a replay attack. Two ways to
replay to such a consumer:

- ``--resign KEY-FILE`` (recommended): rewrite each signed frame's timestamp to *now* (strictly
  increasing per stream) and recompute its HMAC with that key. Header, sequence number and payload
  are unchanged; only the 6-byte timestamp and the 6-byte HMAC differ. Consumers keep verifying.
- run the consumer with ``--no-signing`` (structure only, no authentication; debugging only).

Unsigned frames are always sent as recorded.

Liveliness: the recorded token events (``swarm/<s>/alive/<id>`` channels) are re-enacted at their
times — the replay declares each token when it appeared and withdraws it when it vanished — so a
consumer waiting for the world's or a robot's token sees it (``--no-liveliness`` to skip).
"""

from __future__ import annotations

import argparse
import json
import hashlib
import logging
import sys
import time
from pathlib import Path

from deploy import mcap_io
from protocol.cli import StopRequested, add_common_args, die, install_stop_handlers, open_bus
from protocol.mavlink import CRC_LEN, HEADER_LEN, IFLAG_SIGNED, SIGNATURE_LEN, STX_V2
from protocol.signing import load_key, now_10us

log = logging.getLogger("replay")

__all__ = ["resign_frame", "Resigner", "load_frames", "load_liveliness", "replay", "main"]

REPLAY_SYSID = 253  # the replay process's own bus identity (it sends no frames of its own)


def resign_frame(frame: bytes, key: bytes, timestamp_10us: int) -> bytes:
    """``frame`` with its signing timestamp replaced and its signature recomputed with ``key``.

    Unsigned or malformed frames are returned unchanged.
    """
    n = len(frame)
    if n < HEADER_LEN + CRC_LEN or frame[0] != STX_V2 or not frame[2] & IFLAG_SIGNED:
        return frame
    end = HEADER_LEN + frame[1] + CRC_LEN
    if n != end + SIGNATURE_LEN:
        return frame
    body = frame[: end + 1] + int(timestamp_10us).to_bytes(6, "little")
    return body + hashlib.sha256(key + body).digest()[:6]


class Resigner:
    """Fresh, strictly increasing timestamps per stream (link_id, sysid, compid)."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self._last: dict[tuple[int, int, int], int] = {}

    def __call__(self, frame: bytes) -> bytes:
        if len(frame) < HEADER_LEN + CRC_LEN or frame[0] != STX_V2 or not frame[2] & IFLAG_SIGNED:
            return frame
        end = HEADER_LEN + frame[1] + CRC_LEN
        if len(frame) != end + SIGNATURE_LEN:
            return frame
        stream = (frame[end], frame[5], frame[6])
        ts = max(now_10us(), self._last.get(stream, 0) + 1)
        self._last[stream] = ts
        return resign_frame(frame, self.key, ts)


def load_frames(path: str | Path, topics: list[str] | None = None) -> list[tuple[int, str, bytes]]:
    """(log_time_ns, key, frame) of every raw frame of the log, in log-time order (file order on ties)."""
    c = mcap_io.read_log(path)
    raw = {cid: ch.topic for cid, ch in c.channels.items() if mcap_io.is_raw_channel(ch)}
    out = [(m.log_time, raw[m.channel_id], bytes(m.data)) for m in c.messages if m.channel_id in raw
           and (topics is None or raw[m.channel_id] in topics)]
    out.sort(key=lambda t: t[0])  # stable: equal times keep file order
    return out


def load_liveliness(path: str | Path) -> list[tuple[int, str, bool]]:
    """(log_time_ns, token key, alive) of every recorded liveliness event, in time order."""
    c = mcap_io.read_log(path)
    ids = {cid: ch.topic for cid, ch in c.channels.items() if ch.metadata.get("kind") == "liveliness"}
    out = []
    for m in c.messages:
        if m.channel_id in ids:
            e = json.loads(bytes(m.data))
            out.append((m.log_time, ids[m.channel_id], bool(e.get("alive"))))
    out.sort(key=lambda t: t[0])
    return out


def replay(bus, frames: list[tuple[int, str, bytes]], speed: float = 1.0, resign: bytes | None = None,
           lead_s: float = 0.0, liveliness: list[tuple[int, str, bool]] | None = None) -> dict[str, int]:
    """Publish ``frames`` on ``bus`` with their recorded spacing / ``speed``. Returns counts per key.

    ``liveliness``: recorded token events, re-enacted at their times (token declared at an
    appearance, withdrawn at a disappearance; tokens still held at the end are withdrawn).
    Time zero is the first frame; tokens alive by then are declared before it (during ``lead_s``).
    """
    if not frames:
        return {}
    pubs = {}
    for _, key, _ in frames:
        if key not in pubs:
            pubs[key] = bus.raw_publisher(key)
    t0_log = frames[0][0]
    tokens: dict[str, object] = {}
    later: list[tuple[int, str, bool]] = []
    for t, k, a in liveliness or []:  # tokens alive when the first frame was sent: declared now
        if t > t0_log:
            later.append((t, k, a))
        elif a and k not in tokens:
            tokens[k] = bus.alive(k)
        elif not a and k in tokens:
            tokens.pop(k).undeclare()  # type: ignore[attr-defined]
    if lead_s > 0:
        time.sleep(lead_s)  # let the publishers' and tokens' declarations reach the subscribers
    rs = Resigner(resign) if resign is not None else None
    # one timeline: (time, order, key, payload); liveliness first on ties
    timeline: list[tuple[int, int, str, bytes | bool]] = [(t, 1, k, d) for t, k, d in frames]
    timeline += [(t, 0, k, a) for t, k, a in later]
    timeline.sort(key=lambda e: (e[0], e[1]))
    t0 = time.perf_counter()
    counts: dict[str, int] = {}
    try:
        for t_log, order, key, data in timeline:
            target = t0 + (t_log - t0_log) / 1e9 / speed
            delay = target - time.perf_counter()
            if delay > 0.002:
                time.sleep(delay - 0.001)
            while time.perf_counter() < target:
                pass
            if order == 0:
                if data and key not in tokens:
                    tokens[key] = bus.alive(key)
                elif not data and key in tokens:
                    tokens.pop(key).undeclare()  # type: ignore[attr-defined]
                continue
            pubs[key].put(rs(data) if rs is not None else data)  # type: ignore[arg-type]
            counts[key] = counts.get(key, 0) + 1
    finally:
        for tok in tokens.values():
            tok.undeclare()  # type: ignore[attr-defined]
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.replay", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mcap", help="a log written by deploy.record (finished or cut)")
    p.add_argument("--speed", type=float, default=1.0, help="time scale: 4 = four times faster (default 1)")
    p.add_argument("--resign", metavar="KEY-FILE",
                   help="re-sign every signed frame with fresh timestamps and this key (see above)")
    p.add_argument("--topic", action="append", default=None, metavar="KEY",
                   help="replay only this key (repeatable; default: every raw channel)")
    p.add_argument("--no-liveliness", action="store_true",
                   help="do not re-enact the recorded liveliness tokens (default: declare/withdraw them as recorded)")
    p.add_argument("--start-delay", type=float, default=0.5, metavar="S",
                   help="wait after declaring the publishers before the first frame (default 0.5 s)")
    add_common_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s.%(msecs)03d replay %(levelname)s %(message)s", datefmt="%H:%M:%S")
    if not (args.speed > 0):
        die(f"--speed must be positive, got {args.speed}")
    if not Path(args.mcap).is_file():
        die(f"no such file: {args.mcap}")
    key = None
    if args.resign:
        try:
            key = load_key(args.resign)
        except (OSError, ValueError) as e:
            die(f"bad --resign key file {args.resign}: {e}")
    install_stop_handlers(args.exit_with_parent)
    frames = load_frames(args.mcap, args.topic)
    if not frames:
        die(f"{args.mcap}: no raw frames to replay")
    span = (frames[-1][0] - frames[0][0]) / 1e9
    log.info("replaying %d frames on %d keys, %.2f s recorded, at x%g%s", len(frames),
             len({k for _, k, _ in frames}), span, args.speed, " (re-signed)" if key else "")
    try:
        # The replay publishes only others' frames as they are; its own codec never signs anything.
        quiet = logging.getLogger("protocol.mavlink")
        level = quiet.level
        quiet.setLevel(logging.ERROR)  # no "signing is OFF" warning: this codec never encodes
        try:
            bus = open_bus(args, REPLAY_SYSID, None)
        finally:
            quiet.setLevel(level)
        with bus:
            t = time.perf_counter()
            alive = [] if args.no_liveliness or args.topic else load_liveliness(args.mcap)
            counts = replay(bus, frames, args.speed, key, args.start_delay, alive)
            log.info("done: %d frames in %.2f s", sum(counts.values()), time.perf_counter() - t)
            time.sleep(0.2)  # let the last samples leave before the session closes
    except StopRequested as e:
        log.warning("stopped by %s", e)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
