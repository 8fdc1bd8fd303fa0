"""The typed, signed bus: MAVLink 2 frames of :mod:`protocol.messages` over any transport.

:class:`Bus` pairs this process's :class:`~protocol.mavlink.Codec` (encode, sign, verify, count
sequence numbers) with a :class:`~protocol.transport.base.Transport` (Zenoh between processes,
the memory hub within one), and does not know which it has:

* :meth:`Bus.publisher` encodes typed messages, one signed frame per sample;
* :meth:`Bus.subscribe` decodes on the transport's callback thread into a bounded
  :class:`~protocol.channel.Channel`; :meth:`Bus.inbox` decodes on the consumer's thread from the
  transport's own ring (the hot inputs of a step loop). Both are :class:`~protocol.channel.Mailbox`
  es. Rejected frames (bad signature, wrong sender, garbage) are counted per key, reason and
  sender and never raised into the loop; what a misconfigured sender causes is a WARNING naming
  it, the rest is logged at debug level (both rate-limited);
* liveliness tokens and watchers, queried blobs (the msgpack scenario), raw bytes for the
  recorder and replay, the 1 Hz HEARTBEAT, and the link counters.

Open it with ``with Bus.open(codec, ...) as bus:`` (Zenoh) or ``Bus(codec, transport)``; an
unclosed Zenoh session can hang the interpreter at exit.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

from protocol import keys as _keys
from protocol.endpoints import (AliveEvent, AliveToken, HeartbeatThread, Inbox, Publisher, RawPublisher, RawSample,
                                Received, Subscription, _LinkStats)
from protocol.errors import DecodeError, ProtocolError
from protocol.mavlink import Codec, split_frames
from protocol.messages import Heartbeat, Message
from protocol.transport.base import Handle, QueryError, Sample, Transport

log = logging.getLogger(__name__)

_tnew = tuple.__new__  # builds NamedTuples without a Python-level __new__ frame

WARN_REASONS = frozenset({"bad_signature", "unsigned", "wrong_sender", "stale_timestamp"})
"""Rejects that name a misconfigured or forging sender: logged as WARNINGs (see Bus._log_reject)."""

RAW_RING_FRAMES = 1 << 17
"""Default ring of :meth:`Bus.inbox_raw` (the recorder's), in frames."""


# --------------------------------------------------------------------------- bus


class Bus:
    """A transport plus the Codec of this process. Use as a context manager."""

    def __init__(self, codec: Codec, transport: Transport) -> None:
        self.codec = codec
        self.transport = transport
        self._tx_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._stats: dict[str, _LinkStats] = {}
        self._stats_lock = threading.Lock()
        self._closeables: list[Any] = []  # everything with undeclare() or close(), closed in reverse
        self._last_log: dict[tuple, float] = {}
        self._warn_counts: dict[tuple, int] = {}
        self._closed = False

    @classmethod
    def open(cls, codec: Codec, config: Any = None, **config_kwargs: Any) -> "Bus":
        """A Bus on a new Zenoh session from ``config`` or :func:`~protocol.transport.zenoh_transport.make_config`
        ``(**config_kwargs)``."""
        from protocol.transport.zenoh_transport import ZenohTransport

        return cls(codec, ZenohTransport.open(config, **config_kwargs))

    def _keep(self, obj: Any) -> Any:
        self._closeables.append(obj)
        return obj

    def _link(self, key: str) -> _LinkStats:
        with self._stats_lock:
            st = self._stats.get(key)
            if st is None:
                st = self._stats[key] = _LinkStats()
            return st

    def _log_reject(self, key: str, sender: int, reason: str, text: str) -> None:
        """A rejected frame: a WARNING for what a misconfigured or hostile sender causes (bad
        signature, unsigned, wrong sender), at once and then at most every 5 s per sender and
        reason with the count since; DEBUG at most once a second per key and reason for the rest
        (garbage, loss-related and replay rejects)."""
        now = time.monotonic()
        if reason in WARN_REASONS:
            k: tuple = (sender, reason)
            n = self._warn_counts.get(k, 0) + 1
            self._warn_counts[k] = n
            if now - self._last_log.get(k, -1e9) >= 5.0:
                self._last_log[k] = now
                self._warn_counts[k] = 0
                log.warning("rejecting frames from sysid %d: %s (%d since the last warning; e.g. %s)",
                            sender, reason, n, text)
            return
        k = (key, reason)
        if now - self._last_log.get(k, -1e9) >= 1.0:
            self._last_log[k] = now
            log.debug("rejected frame on %s: %s", key, text)

    def _reject(self, stats: _LinkStats, key: str, data: bytes, e: DecodeError, where: str) -> None:
        """Count a rejected frame on ``key`` by reason and sender, and log it (rate-limited)."""
        sender = data[5] if len(data) > 5 else -1
        with stats.lock:
            stats.rejected[e.reason] = stats.rejected.get(e.reason, 0) + 1
            per = stats.by_sender.setdefault(sender, {})
            per[e.reason] = per.get(e.reason, 0) + 1
        self._log_reject(key, sender, e.reason, f"{e} ({where}, {len(data)} bytes)")

    # ----------------------------------------------------------------- typed pub/sub
    def publisher(self, key: str, *, block: bool | None = None, express: bool = True, priority: int | None = None,
                  only_if_heard: bool = False) -> Publisher:
        """Typed publisher. ``block``: congestion control BLOCK rather than DROP; None (default):
        the stream's, from the transport's table (Zenoh: ``STREAM_QOS`` in
        protocol/transport/zenoh_transport.py: periodic streams drop, so that a dead link to one
        host never stalls the others; docs/hosts.md). ``express``: send at once, no batching.
        ``priority``: 1 (real time) .. 7 (background); None: the stream's.
        ``only_if_heard``: see :class:`Publisher`."""
        tx = self.transport.sender(key, block=block, express=express, priority=priority)
        return self._keep(Publisher(self, key, tx, self._link(key), only_if_heard))

    def put(self, key: str, msg: Message) -> bytes:
        """One-off typed put (declare a :meth:`publisher` for anything periodic)."""
        with self._tx_lock:
            frame = self.codec.encode(msg, key)
            self.transport.put(key, frame)
        st = self._link(key)
        with st.lock:
            st.tx += 1
        return frame

    def subscribe(self, key: str, maxlen: int = 64, *, expected_sender: int | tuple[int, int] | None | str = "auto",
                  types: tuple[type, ...] | None = None) -> Subscription:
        """Decode every sample on ``key`` (wildcards allowed) into a bounded channel of :class:`Received`.

        ``expected_sender``: ``"auto"`` (default) derives it from each sample's concrete key
        with :func:`protocol.keys.expected_sender` (a ``cmd`` sample on robot 3's key must
        come from sysid 3; bearings from the world); an int / (sysid, compid) fixes it; None
        accepts any authenticated sender. ``types``: accept only these message classes
        (others counted as ``wrong_type``).
        """
        sub = Subscription(key, maxlen)
        decode = self._decoder(key, expected_sender, types)
        push = sub.push

        def on_sample(s: Sample) -> None:
            item = decode(s)
            if item is not None:
                push(item)

        sub.handle = self.transport.subscribe(key, on_sample)
        return self._keep(sub)

    def _decoder(self, key: str, expected_sender: int | tuple[int, int] | None | str,
                 types: tuple[type, ...] | None) -> Callable[[Sample], Received | None]:
        """``decode(sample)``: the sample as a :class:`Received`, or None if rejected (counted per
        key, reason and sender; logged at debug level, rate-limited)."""
        stats = self._link(key)
        codec = self.codec
        rx_lock = self._rx_lock
        auto = expected_sender == "auto"
        sender_cache: dict[str, int | None] = {}

        def decode(sample: Sample) -> Received | None:
            k, data = sample
            if auto:
                exp = sender_cache.get(k, -1)
                if exp == -1:
                    try:
                        exp = _keys.expected_sender(k)
                    except ValueError:
                        exp = None
                    sender_cache[k] = exp
            else:
                exp = expected_sender  # type: ignore[assignment]
            try:
                with rx_lock:
                    # sequence and replay state per (subscription, concrete key): the sender
                    # numbers each key separately, and overlapping subscriptions each get
                    # every genuine sample once
                    out = codec.decode(data, exp, k if k == key else f"{key}|{k}")
                if types is not None and not isinstance(out.msg, types):
                    raise DecodeError("wrong_type", f"{type(out.msg).__name__} not in {[t.__name__ for t in types]}")
            except DecodeError as e:
                self._reject(stats, key, data, e, f"key {k}")
                return None
            with stats.lock:
                stats.rx += 1
            return _tnew(Received, (k, out[0], out[1], time.time_ns()))

        return decode

    def inbox(self, key: str, maxlen: int = 256, *, expected_sender: int | tuple[int, int] | None | str = "auto",
              types: tuple[type, ...] | None = None) -> Inbox:
        """Like :meth:`subscribe`, but the samples wait in the transport's ring and are decoded on
        the consumer's thread when it takes them: for the hot inputs of a step loop."""
        rx = self.transport.receiver(key, maxlen)
        return self._keep(Inbox(key, rx, self._decoder(key, expected_sender, types)))

    # ----------------------------------------------------------------- raw bytes
    def raw_publisher(self, key: str, *, block: bool | None = None, express: bool = True) -> RawPublisher:
        tx = self.transport.sender(key, block=block, express=express)
        return self._keep(RawPublisher(key, tx, self._link(key)))

    def put_raw(self, key: str, payload: bytes) -> None:
        self.transport.put(key, payload)
        st = self._link(key)
        with st.lock:
            st.tx += 1

    def subscribe_raw(self, key: str, maxlen: int = 4096) -> Subscription:
        """Every sample on ``key`` as a :class:`RawSample`, undecoded, via the callback thread."""
        sub = Subscription(key, maxlen)
        stats = self._link(key)

        def on_sample(s: Sample) -> None:
            with stats.lock:
                stats.rx += 1
            sub.push(_tnew(RawSample, (s[0], s[1], time.time_ns())))

        sub.handle = self.transport.subscribe(key, on_sample)
        return self._keep(sub)

    def inbox_raw(self, key: str, maxlen: int = RAW_RING_FRAMES) -> Inbox:
        """Every sample on ``key`` as a :class:`RawSample`, undecoded, waiting in the transport's
        ring until the consumer takes it (the recorder; ``recv_ns`` is when it took the sample).
        A full ring drops the oldest samples, which the consumer's sequence counters show as lost."""
        stats = self._link(key)
        time_ns = time.time_ns

        def take(s: Sample) -> RawSample:
            stats.rx += 1  # only the consumer's thread writes it
            return _tnew(RawSample, (s[0], s[1], time_ns()))

        return self._keep(Inbox(key, self.transport.receiver(key, maxlen), take))

    # ----------------------------------------------------------------- liveliness
    def alive(self, key: str) -> AliveToken:
        """Declare a liveliness token (``keys.alive(swarm, sysid)``); withdraw with ``undeclare``."""
        return self._keep(AliveToken(key, self.transport.declare_token(key)))

    def watch_alive(self, key: str, maxlen: int = 256, *, history: bool = True) -> Subscription:
        """:class:`AliveEvent` s of tokens matching ``key`` (e.g. ``keys.all_alive(swarm)``).

        ``history``: also report tokens that already exist when the watch starts.
        """
        sub = Subscription(key, maxlen)

        def on_token(k: str, alive: bool) -> None:
            try:
                sysid = _keys.parse(k).sysid
            except ValueError:
                sysid = None
            sub.push(AliveEvent(k, alive, sysid, time.time_ns()))

        sub.handle = self.transport.watch_tokens(key, on_token, history=history)
        return self._keep(sub)

    def alive_now(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the tokens alive now that match ``key`` (a liveliness query)."""
        return self.transport.tokens(key, timeout_s)

    # ----------------------------------------------------------------- queryable bytes
    def serve_bytes(self, key: str, payload_fn: Callable[[], bytes]) -> Handle:
        """Answer every query on ``key`` with ``payload_fn()`` (e.g. the msgpack scenario)."""
        return self._keep(self.transport.queryable(key, payload_fn))

    def fetch_bytes(self, key: str, timeout_s: float = 5.0, *, retry_until_s: float | None = None) -> bytes:
        """Query ``key`` and return the first successful reply's bytes.

        ``retry_until_s``: keep retrying (the server may not be up yet) for that long.
        Raises TimeoutError if nothing answered.
        """
        deadline = time.monotonic() + (retry_until_s if retry_until_s is not None else 0.0)
        while True:
            try:
                return self.transport.query(key, timeout_s)
            except QueryError as e:
                last_err = str(e)
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no answer for {key} within {timeout_s} s: {last_err}")
            time.sleep(0.05)

    def fetch_frames(self, key: str, timeout_s: float, *, expected_sender: int | None | str = "auto",
                     types: tuple[type, ...] | None = None, retry_until_s: float | None = None) -> list[Received]:
        """Query ``key`` for a concatenation of frames (a robot's command history) and decode them.

        The frames were signed when first sent, so they are checked with a codec of their own (this
        process's key, a fresh anti-replay state: an archived frame is authentic if its signature
        holds and it is at most 60 s old); rejected ones are counted on ``key`` and logged as any
        reject. ``retry_until_s``: as :meth:`fetch_bytes`. Raises TimeoutError if nobody answered."""
        data = self.fetch_bytes(key, timeout_s, retry_until_s=retry_until_s)
        c = self.codec
        archive = Codec(c.sysid, c.compid, c.key, accept_unsigned=c.accept_unsigned)
        exp = _keys.expected_sender(key) if expected_sender == "auto" else expected_sender
        stats = self._link(key)
        now = time.time_ns()
        out: list[Received] = []
        for frame in split_frames(data):
            try:
                d = archive.decode(frame, exp)
                if types is not None and not isinstance(d.msg, types):
                    raise DecodeError("wrong_type", f"{type(d.msg).__name__} not in {[t.__name__ for t in types]}")
            except DecodeError as e:
                self._reject(stats, key, frame, e, f"history {key}")
                continue
            out.append(_tnew(Received, (key, d.header, d.msg, now)))
        with stats.lock:
            stats.rx += len(out)
        return out

    # ----------------------------------------------------------------- heartbeat
    def start_heartbeat(self, key: str, make: Callable[[], Heartbeat], period_s: float = 1.0) -> HeartbeatThread:
        """Send ``make()`` on ``key`` every ``period_s`` (MAVLink convention: 1 Hz)."""
        return self._keep(HeartbeatThread(self.publisher(key, block=False), make, period_s))

    # ----------------------------------------------------------------- counters
    def counters(self) -> dict[str, Any]:
        """Per key: tx, rx, rejected (total, by reason, by sender), dropped (ring overflow),
        lost/duplicated/reordered (sequence numbers); plus the codec's totals and per-sender
        sequence counters."""
        with self._stats_lock:
            links = {k: v.as_dict() for k, v in self._stats.items()}
        for c in self._closeables:
            if isinstance(c, (Subscription, Inbox)) and c.key in links:
                links[c.key]["dropped"] = links[c.key].get("dropped", 0) + c.dropped
        with self._rx_lock, self._tx_lock:
            codec = self.codec.counters()
            seq = self.codec.seq.counters()
        for link in links.values():
            link.setdefault("lost", 0)
            link.setdefault("duplicated", 0)
            link.setdefault("reordered", 0)
        # sequence counters are kept per (subscription key | concrete key, sysid, compid)
        for stream, c in seq.items():
            ch = stream[0] if len(stream) == 3 else None
            if not isinstance(ch, str):
                continue
            sub_key = ch.split("|", 1)[0]
            if sub_key in links:
                for k in ("lost", "duplicated", "reordered"):
                    links[sub_key][k] += c[k]
        return {"links": links, "codec": codec}

    # ----------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for c in reversed(self._closeables):
            try:
                (c.close if isinstance(c, (Subscription, Inbox)) else c.undeclare)()
            except Exception as e:
                log.debug("closing %r: %s", c, e)
        self._closeables.clear()
        self.transport.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "AliveEvent",
    "AliveToken",
    "Bus",
    "HeartbeatThread",
    "Inbox",
    "ProtocolError",
    "Publisher",
    "RawPublisher",
    "RawSample",
    "RAW_RING_FRAMES",
    "Received",
    "Subscription",
]
