"""The bus's endpoints: what :class:`protocol.bus.Bus` hands out and a node holds.

Received items (:class:`Received`, :class:`RawSample`, :class:`AliveEvent`), typed and raw
publishers, :class:`Subscription` (a Channel fed by a transport callback), :class:`Inbox` (decoded
on the consumer's thread from the transport's ring), liveliness tokens and the heartbeat thread.
Each wraps a transport handle; none knows which transport it is.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

from protocol.channel import Channel
from protocol.mavlink import FrameHeader
from protocol.messages import Heartbeat, Message
from protocol.transport.base import Handle, Receiver, Sample, Sender

if TYPE_CHECKING:
    from protocol.bus import Bus

log = logging.getLogger("protocol.bus")
_monotonic = time.monotonic

__all__ = ["AliveEvent", "AliveToken", "HeartbeatThread", "Inbox", "Publisher", "RawPublisher", "RawSample",
           "Received", "Subscription"]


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
    """A liveliness token appeared (``alive=True``) or vanished."""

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

    ``only_if_heard``: while no subscriber matches the key, ``put`` does nothing and returns None:
    no encoding, signing or sequence number is spent on a frame nobody receives (the world's truth
    and tick and the robots' estimates in a run without a recorder). Counted in :attr:`unheard`.
    A listener keeps :attr:`heard`; when it says nobody, :meth:`wanted` asks the transport's
    current matching status (at most every 0.1 s: it costs as much as a put) before skipping, so a
    late or out-of-order listener event cannot leave it stale. Callers that want to skip building
    the message ask :meth:`wanted` first.
    """

    def __init__(self, bus: "Bus", key: str, tx: Sender, stats: _LinkStats, only_if_heard: bool = False) -> None:
        self._bus = bus
        self.key = key
        self._tx = tx
        self._send = tx.put
        self._stats = stats
        self.heard = True
        self.unheard = 0
        self._checked = -1e18  # when wanted() last asked the matching status
        if only_if_heard:
            def on_match(matching: bool) -> None:
                self.heard = matching

            tx.on_matching(on_match)
            self.heard = tx.matching()

    def wanted(self) -> bool:
        """True if a put now would be sent (always, unless ``only_if_heard`` and nobody listens)."""
        if self.heard:
            return True
        now = _monotonic()
        if now - self._checked >= 0.1:
            self._checked = now
            if self._tx.matching():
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
            self._send(frame)
        with self._stats.lock:
            self._stats.tx += 1
        return frame

    def undeclare(self) -> None:
        self._tx.undeclare()


class RawPublisher:
    """Publisher of opaque bytes (replay of recorded frames)."""

    def __init__(self, key: str, tx: Sender, stats: _LinkStats) -> None:
        self.key = key
        self._tx = tx
        self._stats = stats

    def put(self, payload: bytes) -> None:
        self._tx.put(payload)
        with self._stats.lock:
            self._stats.tx += 1

    def undeclare(self) -> None:
        self._tx.undeclare()


class Subscription(Channel[Any]):
    """A :class:`Channel` fed by a transport subscription; ``close()`` undeclares it."""

    def __init__(self, key: str, maxlen: int) -> None:
        super().__init__(maxlen, key)
        self.handle: Handle | None = None

    def close(self) -> None:
        super().close()
        h, self.handle = self.handle, None
        if h is not None:
            h.undeclare()


class Inbox:
    """Decoded samples of one key, taken from the transport's ring on the consumer's own thread.

    The transport keeps the samples (a full ring drops the oldest, which the receiver's sequence
    counters report as lost); :meth:`get`/:meth:`wait` block in the receiver. Only one thread may
    consume an Inbox. The same interface as :class:`~protocol.channel.Channel`.
    """

    def __init__(self, key: str, rx: Receiver, take: Callable[[Sample], Any]) -> None:
        self.key = key
        self.dropped = 0  # ring overflows are not visible here: the sequence counters show them as lost
        self.pushed = 0
        self._rx = rx
        self._decode = take
        self._buf: collections.deque[Any] = collections.deque()

    def _take(self, s: Sample) -> None:
        item = self._decode(s)
        if item is not None:
            self.pushed += 1
            self._buf.append(item)

    def _pull(self) -> None:
        """Decode everything the transport holds for us, without blocking."""
        recv = self._rx.try_recv
        take = self._take
        while True:
            s = recv()
            if s is None:
                return
            take(s)

    def _fill(self, timeout: float | None, n: int) -> bool:
        buf = self._buf
        if len(buf) < n:
            self._pull()
        if len(buf) >= n:
            return True
        if timeout == 0 or self._rx.closed:
            return False
        deadline = None if timeout is None else _monotonic() + timeout
        recv = self._rx.recv
        while True:
            s = recv(deadline)
            if s is None:  # the deadline, or closed
                return len(buf) >= n
            self._take(s)
            if len(buf) >= n:
                return True

    def get(self, timeout: float | None = None) -> Any:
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

    def drain(self) -> list[Any]:
        self._pull()
        out = list(self._buf)
        self._buf.clear()
        return out

    def latest(self) -> Any:
        out = self.drain()
        return out[-1] if out else None

    def __len__(self) -> int:
        self._pull()
        return len(self._buf)

    def close(self) -> None:
        self._rx.undeclare()


class AliveToken:
    """A declared liveliness token; context manager, ``undeclare()`` to withdraw it."""

    def __init__(self, key: str, handle: Handle) -> None:
        self.key = key
        self._h: Handle | None = handle

    def undeclare(self) -> None:
        h, self._h = self._h, None
        if h is not None:
            h.undeclare()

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
            self.beat()  # a failure (session closing, bad message) never kills the process
            self._stop.wait(self._period)

    def beat(self) -> None:
        """One heartbeat now (e.g. right after the liveliness token, so that whoever sees the token
        can verify a signed frame from this process without waiting for the next period)."""
        try:
            self._pub.put(self._make())
        except Exception as e:
            log.debug("heartbeat on %s failed: %s", self._pub.key, e)

    def undeclare(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    stop = undeclare


