"""A bounded thread-safe ring between producer threads and one consumer loop.

:class:`Channel` is what a transport's callback thread pushes decoded items into and a node's
step loop drains or blocks on (``get``/``wait`` with a timeout). :class:`protocol.bus.Inbox` has
the same consumer interface over a transport's receiver; a node does not care which it has.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from typing import Generic, Protocol, TypeVar

__all__ = ["Channel", "Mailbox"]

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)
_monotonic = time.monotonic


class Mailbox(Protocol[T_co]):
    """The consumer side shared by :class:`Channel` and :class:`protocol.bus.Inbox`."""

    key: str
    dropped: int

    def get(self, timeout: float | None = None) -> T_co | None: ...
    def wait(self, timeout: float | None = None, min_items: int = 1) -> bool: ...
    def ready(self) -> bool: ...
    def drain(self) -> list[T_co]: ...
    def latest(self) -> T_co | None: ...
    def close(self) -> None: ...
    def __len__(self) -> int: ...


class _Sleep:
    """Where a consumer thread sleeps until a producer wakes it: C-level primitives only.

    ``threading.Condition`` allocates a lock per wait and keeps a waiter list in Python; with a
    wake-up per received sample that showed in a robot's step. Here a producer (holding the
    owner's lock) reads :attr:`sleepers` and puts one token per sleeper in a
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


class Channel(Generic[T]):
    """Bounded thread-safe ring: producers ``push``, one loop consumes.

    When full, the oldest item is dropped and counted in :attr:`dropped`.
    """

    def __init__(self, maxlen: int, key: str = "") -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1 (got {maxlen})")
        self.key = key
        self.maxlen = maxlen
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
