"""An in-memory transport: sessions of one :class:`MemoryHub` in one process, on threads.

For running the world and robot nodes in one process with no network and no Zenoh (node tests,
tools). The semantics are Zenoh's as protocol/transport/base.py lists them:

* a put goes to every matching subscription and receiver of every session of the hub (the
  publishing session's own included), in put order per publisher;
* subscription callbacks run on the hub's one dispatcher thread (as Zenoh runs them on its own
  threads), in the order the samples were put; receivers are rings filled at put time, taken by
  their consumer;
* liveliness tokens appear to watchers at once and vanish when undeclared or their session
  closes; queries call the queryable on the querying thread.

Nothing here is lossy or slow: frame-level faults are a wrapper's job.
"""

from __future__ import annotations

import collections
import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable

from protocol.transport.base import Handle, QueryError, Receiver, Sample, Sender, Transport
from protocol.transport.keyexpr import intersects, validate

log = logging.getLogger(__name__)

__all__ = ["MemoryHub", "MemoryTransport"]


class MemoryHub:
    """What several :class:`MemoryTransport` sessions share: routing tables, tokens, the dispatcher."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.subs: dict[int, tuple[str, Callable[[Sample], None]]] = {}
        self.receivers: dict[int, "_MemReceiver"] = {}
        self.tokens: dict[int, str] = {}
        self.token_watchers: dict[int, tuple[str, Callable[[str, bool], None]]] = {}
        self.queryables: dict[int, tuple[str, Callable[[], bytes]]] = {}
        self.senders: dict[int, "_MemSender"] = {}
        self._ids = itertools.count(1)
        self._q: queue.SimpleQueue[tuple[Callable[..., None], tuple] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    def new_id(self) -> int:
        return next(self._ids)

    def session(self) -> "MemoryTransport":
        """A new session on this hub."""
        return MemoryTransport(self)

    # ---- dispatch ------------------------------------------------------------------------------
    def dispatch(self, fn: Callable[..., None], args: tuple) -> None:
        with self.lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="memory-hub", daemon=True)
                self._thread.start()
        self._q.put((fn, args))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, args = item
            try:
                fn(*args)
            except Exception as e:  # a callback's failure must not stop the hub
                log.exception("memory transport callback failed: %s", e)

    def publish(self, key: str, payload: bytes) -> None:
        sample = Sample(key, payload)
        with self.lock:
            subs = [cb for k, cb in self.subs.values() if intersects(k, key)]
            rxs = [r for r in self.receivers.values() if intersects(r.key, key)]
        for r in rxs:
            r.push(sample)
        for cb in subs:
            self.dispatch(cb, (sample,))

    def matching(self, key: str) -> bool:
        with self.lock:
            return (any(intersects(k, key) for k, _ in self.subs.values())
                    or any(intersects(r.key, key) for r in self.receivers.values()))

    def routes_changed(self) -> None:
        """Tell every sender with a matching listener its (maybe new) status, on the dispatcher."""
        with self.lock:
            senders = list(self.senders.values())
        for s in senders:
            s.refresh()

    def token_event(self, key: str, alive: bool) -> None:
        with self.lock:
            watchers = [cb for k, cb in self.token_watchers.values() if intersects(k, key)]
        for cb in watchers:
            self.dispatch(cb, (key, alive))


class _MemHandle(Handle):
    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare: Callable[[], None] | None = undeclare

    def undeclare(self) -> None:
        fn, self._undeclare = self._undeclare, None
        if fn is not None:
            fn()


class _MemSender(Sender):
    def __init__(self, t: "MemoryTransport", key: str) -> None:
        self.key = validate(key)
        self._t = t
        self._cb: Callable[[bool], None] | None = None
        self._last: bool | None = None

    def put(self, payload: bytes) -> None:
        self._t._check_open()
        self._t.hub.publish(self.key, bytes(payload))

    def matching(self) -> bool:
        return self._t.hub.matching(self.key)

    def on_matching(self, callback: Callable[[bool], None]) -> None:
        self._cb = callback
        self.refresh()

    def refresh(self) -> None:
        if self._cb is None:
            return
        now = self.matching()
        if now != self._last:
            self._last = now
            self._t.hub.dispatch(self._cb, (now,))

    def undeclare(self) -> None:
        self._t._forget("senders", self)


class _MemReceiver(Receiver):
    def __init__(self, t: "MemoryTransport", key: str, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1 (got {maxlen})")
        self.key = validate(key)
        self._t = t
        self._q: collections.deque[Sample] = collections.deque(maxlen=maxlen)
        self._cv = threading.Condition(threading.Lock())
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def push(self, s: Sample) -> None:
        with self._cv:
            self._q.append(s)
            self._cv.notify()

    def try_recv(self) -> Sample | None:
        with self._cv:
            return self._q.popleft() if self._q else None

    def recv(self, deadline: float | None) -> Sample | None:
        with self._cv:
            while not self._q:
                if self._closed:
                    return None
                timeout = None if deadline is None else deadline - time.monotonic()
                if timeout is not None and timeout <= 0:
                    return None
                self._cv.wait(timeout)
            return self._q.popleft()

    def undeclare(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._t._forget("receivers", self)


class MemoryTransport(Transport):
    """One session on a :class:`MemoryHub` (``MemoryTransport()`` makes a hub of its own)."""

    name = "memory"

    def __init__(self, hub: MemoryHub | None = None) -> None:
        self.hub = hub if hub is not None else MemoryHub()
        self._mine: list[tuple[str, int]] = []  # (table, id) of everything this session declared
        self._ids: dict[int, int] = {}  # id(object) -> hub id, for senders and receivers
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("memory transport session is closed")

    def _add(self, table: str, value: object) -> int:
        self._check_open()
        i = self.hub.new_id()
        with self.hub.lock:
            getattr(self.hub, table)[i] = value
            self._mine.append((table, i))
        return i

    def _remove(self, table: str, i: int) -> object | None:
        with self.hub.lock:
            return getattr(self.hub, table).pop(i, None)

    def _forget(self, table: str, obj: object) -> None:
        i = self._ids.pop(id(obj), None)
        if i is not None and self._remove(table, i) is not None and table == "receivers":
            self.hub.routes_changed()

    def _declared(self, table: str, value: object, on_remove: Callable[[], None] | None = None) -> Handle:
        i = self._add(table, value)

        def undeclare() -> None:
            if self._remove(table, i) is not None and on_remove is not None:
                on_remove()

        return _MemHandle(undeclare)

    # ---- data ----------------------------------------------------------------------------------
    def sender(self, key: str, *, block: bool | None = None, express: bool = True, priority: int | None = None) -> Sender:
        s = _MemSender(self, key)
        self._ids[id(s)] = self._add("senders", s)
        return s

    def put(self, key: str, payload: bytes) -> None:
        self._check_open()
        self.hub.publish(validate(key), bytes(payload))

    def subscribe(self, key: str, callback: Callable[[Sample], None]) -> Handle:
        h = self._declared("subs", (validate(key), callback), self.hub.routes_changed)
        self.hub.routes_changed()
        return h

    def receiver(self, key: str, maxlen: int) -> Receiver:
        r = _MemReceiver(self, key, maxlen)
        self._ids[id(r)] = self._add("receivers", r)
        self.hub.routes_changed()
        return r

    # ---- liveliness ----------------------------------------------------------------------------
    def declare_token(self, key: str) -> Handle:
        validate(key)
        h = self._declared("tokens", key, lambda: self.hub.token_event(key, False))
        self.hub.token_event(key, True)
        return h

    def watch_tokens(self, key: str, callback: Callable[[str, bool], None], *, history: bool = True) -> Handle:
        validate(key)
        with self.hub.lock:
            h = self._declared("token_watchers", (key, callback))
            existing = [k for k in self.hub.tokens.values() if intersects(key, k)] if history else []
        for k in existing:
            self.hub.dispatch(callback, (k, True))
        return h

    def tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        with self.hub.lock:
            return sorted(k for k in self.hub.tokens.values() if intersects(key, k))

    # ---- queries -------------------------------------------------------------------------------
    def queryable(self, key: str, reply: Callable[[], bytes]) -> Handle:
        return self._declared("queryables", (validate(key), reply))

    def query(self, key: str, timeout_s: float) -> bytes:
        self._check_open()
        with self.hub.lock:
            qs = [fn for k, fn in self.hub.queryables.values() if intersects(k, key)]
        err = "no reply"
        for fn in qs:
            try:
                return bytes(fn())
            except Exception as e:
                err = str(e)
        raise QueryError(err)

    # ---- lifecycle -----------------------------------------------------------------------------
    @property
    def is_closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.hub.lock:
            mine, self._mine = self._mine, []
            removed = [(t, getattr(self.hub, t).pop(i, None)) for t, i in mine]
        for table, value in removed:
            if table == "tokens" and value is not None:
                self.hub.token_event(value, False)  # type: ignore[arg-type]
            elif table == "receivers" and value is not None:
                value.undeclare()  # type: ignore[union-attr]
        self.hub.routes_changed()
