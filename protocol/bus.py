"""Thin typed layer over ``zenoh.Session`` (eclipse-zenoh 1.10).

* :func:`make_config` builds a Zenoh config: the embedded default is a peer on
  127.0.0.1 with multicast scouting off; listen/connect endpoints, mode
  (peer/client/router), a lease and a config file are options.
* :meth:`Bus.publisher` encodes typed messages with the :class:`~protocol.mavlink.Codec`
  (one signed MAVLink 2 frame per sample).
* :meth:`Bus.subscribe` decodes each sample on Zenoh's callback thread and puts it in a
  bounded :class:`Channel` (drops the oldest when full, counted); the caller's loop
  drains it, or blocks in :meth:`Channel.get`/:meth:`Channel.wait` with a timeout (the
  lockstep loop). Decode errors are counted per key and sender, logged at debug level
  (rate-limited) and never raised into the loop.
* liveliness tokens (:meth:`Bus.alive`) and watchers (:meth:`Bus.watch_alive`) whose
  PUT/DELETE events go into a Channel; :meth:`Bus.serve_bytes` / :meth:`Bus.fetch_bytes`
  for opaque blobs (the msgpack scenario); raw byte publish/subscribe for the
  recorder and replay; :meth:`Bus.start_heartbeat` for the 1 Hz HEARTBEAT.

Open it with ``with Bus.open(codec, ...) as bus:`` — an unclosed Zenoh session can hang
the interpreter at exit.

Importing this module sets ``ZENOH_RUNTIME`` (unless the environment already has it) to
:data:`ZENOH_RUNTIME_DEFAULT`, before Zenoh starts its runtimes: see there why.
"""

from __future__ import annotations

import collections
import json
import os
import logging
import queue
import threading
import time
from typing import Any, Callable, Generic, NamedTuple, Sequence, TypeVar

ZENOH_RUNTIME_DEFAULT = "(rx: (handover: net), acc: (handover: net), net: (worker_threads: 1))"
"""Zenoh's runtime layout for this project's processes (RON, read by Zenoh when its runtimes
start; an explicit ``ZENOH_RUNTIME`` in the environment wins). Zenoh's default reads a link's
socket on one runtime (``net`` for links this process opened, ``acc`` for links it accepted)
and hands each batch to another (``rx``, two workers), so every received message wakes two or
three Rust threads; on this project's 2-core VM a thread wake-up costs 10-30 us. With ``rx``
and ``acc`` handed over to a single ``net`` worker the thread that is woken by the socket
also delivers the sample: a received message costs 40 instead of 67 us of CPU, and the
paper scenario in lockstep runs ~10 % faster (docs/processes.md). ``tx`` stays separate
(handing it over too was slower: the publisher's thread then waits for the reader)."""
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_DEFAULT)

import zenoh  # noqa: E402  (after ZENOH_RUNTIME is set)

from protocol import keys as _keys
from protocol.errors import DecodeError, ProtocolError
from protocol.mavlink import Codec, FrameHeader
from protocol.messages import Heartbeat, Message

log = logging.getLogger(__name__)

T = TypeVar("T")

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
_monotonic = time.monotonic
_tnew = tuple.__new__  # builds NamedTuples without a Python-level __new__ frame


# --------------------------------------------------------------------------- config


