"""MAVLink 2 signing: swarm keys, sender timestamps, receiver anti-replay.

Signature (MAVLink 2 spec): ``sha256(key + frame[:-6])[:6]`` over header, payload,
CRC, link id and a 48-bit timestamp in 10 us units since 2015-01-01 00:00 UTC.

Rules applied by :class:`ReplayGuard` (receiver side), **after** the HMAC has been
verified (pymavlink's ``MAVLink.check_signature`` records the stream timestamp *before*
comparing the HMAC, so a single forged frame with a future timestamp makes it reject
every later genuine frame of that stream; here a frame that fails the HMAC changes no
state at all):

* a stream is ``(link_id, sysid, compid)``;
* a new stream is accepted if its timestamp is at most 60 s behind the receiver's
  clock; the receiver's clock is the wall clock, so it starts at *now* (not 0) and old
  recorded frames of a new stream are refused. Unlike pymavlink, received timestamps
  do not advance the receiver's clock: one authenticated sender with a clock ahead
  must not make every other new stream look stale;
* afterwards a timestamp is accepted if it is newer than every timestamp seen on the
  stream, or, to tolerate reordering, if it is one of the last ``window`` (32) it has
  not seen yet and no more than 60 s old; anything else is a replay.

Clocks: the timestamps are each sender's wall clock, so they tie the hosts' clocks together. A
sender whose host clock is more than 60 s (``STALE_LIMIT_10US``) behind a receiver's is refused
by it, every frame (``stale_timestamp``; the codec's message says how far behind, so the log names
the cause); any amount ahead is accepted. docs/security.md has the measured tolerance.
``SenderClock(offset_10us)`` shifts a sender's clock, as a host whose clock is off would.

This module is pure (stdlib only). The codec in :mod:`protocol.mavlink` uses it.
"""

from __future__ import annotations

import bisect
import hashlib
import logging
import os
import secrets
import time
from pathlib import Path

log = logging.getLogger(__name__)

KEY_LEN = 32
MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
TIMESTAMP_MAX = (1 << 48) - 1
STALE_LIMIT_10US = 60 * 100_000  # one minute, as in the MAVLink spec and pymavlink


def now_10us() -> int:
    """Current time as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
    return (time.time_ns() // 10_000) - MAVLINK_EPOCH_UNIX_S * 100_000


def unix_ns_from_10us(ts_10us: int) -> int:
    """A signing timestamp (10 us units since 2015-01-01) as ns since the Unix epoch."""
    return (int(ts_10us) + MAVLINK_EPOCH_UNIX_S * 100_000) * 10_000


def check_key(key: bytes) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
        raise ValueError(f"a MAVLink signing key is {KEY_LEN} bytes (got {type(key).__name__} of length {len(key) if hasattr(key, '__len__') else '?'})")
    return bytes(key)


def key_from_passphrase(passphrase: str) -> bytes:
    """sha256 of a passphrase, as MAVProxy's ``signing setup`` and QGroundControl derive keys."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def generate_key() -> bytes:
    return secrets.token_bytes(KEY_LEN)


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a key file: 32 raw bytes, or 64 hex digits (whitespace ignored)."""
    data = Path(path).read_bytes()
    if len(data) == KEY_LEN:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_LEN:
        raise ValueError(f"{path}: expected {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits")
    return key


def save_key(path: str | os.PathLike[str], key: bytes) -> None:
    """Write ``key`` as hex to a new file readable by its owner only (fails if it exists)."""
    check_key(key)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def load_or_create_key(path: str | os.PathLike[str]) -> bytes:
    """The swarm key at ``path``; for a local run, create it (random, mode 0600) if missing.

    Safe against two processes racing to create it: the loser reads the winner's file.
    """
    p = Path(path)
    if not p.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            save_key(p, generate_key())
            log.info("created signing key %s", p)
        except FileExistsError:
            pass
        # the creator may still be writing: wait briefly for a complete file
        for _ in range(100):
            if p.stat().st_size >= 2 * KEY_LEN:
                break
            time.sleep(0.01)
    return load_key(p)


class SenderClock:
    """Outgoing timestamps: strictly increasing, never behind the wall clock (plus
    ``offset_10us``: a test's stand-in for a host whose clock is off)."""

    __slots__ = ("_last", "_offset")

    def __init__(self, offset_10us: int = 0) -> None:
        self._last = 0
        self._offset = int(offset_10us)

    def next(self) -> int:
        t = now_10us() + self._offset
        if t <= self._last:
            t = self._last + 1
        self._last = t & TIMESTAMP_MAX
        return self._last


class ReplayGuard:
    """Receiver-side timestamp policy, called only for frames whose HMAC verified."""

    __slots__ = ("window", "_clock", "_local", "_streams")

    def __init__(self, window: int = 32, clock=now_10us) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self._clock = clock
        self._local = clock()  # the receiver's timestamp starts at now
        self._streams: dict[tuple[int, int, int], list[int]] = {}

    def check(self, stream: tuple[int, int, int], ts: int) -> str | None:
        """Return None and record ``ts`` if acceptable, else the reason (``replay``/``stale_timestamp``)."""
        recent = self._streams.get(stream)
        if recent is not None and ts > recent[-1]:
            # the usual case, a stream's next frame: newer than all it remembers, so neither a
            # replay nor stale (the receiver's clock only matters for new or out-of-order ones)
            recent.append(ts)
            if len(recent) > self.window:
                del recent[0]
            return None
        now = self._clock()
        if now > self._local:
            self._local = now
        if recent is None:
            if ts + STALE_LIMIT_10US < self._local:
                return "stale_timestamp"
            self._streams[stream] = [ts]
        elif ts > recent[-1]:
            recent.append(ts)
            if len(recent) > self.window:
                del recent[0]
        else:
            i = bisect.bisect_left(recent, ts)
            if i < len(recent) and recent[i] == ts:
                return "replay"
            if i == 0 and len(recent) >= self.window:
                return "replay"  # older than everything remembered: cannot tell, refuse
            if ts + STALE_LIMIT_10US < self._local:
                return "stale_timestamp"
            recent.insert(i, ts)
            if len(recent) > self.window:
                del recent[0]
        return None

    def forget(self, stream: tuple[int, int, int] | None = None) -> None:
        if stream is None:
            self._streams.clear()
        else:
            self._streams.pop(stream, None)
