"""The transport interface: what the typed bus needs from whatever carries its bytes.

A transport moves opaque payloads on key expressions (Zenoh's model, which every implementation
here follows): one-to-many publication, subscriptions by key expression, liveliness tokens,
and queries answered by a queryable. It knows nothing about MAVLink, signing or message types;
:class:`protocol.bus.Bus` adds those on top and does not know which transport it has.

Implementations:

* :class:`protocol.transport.zenoh_transport.ZenohTransport`: a ``zenoh.Session``;
* :class:`protocol.transport.memory.MemoryTransport`: sessions of one :class:`MemoryHub`, in one
  process (threads), for node tests with no network and no Zenoh;
* wrappers that change what passes (frame-level fault injection) take a transport and are one.

Delivery semantics every implementation keeps (tests/protocol/test_protocol_bus.py runs the same
tests over each):

* a subscriber's callback runs on a thread of the transport (Zenoh's; the memory hub's one
  dispatcher thread), never on the publisher's, so a callback may take locks a publisher holds;
* a :class:`Receiver` keeps samples in a bounded ring (the oldest dropped when full) until its
  one consumer takes them; ``recv(timeout)`` blocks the consumer only;
* per publisher, samples arrive in the order they were put; a session receives its own
  publications when it subscribes to them;
* liveliness: a watcher sees PUT when a matching token appears (with ``history``, also tokens
  that exist when it starts) and DELETE when it goes (undeclared, or its session closed).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple

__all__ = ["Sample", "Sender", "Receiver", "Handle", "Transport", "QueryError"]


class Sample(NamedTuple):
    """One received payload and the concrete key it was published on."""

    key: str
    payload: bytes


class QueryError(RuntimeError):
    """A query was answered with an error, or by nobody."""


class Handle(ABC):
    """Something declared on a transport (subscription, token, queryable): ``undeclare()`` ends it."""

    @abstractmethod
    def undeclare(self) -> None: ...


class Sender(Handle):
    """A declared publisher on one concrete key."""

    key: str

    @abstractmethod
    def put(self, payload: bytes) -> None:
        """Send one payload. With congestion control BLOCK this may wait for a full link."""

    @abstractmethod
    def matching(self) -> bool:
        """True if some subscription matches this key now."""

    @abstractmethod
    def on_matching(self, callback: Callable[[bool], None]) -> None:
        """Call ``callback(matching)`` whenever the matching status changes (at most one callback)."""


class Receiver(Handle):
    """Samples of one key expression, held by the transport until the one consumer takes them."""

    key: str

    @abstractmethod
    def try_recv(self) -> Sample | None:
        """The oldest held sample, or None without waiting."""

    @abstractmethod
    def recv(self, deadline: float | None) -> Sample | None:
        """The oldest sample, waiting until ``deadline`` (``time.monotonic()`` seconds; None:
        forever). None at the deadline or once undeclared."""

    @property
    @abstractmethod
    def closed(self) -> bool: ...


class Transport(ABC):
    """A session on some medium. Use as a context manager, or call :meth:`close`."""

    name: str = "transport"

    @abstractmethod
    def sender(self, key: str, *, block: bool | None = None, express: bool = True,
               priority: int | None = None) -> Sender:
        """A publisher on ``key``. ``block``: wait on a full link rather than drop; None: the
        stream's choice (Zenoh: ``zenoh_transport.STREAM_QOS``, else block). ``express``: send
        at once, no batching. ``priority``: 1 (highest, real time) .. 7 (background), Zenoh's
        scale; None: the stream's, else the transport's default (data, 5)."""

    @abstractmethod
    def put(self, key: str, payload: bytes) -> None:
        """One-off publication (blocking congestion control, express)."""

    @abstractmethod
    def subscribe(self, key: str, callback: Callable[[Sample], None]) -> Handle:
        """Call ``callback(sample)`` for every sample matching ``key``, on a transport thread."""

    @abstractmethod
    def receiver(self, key: str, maxlen: int) -> Receiver:
        """Samples matching ``key`` in a ring of ``maxlen`` (the oldest dropped when full)."""

    @abstractmethod
    def declare_token(self, key: str) -> Handle:
        """A liveliness token on ``key``: present while declared and the session lives."""

    @abstractmethod
    def watch_tokens(self, key: str, callback: Callable[[str, bool], None], *, history: bool = True) -> Handle:
        """``callback(token_key, alive)`` when a token matching ``key`` appears (True) or goes."""

    @abstractmethod
    def tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the live tokens matching ``key`` (a liveliness query)."""

    @abstractmethod
    def queryable(self, key: str, reply: Callable[[], bytes]) -> Handle:
        """Answer every query on ``key`` with ``reply()`` (an exception becomes an error reply)."""

    @abstractmethod
    def query(self, key: str, timeout_s: float) -> bytes:
        """The first successful reply to a query on ``key``. QueryError if none came in time."""

    @abstractmethod
    def close(self) -> None: ...

    @property
    @abstractmethod
    def is_closed(self) -> bool: ...

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