def make_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] | None = None,
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    lease_ms: int | None = None,
    keep_alive: int | None = None,
    config_file: str | None = None,
    connect_timeout_ms: int | None = 10_000,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config.

    Default (no file): ``mode`` peer listening on ``tcp/127.0.0.1:0`` (a free port),
    multicast scouting off, so nothing leaves the machine and runs do not find each
    other by accident; pass ``connect=["tcp/127.0.0.1:PORT"]`` to join a peer/router.
    Zenoh's shared-memory transport is off (it carries only payloads >= 3 KB).

    ``config_file``: start from a Zenoh JSON5 file (then only the explicitly given
    options override it). ``lease_ms``: ``transport/link/tx/lease`` — set it short
    (e.g. 1000) on processes that others must see disappear quickly when hung or
    partitioned (a killed process's token goes at once anyway).
    ``connect_timeout_ms``: how long opening keeps retrying the ``connect`` endpoints
    (retry every 50 ms growing to 1 s), so a client can start before its router; Zenoh's
    default for a client is to fail at once. None keeps Zenoh's defaults. ``extra``: more
    ``key -> value`` pairs for ``Config.insert_json5``.
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router (got {mode!r})")
    if config_file is not None:
        cfg = zenoh.Config.from_file(str(config_file))
        if listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        if listen is None:
            listen = [] if mode == "client" else [LOOPBACK_LISTEN]
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        # Zenoh's shared-memory transport only carries payloads of 3 KB or more; every frame
        # here is under 300 bytes, and with it on each put still pays for it: off, the paper
        # scenario in lockstep runs ~6 % faster (docs/processes.md).
        cfg.insert_json5("transport/shared_memory/enabled", "false")
    if connect and connect_timeout_ms is not None:
        cfg.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
        cfg.insert_json5(
            "connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2})
        )
    if lease_ms is not None:
        if lease_ms < 100:
            raise ValueError(f"lease_ms must be >= 100 (got {lease_ms})")
        cfg.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    if keep_alive is not None:
        cfg.insert_json5("transport/link/tx/keep_alive", json.dumps(int(keep_alive)))
    for k, v in (extra or {}).items():
        cfg.insert_json5(k, json.dumps(v))
    return cfg


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (for tests and local runs)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


# --------------------------------------------------------------------------- channel


class _Sleep:
    """Where a consumer thread sleeps until a producer wakes it: C-level primitives only.

    ``threading.Condition``/``Event`` are written in Python (a lock allocated per wait, a waiter
    list); a wake-up per received sample made them a visible part of a robot's step. Here a
    producer (holding the owner's lock) reads :attr:`sleepers` and puts one token per sleeper in a
    ``queue.SimpleQueue`` (C); a sleeper registers under the same lock before it blocks in
    ``SimpleQueue.get``, so no wake-up is lost. A token left over from an earlier wake-up can only
    cause an early return, which every caller loops over.
    """

    __slots__ = ("sleepers", "_tokens")

    def __init__(self) -> None:
        self.sleepers = 0
        self._tokens: queue.SimpleQueue[None] = queue.SimpleQueue()

    def wake(self, n: int) -> None:
        for _ in range(n):
            self._tokens.put(None)

    def sleep(self, timeout: float | None) -> None:
        try:
            self._tokens.get(True, timeout)
        except queue.Empty:
            pass


class Waker:
    """One wake-up shared by several channels: a loop that needs inputs from several keys sleeps
    until any of them receives something (``wait``), then drains them all."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._flag = False
        self._sleep = _Sleep()

    def set(self) -> None:
        with self._lock:
            self._flag = True
            n = self._sleep.sleepers
        if n:
            self._sleep.wake(n)

    def wait(self, timeout: float | None = None) -> bool:
        """True if something arrived since the last wait (or within ``timeout``)."""
        deadline = None if timeout is None else _monotonic() + timeout
        sl = self._sleep
        while True:
            with self._lock:
                if self._flag:
                    self._flag = False
                    return True
                remaining = None if deadline is None else deadline - _monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                sl.sleepers += 1
            sl.sleep(remaining)
            with self._lock:
                sl.sleepers -= 1


class Channel(Generic[T]):
    """Bounded thread-safe ring: producers (Zenoh threads) ``push``, one loop consumes.

    When full, the oldest item is dropped and counted in :attr:`dropped`. An optional
    :class:`Waker` is set on every push (to wait on several channels at once).
    """

    def __init__(self, maxlen: int, waker: Waker | None = None) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1 (got {maxlen})")
        self.maxlen = maxlen
        self.waker = waker
        self._q: collections.deque[T] = collections.deque()
        self._lock = threading.Lock()
        self._sleep = _Sleep()
        self._want = 1  # how many queued items wake the sleeping consumer (see wait(min_items=))
        self.dropped = 0
        self.pushed = 0
        self._closed = False

    def push(self, item: T) -> None:
        q = self._q
        with self._lock:
            if len(q) >= self.maxlen:
                q.popleft()
                self.dropped += 1
            q.append(item)
            self.pushed += 1
            n = self._sleep.sleepers if len(q) >= self._want else 0
        if n:
            self._sleep.wake(n)
        if self.waker is not None:
            self.waker.set()

    def _await(self, timeout: float | None, want: int = 1) -> bool:
        """Sleep until ``want`` items are queued (True) or timeout / closed (False). Caller holds no lock."""
        deadline = None if timeout is None else _monotonic() + timeout
        sl = self._sleep
        q = self._q
        while True:
            with self._lock:
                if len(q) >= want:
                    return True
                if self._closed:
                    return False
                remaining = None if deadline is None else deadline - _monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                sl.sleepers += 1
                self._want = want
            sl.sleep(remaining)
            with self._lock:
                sl.sleepers -= 1
                self._want = 1

    def get(self, timeout: float | None = None) -> T | None:
        """Oldest item; wait up to ``timeout`` s (None: forever, 0: don't wait). None on timeout."""
        q = self._q
        while True:
            with self._lock:
                if q:
                    return q.popleft()
                if timeout == 0 or self._closed:
                    return None
            if not self._await(timeout):
                with self._lock:
                    return q.popleft() if q else None

    def wait(self, timeout: float | None = None, min_items: int = 1) -> bool:
        """True as soon as ``min_items`` items (default 1) are queued, False on timeout (or when
        closed). A loop that needs n more items (the world: the commands still missing for this
        step) sleeps through the first n - 1 arrivals instead of waking for each."""
        if len(self._q) >= min_items:
            return True
        return self._await(timeout, max(1, min_items))

    def ready(self) -> bool:
        """True if an item is queued. No lock (a deque's truth value is atomic under the GIL):
        a loop that checks a rarely used channel every step calls this before ``drain()``."""
        return bool(self._q)

    def drain(self) -> list[T]:
        """Every queued item, oldest first, without waiting."""
        with self._lock:
            out = list(self._q)
            self._q.clear()
            return out

    def latest(self) -> T | None:
        """Newest item, discarding older ones (zero-order hold)."""
        with self._lock:
            if not self._q:
                return None
            item = self._q[-1]
            self._q.clear()
            return item

    def close(self) -> None:
        with self._lock:
            self._closed = True
            n = self._sleep.sleepers
        self._sleep.wake(n)

    def __len__(self) -> int:
        with self._lock:
            return len(self._q)


# --------------------------------------------------------------------------- items


class Received(NamedTuple):
    """A decoded sample: the concrete key it came on, the frame header, the message."""

    key: str
    header: FrameHeader
    msg: Message
    recv_ns: int


class RawSample(NamedTuple):
    """An undecoded sample (recorder / replay)."""

    key: str
    payload: bytes
    recv_ns: int


class AliveEvent(NamedTuple):
    """A liveliness token appeared (``alive=True``, Zenoh PUT) or vanished (DELETE)."""

    key: str
    alive: bool
    sysid: int | None
    recv_ns: int


class _LinkStats:
    __slots__ = ("tx", "rx", "rejected", "by_sender", "lock")

    def __init__(self) -> None:
        self.tx = 0
        self.rx = 0
        self.rejected: dict[str, int] = {}
        self.by_sender: dict[int, dict[str, int]] = {}
        self.lock = threading.Lock()

    def as_dict(self) -> dict[str, Any]:
        with self.lock:
            return {
                "tx": self.tx,
                "rx": self.rx,
                "rejected": sum(self.rejected.values()),
                "rejected_by_reason": dict(self.rejected),
                "rejected_by_sender": {str(k): dict(v) for k, v in self.by_sender.items()},
            }


# --------------------------------------------------------------------------- handles


class Publisher:
    """Typed publisher on one key: ``put(msg)`` encodes, signs and sends one frame.

    ``only_if_heard``: while no subscriber matches the key (Zenoh's matching status, kept by a
    listener), ``put`` does nothing and returns None: no encoding, signing or sequence number is
    spent on a frame nobody receives (the world's truth and tick and the robots' estimates in a run
    without a recorder). Counted in :attr:`unheard`. A listener keeps :attr:`heard`; when it says
    nobody, :meth:`wanted` asks Zenoh's current matching status (the routing state Zenoh itself
    delivers by; at most every 0.1 s) before skipping. (Frames missing at the start of a logged run
    were Zenoh peers not yet linked to the recorder, which the world's ``--settle`` waits for.)
    Callers that want to skip building the message ask :meth:`wanted` first.
    """

    def __init__(self, bus: "Bus", key: str, zpub: Any, stats: _LinkStats, only_if_heard: bool = False) -> None:
        self._bus = bus
        self.key = key
        self._pub = zpub
        self._stats = stats
        self.heard = True
        self.unheard = 0
        self._listener = None
        self._checked = -1e18  # when wanted() last asked Zenoh's matching status
        if only_if_heard:
            def on_match(status: Any) -> None:
                self.heard = bool(status.matching)

            self._listener = zpub.declare_matching_listener(zenoh.handlers.Callback(on_match, indirect=False))
            self.heard = bool(zpub.matching_status.matching)

    def wanted(self) -> bool:
        """True if a put now would be sent (always, unless ``only_if_heard`` and nobody listens)."""
        if self.heard:
            return True
        # the listener's flag says nobody: ask Zenoh's current state (a late or out-of-order
        # listener event cannot leave it stale) at most every 0.1 s, it costs as much as a put
        now = _monotonic()
        if now - self._checked >= 0.1:
            self._checked = now
            if self._pub.matching_status.matching:
                self.heard = True
                return True
        return False

    def put(self, msg: Message) -> bytes | None:
        """Encode and send ``msg``; returns the frame sent (None if not heard, see above).
        EncodeError on a bad message."""
        if not self.heard and not self.wanted():
            self.unheard += 1
            return None
        with self._bus._tx_lock:
            frame = self._bus.codec.encode(msg, self.key)
            self._pub.put(frame)
        with self._stats.lock:
            self._stats.tx += 1
        return frame

    def undeclare(self) -> None:
        if self._listener is not None:
            try:
                self._listener.undeclare()
            except Exception:
                pass
        self._pub.undeclare()


class RawPublisher:
    """Publisher of opaque bytes (replay of recorded frames)."""

    def __init__(self, key: str, zpub: Any, stats: _LinkStats) -> None:
        self.key = key
        self._pub = zpub
        self._stats = stats

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)
        with self._stats.lock:
            self._stats.tx += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class Subscription(Channel[T]):
    """A :class:`Channel` fed by a Zenoh subscriber; ``close()`` undeclares it."""

    def __init__(self, key: str, maxlen: int, waker: Waker | None = None) -> None:
        super().__init__(maxlen, waker)
        self.key = key
        self._zsub: Any = None

    def close(self) -> None:
        super().close()
        if self._zsub is not None:
            try:
                self._zsub.undeclare()
            except Exception:  # session already closed
                pass
            self._zsub = None



_WAKE_LEN = 8  # shorter than any MAVLink 2 frame (12 bytes at least)

RAW_RING_FRAMES = 1 << 17
"""Default ring of :meth:`Bus.inbox_raw` (the recorder's), in frames."""


def _wake_key(key: str) -> str:
    """A concrete key matched by ``key`` (its wildcard chunks replaced): where an Inbox's alarm
    puts the session-local wake-up sample that ends a blocking receive."""
    return "/".join("_wake_" if ("*" in c or "$" in c) else c for c in key.split("/"))


class Inbox:
    """Decoded samples of one key, received on the consumer's own thread.

    Zenoh keeps the samples in a ``RingChannel`` (``maxlen``; when full the oldest are dropped,
    which the receiver's sequence counters report as lost); :meth:`get`/:meth:`wait` block in
    Zenoh's ``recv()`` (the GIL released, signals still handled). zenoh-python has no receive
    with a timeout, so a timeout is an alarm: the Bus's alarm thread puts a wake-up sample on
    this key with ``Locality.SESSION_LOCAL`` (it never leaves the process) when the deadline
    passes. The wake-up's payload is an 8-byte random token of this Inbox (no MAVLink frame is
    that short): anything else, empty samples from elsewhere included, is decoded and, if bad,
    rejected and counted like any frame.
    The same interface as :class:`Channel` (``get``, ``wait``, ``ready``, ``drain``, ``latest``).
    """

    def __init__(self, bus: "Bus", key: str, maxlen: int, decode: Callable[[Any], "Received | None"],
                 alarm: "_Alarm") -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1 (got {maxlen})")
        self.key = key
        self.maxlen = maxlen
        self.dropped = 0  # ring overflows are not visible here: the sequence counters show them as lost
        self.pushed = 0
        self._decode = decode
        self._buf: collections.deque[Received] = collections.deque()
        self._deadline: float | None = None
        self._closed = False
        self._alarm = alarm
        self._token = os.urandom(_WAKE_LEN)
        self._h = bus.session.declare_subscriber(key, zenoh.handlers.RingChannel(maxlen))
        self._wake_pub = bus.session.declare_publisher(
            _wake_key(key), allowed_destination=zenoh.Locality.SESSION_LOCAL,
            congestion_control=zenoh.CongestionControl.DROP)
        alarm.add(self)

    # ---- receiving ---------------------------------------------------------------------------
    def _take(self, sample: Any) -> None:
        p = sample.payload
        if len(p) == _WAKE_LEN and p.to_bytes() == self._token:  # the alarm's wake-up
            return
        item = self._decode(sample)
        if item is not None:
            self.pushed += 1
            self._buf.append(item)

    def _pull(self) -> None:
        """Decode everything Zenoh holds for us, without blocking."""
        h = self._h
        if h is None:  # closed
            return
        while True:
            try:
                s = h.try_recv()
            except zenoh.ZError:  # undeclared
                self._closed = True
                return
            if s is None:
                return
            self._take(s)

    def _block(self, deadline: float | None) -> None:
        """One blocking receive: returns after a sample (maybe the alarm's) or at ``deadline``."""
        if deadline is not None:
            self._alarm.arm(self, deadline)
        try:
            s = self._h.recv()  # a signal handler's exception (Ctrl-C, SIGTERM) comes out of here
        except zenoh.ZError:  # undeclared
            self._closed = True
            return
        finally:
            self._deadline = None
        self._take(s)

    def _fill(self, timeout: float | None, n: int) -> bool:
        buf = self._buf
        if len(buf) < n:
            self._pull()
        if len(buf) >= n:
            return True
        if timeout == 0 or self._closed:
            return False
        deadline = None if timeout is None else _monotonic() + timeout
        while True:
            self._block(deadline)
            if len(buf) >= n:
                return True
            if self._closed or (deadline is not None and _monotonic() >= deadline):
                self._pull()
                return len(buf) >= n

    def get(self, timeout: float | None = None) -> "Received | None":
        """Oldest item; wait up to ``timeout`` s (None: forever, 0: don't wait). None on timeout."""
        if self._buf or self._fill(timeout, 1):
            return self._buf.popleft()
        return None

    def wait(self, timeout: float | None = None, min_items: int = 1) -> bool:
        """True as soon as ``min_items`` items are ready, False on timeout (or when closed)."""
        return self._fill(timeout, max(1, min_items))

    def ready(self) -> bool:
        if not self._buf:
            self._pull()
        return bool(self._buf)

    def drain(self) -> "list[Received]":
        self._pull()
        out = list(self._buf)
        self._buf.clear()
        return out

    def latest(self) -> "Received | None":
        out = self.drain()
        return out[-1] if out else None

    def __len__(self) -> int:
        self._pull()
        return len(self._buf)

    # ---- alarm and lifecycle -----------------------------------------------------------------
    def _wake(self) -> None:
        try:
            self._wake_pub.put(self._token)
        except Exception:  # closing
            pass

    def close(self) -> None:
        if self._h is None:
            return
        self._closed = True
        self._alarm.remove(self)
        for z in (self._h, self._wake_pub):
            try:
                z.undeclare()
            except Exception:
                pass
        self._h = None


class _Alarm:
    """One daemon thread per Bus that ends the blocking receives of Inboxes at their deadlines.

    A consumer arms its deadline before it blocks (a store and a comparison under a lock; the
    thread is woken only if this deadline is earlier than the one it sleeps towards) and disarms
    it after. The thread sleeps to the earliest armed deadline and wakes the Inboxes past theirs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inboxes: list[Inbox] = []
        self._next = float("inf")
        self._q: queue.SimpleQueue[None] = queue.SimpleQueue()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="inbox-alarm", daemon=True)
        self._thread.start()

    def add(self, ib: Inbox) -> None:
        with self._lock:
            self._inboxes.append(ib)

    def remove(self, ib: Inbox) -> None:
        with self._lock:
            if ib in self._inboxes:
                self._inboxes.remove(ib)

    def arm(self, ib: Inbox, deadline: float) -> None:
        with self._lock:
            ib._deadline = deadline
            early = deadline < self._next
            if early:
                self._next = deadline
        if early:
            self._q.put(None)

    def _run(self) -> None:
        while True:
            with self._lock:
                if self._stopped:
                    return
                now = _monotonic()
                nxt = float("inf")
                due = []
                for ib in self._inboxes:
                    d = ib._deadline
                    if d is None:
                        continue
                    if d <= now:
                        ib._deadline = None
                        due.append(ib)
                    elif d < nxt:
                        nxt = d
                self._next = nxt
            for ib in due:
                ib._wake()
            try:
                self._q.get(True, None if nxt == float("inf") else max(0.0, nxt - _monotonic()))
            except queue.Empty:
                pass

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
        self._q.put(None)
        self._thread.join(timeout=2.0)


class AliveToken:
    """A declared liveliness token; context manager, ``undeclare()`` to withdraw it."""

    def __init__(self, key: str, token: Any) -> None:
        self.key = key
        self._token = token

    def undeclare(self) -> None:
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None

    def __enter__(self) -> "AliveToken":
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


class HeartbeatThread:
    """Publishes a HEARTBEAT every ``period_s`` from a daemon thread until ``stop()``."""

    def __init__(self, pub: Publisher, make: Callable[[], Heartbeat], period_s: float) -> None:
        self._pub = pub
        self._make = make
        self._period = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat {pub.key}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._pub.put(self._make())
            except Exception as e:  # session closing, bad message: never kill the process
                log.debug("heartbeat on %s failed: %s", self._pub.key, e)
            self._stop.wait(self._period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


# --------------------------------------------------------------------------- bus


class Bus:
    """A Zenoh session plus the Codec of this process. Use as a context manager."""

    def __init__(self, codec: Codec, session: zenoh.Session) -> None:
        self.codec = codec
        self.session = session
        self._tx_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._stats: dict[str, _LinkStats] = {}
        self._stats_lock = threading.Lock()
        self._closeables: list[Any] = []
        self._last_log: dict[tuple[str, str], float] = {}
        self._closed = False
        self._alarm: _Alarm | None = None

    @classmethod
    def open(
        cls,
        codec: Codec,
        config: zenoh.Config | None = None,
        **config_kwargs: Any,
    ) -> "Bus":
        """Open a session from ``config``, or from :func:`make_config` ``(**config_kwargs)``."""
        if config is None:
            config = make_config(**config_kwargs)
        elif config_kwargs:
            raise TypeError("give either a zenoh.Config or make_config keyword arguments, not both")
        return cls(codec, zenoh.open(config))

    # ----------------------------------------------------------------- info
    def _link(self, key: str) -> _LinkStats:
        with self._stats_lock:
            st = self._stats.get(key)
            if st is None:
                st = self._stats[key] = _LinkStats()
            return st

    def _rate_limited_debug(self, key: str, reason: str, text: str) -> None:
        now = time.monotonic()
        k = (key, reason)
        if now - self._last_log.get(k, -1e9) >= 1.0:
            self._last_log[k] = now
            log.debug("rejected frame on %s: %s", key, text)

    # ----------------------------------------------------------------- typed pub/sub
    def publisher(
        self,
        key: str,
        *,
        block: bool = True,
        express: bool = True,
        priority: zenoh.Priority | None = None,
        only_if_heard: bool = False,
    ) -> Publisher:
        """Typed publisher. ``block``: congestion control BLOCK (lockstep loops must not lose
        frames) rather than DROP (realtime). ``express``: send at once, no batching.
        ``only_if_heard``: send nothing while no subscriber matches (see :class:`Publisher`)."""
        zpub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            express=express,
            priority=priority,
        )
        pub = Publisher(self, key, zpub, self._link(key), only_if_heard)
        self._closeables.append(pub)
        return pub

    def put(self, key: str, msg: Message) -> bytes:
        """One-off typed put (declare a :meth:`publisher` for anything periodic)."""
        with self._tx_lock:
            frame = self.codec.encode(msg, key)
            self.session.put(key, frame, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        st = self._link(key)
        with st.lock:
            st.tx += 1
        return frame

    def subscribe(
        self,
        key: str,
        maxlen: int = 64,
        *,
        expected_sender: int | tuple[int, int] | None | str = "auto",
        types: tuple[type, ...] | None = None,
        waker: Waker | None = None,
    ) -> Subscription[Received]:
        """Decode every sample on ``key`` (wildcards allowed) into a bounded channel.

        ``expected_sender``: ``"auto"`` (default) derives it from each sample's concrete key
        with :func:`protocol.keys.expected_sender` (a ``cmd`` sample on robot 3's key must
        come from sysid 3; bearings from the world); an int / (sysid, compid) fixes it; None
        accepts any authenticated sender. ``types``: accept only these message classes
        (others counted as ``wrong_type``). ``waker``: set on every received item.
        """
        sub: Subscription[Received] = Subscription(key, maxlen, waker)
        decode = self._decoder(key, expected_sender, types)
        push = sub.push

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                item = decode(sample)
            except Exception as e:  # never let anything escape into Zenoh's thread
                log.exception("subscriber callback on %s failed: %s", key, e)
                return
            if item is not None:
                push(item)

        sub._zsub = self.session.declare_subscriber(key, on_sample)
        self._closeables.append(sub)
        return sub

    def _decoder(
        self, key: str, expected_sender: int | tuple[int, int] | None | str, types: tuple[type, ...] | None
    ) -> Callable[[zenoh.Sample], "Received | None"]:
        """``decode(sample)``: the sample as a :class:`Received`, or None if rejected (counted per
        key, reason and sender; logged at debug level, rate-limited). Used on Zenoh's callback
        thread by :meth:`subscribe` and on the consumer's thread by :meth:`inbox`."""
        stats = self._link(key)
        codec = self.codec
        rx_lock = self._rx_lock
        auto = expected_sender == "auto"
        sender_cache: dict[str, int | None] = {}
        concrete = not any(c in key for c in "*$")  # then every sample's key is `key` itself

        def decode(sample: zenoh.Sample) -> Received | None:
            k = key if concrete else str(sample.key_expr)
            data = sample.payload.to_bytes()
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
                sender = data[5] if len(data) > 5 else -1
                with stats.lock:
                    stats.rejected[e.reason] = stats.rejected.get(e.reason, 0) + 1
                    per = stats.by_sender.setdefault(sender, {})
                    per[e.reason] = per.get(e.reason, 0) + 1
                self._rate_limited_debug(key, e.reason, f"{e} (key {k}, {len(data)} bytes)")
                return None
            with stats.lock:
                stats.rx += 1
            return _tnew(Received, (k, out[0], out[1], time.time_ns()))

        return decode

    def inbox(
        self,
        key: str,
        maxlen: int = 256,
        *,
        expected_sender: int | tuple[int, int] | None | str = "auto",
        types: tuple[type, ...] | None = None,
    ) -> "Inbox":
        """Like :meth:`subscribe`, but the samples wait in Zenoh's own ring (a
        ``zenoh.handlers.RingChannel``) and are decoded on the consumer's thread when it takes
        them: no Python callback thread, no hand-over between two Python threads per sample.
        For the hot inputs of a step loop (a robot's sensing and its leader's command, the
        world's commands). Only one thread may consume an Inbox."""
        return self._new_inbox(key, maxlen, self._decoder(key, expected_sender, types))

    def _new_inbox(self, key: str, maxlen: int, take: Callable[[Any], Any]) -> "Inbox":
        if self._alarm is None:
            self._alarm = _Alarm()
        ib = Inbox(self, key, maxlen, take, self._alarm)
        self._closeables.append(ib)
        return ib

    # ----------------------------------------------------------------- raw bytes
    def raw_publisher(self, key: str, *, block: bool = True, express: bool = True) -> RawPublisher:
        zpub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            express=express,
        )
        self._closeables.append(zpub)
        return RawPublisher(key, zpub, self._link(key))

    def put_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        st = self._link(key)
        with st.lock:
            st.tx += 1

    def subscribe_raw(self, key: str, maxlen: int = 4096) -> Subscription[RawSample]:
        """Every sample on ``key`` as bytes, undecoded, via a callback thread (replay tests; the
        recorder uses :meth:`inbox_raw`)."""
        sub: Subscription[RawSample] = Subscription(key, maxlen)
        stats = self._link(key)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                item = RawSample(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            except Exception as e:  # pragma: no cover
                log.exception("raw subscriber on %s failed: %s", key, e)
                return
            with stats.lock:
                stats.rx += 1
            sub.push(item)

        sub._zsub = self.session.declare_subscriber(key, on_sample)
        self._closeables.append(sub)
        return sub

    def inbox_raw(self, key: str, maxlen: int = RAW_RING_FRAMES) -> "Inbox":
        """Every sample on ``key`` as a :class:`RawSample`, undecoded, waiting in Zenoh's own ring
        until the consumer takes it (the recorder: no Python callback thread and no hand-over per
        sample; ``recv_ns`` is the time the consumer took the sample). A full ring drops the
        oldest samples, which the consumer's sequence counters show as lost."""
        stats = self._link(key)
        time_ns = time.time_ns

        def take(sample: zenoh.Sample) -> RawSample:
            stats.rx += 1  # only the consumer's thread writes it
            return RawSample(str(sample.key_expr), sample.payload.to_bytes(), time_ns())

        return self._new_inbox(key, maxlen, take)

    # ----------------------------------------------------------------- liveliness
    def alive(self, key: str) -> AliveToken:
        """Declare a liveliness token (``keys.alive(swarm, sysid)``); withdraw with ``undeclare``."""
        tok = AliveToken(key, self.session.liveliness().declare_token(key))
        self._closeables.append(tok)
        return tok

    def watch_alive(self, key: str, maxlen: int = 256, *, history: bool = True) -> Subscription[AliveEvent]:
        """PUT/DELETE events of tokens matching ``key`` (e.g. ``keys.all_alive(swarm)``).

        ``history``: also report tokens that already exist when the watch starts.
        """
        sub: Subscription[AliveEvent] = Subscription(key, maxlen)

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            try:
                sysid = _keys.parse(k).sysid
            except ValueError:
                sysid = None
            sub.push(AliveEvent(k, sample.kind == zenoh.SampleKind.PUT, sysid, time.time_ns()))

        sub._zsub = self.session.liveliness().declare_subscriber(key, on_sample, history=history)
        self._closeables.append(sub)
        return sub

    def alive_now(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the tokens alive now that match ``key`` (a liveliness query)."""
        out = []
        for reply in self.session.liveliness().get(key, timeout=timeout_s):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr))
        return sorted(out)

    # ----------------------------------------------------------------- queryable bytes
    def serve_bytes(self, key: str, payload_fn: Callable[[], bytes]) -> Any:
        """Answer every query on ``key`` with ``payload_fn()`` (e.g. the msgpack scenario)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key, payload_fn())
            except Exception as e:
                log.warning("serving %s failed: %s", key, e)
                try:
                    query.reply_err(str(e).encode())
                except Exception:
                    pass

        q = self.session.declare_queryable(key, on_query, complete=True)
        self._closeables.append(q)
        return q

    def fetch_bytes(self, key: str, timeout_s: float = 5.0, *, retry_until_s: float | None = None) -> bytes:
        """Query ``key`` and return the first successful reply's bytes.

        ``retry_until_s``: keep retrying (the server may not be up yet) for that long.
        Raises TimeoutError if nothing answered.
        """
        deadline = time.monotonic() + (retry_until_s if retry_until_s is not None else 0.0)
        last_err = "no reply"
        while True:
            for reply in self.session.get(key, timeout=timeout_s):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                last_err = reply.err.payload.to_string() if reply.err is not None else "error reply"
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no answer for {key} within {timeout_s} s: {last_err}")
            time.sleep(0.05)

    # ----------------------------------------------------------------- heartbeat
    def start_heartbeat(self, key: str, make: Callable[[], Heartbeat], period_s: float = 1.0) -> HeartbeatThread:
        """Send ``make()`` on ``key`` every ``period_s`` (MAVLink convention: 1 Hz)."""
        hb = HeartbeatThread(self.publisher(key, block=False), make, period_s)
        self._closeables.append(hb)
        return hb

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
                if isinstance(c, HeartbeatThread):
                    c.stop()
                elif isinstance(c, (Subscription, Inbox)):
                    c.close()
                elif isinstance(c, AliveToken):
                    c.undeclare()
                else:
                    c.undeclare()
            except Exception:
                pass
        self._closeables.clear()
        if self._alarm is not None:
            self._alarm.stop()
        try:
            self.session.close()
        except Exception as e:  # pragma: no cover
            log.debug("closing zenoh session: %s", e)

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "AliveEvent",
    "AliveToken",
    "Bus",
    "Channel",
    "HeartbeatThread",
    "Inbox",
    "ProtocolError",
    "Publisher",
    "RawPublisher",
    "RawSample",
    "Received",
    "Subscription",
    "Waker",
    "free_tcp_endpoint",
    "make_config",
]
