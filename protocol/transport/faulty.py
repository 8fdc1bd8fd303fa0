"""Frame-level link faults: :class:`FaultyTransport` wraps any :class:`Transport` and is one.

Rules (:class:`LinkFault`) drop, delay, duplicate, reorder or corrupt MAVLink 2 frames, or cut
the processes into groups that cannot hear each other (``partition``), each within a window
``[at_s, at_s + duration_s)`` of the caller's clock (simulation seconds; :class:`SimClock` is one
a node feeds with the newest step time it has seen).

Where the faults act: **on the receiving side, every rule**. A sender does not know who receives
its frames, so ``to`` selections and partitions can only be decided by the receiver; doing the
other actions there too keeps one place, one order and one clock for all rules, and gives every
receiver its own independent losses, as on a radio link. So:

* the wrapper's senders and ``put`` are the inner transport's, untouched (nothing on the hot
  send path); its subscription callbacks and receivers apply the rules active at ``clock()`` when
  a sample arrives (a subscription: on the transport's thread; a receiver: when its consumer
  takes the sample), selecting by the sample's key (``key``, matched with
  :func:`~protocol.transport.keyexpr.intersects`), its sender (``from``: frame byte 5) and this
  process (``to``: ``me``);
* a frame from this process itself, and anything that is not a MAVLink 2 frame, always passes;
* a partition must be given to every process (each filters what it hears); a process in none of
  the groups hears, and is heard by, everyone.

Actions, applied in rule order to each selected frame, each with probability ``p``:

* ``drop``: the frame is not delivered;
* ``corrupt``: one random byte of the frame is XORed with a random non-zero value; every byte
  is covered by the CRC or the signature, so the receiver's codec rejects it (and counts it);
* ``duplicate``: the frame is delivered twice (a signed duplicate is rejected as a replay);
* ``delay``: delivered ``delay_s`` +- uniform ``jitter_s`` wall seconds later (a subscription's
  by the wrapper's timer thread, a receiver's when its consumer asks); frames may overtake it;
* ``reorder``: the frame is held back and delivered right after the next frame on the same key,
  or after :data:`REORDER_MAX_HOLD_S` if none comes;
* ``partition``: frames whose sender is in a group other than this process's are dropped, and
  liveliness tokens (sysid from the token key, :func:`protocol.keys.parse`) of those processes
  are hidden: watchers are told ``alive=False`` when the partition starts and ``alive=True``
  when it ends if the token still exists, and :meth:`FaultyTransport.tokens` leaves them out.
  Zenoh would report a lost peer only after its lease; reporting at once makes the window exact
  and the test deterministic. Queries are not partitioned (their answerer is not known).

Determinism: every random draw comes from a generator per (rule, subscription, key) seeded from
the ``rng`` passed in (one draw at construction) and the stream's identity, so the same rules,
seed and frames per key give the same faults whatever the interleaving of threads and keys.

Every applied fault is counted per rule (:meth:`FaultyTransport.counters`) and reported to the
optional ``on_event(rule, what, key)``. :func:`parse_link_faults` reads the ``[[faults]]`` tables
of a TOML file (process actions are someone else's and are skipped). docs/faults.md has the
user's view.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
import math
import threading
import time
import zlib
from collections.abc import Callable, Sequence

import numpy as np

from protocol import keys as _keys
from protocol.transport.base import Handle, Receiver, Sample, Sender, Transport
from protocol.transport.keyexpr import intersects
from protocol.transport.link_faults import (CORRUPT, DELAY, DROP, DUPLICATE, LINK_ACTIONS, PARTITION,
                                           PROCESS_ACTIONS, REORDER, LinkFault, SimClock, parse_link_faults)

log = logging.getLogger(__name__)

__all__ = [
    "FaultyTransport",
    "LINK_ACTIONS",
    "LinkFault",
    "PROCESS_ACTIONS",
    "REORDER_MAX_HOLD_S",
    "SimClock",
    "parse_link_faults",
    "with_link_faults",
]

REORDER_MAX_HOLD_S = 0.5
"""Wall seconds a frame held back by ``reorder`` waits for the next frame on its key."""

_POLL_S = 0.02
"""Wall seconds between the timer thread's looks at the clock (partition starts and ends)."""

_COUNTS = ("dropped", "delayed", "duplicated", "reordered", "corrupted", "partitioned", "tokens_hidden")
_WHAT = {DROP: "dropped", DELAY: "delayed", DUPLICATE: "duplicated", REORDER: "reordered", CORRUPT: "corrupted"}
_STX = 0xFD
_MIN_FRAME = 12  # MAVLink 2 header + CRC


class _Later:
    """Samples to deliver later (delayed, or held back by ``reorder``); ``live`` until taken."""

    __slots__ = ("samples", "key", "live")

    def __init__(self, samples: list[Sample], key: str | None) -> None:
        self.samples = samples
        self.key = key  # set for a held entry: its key in the lane's ``held``
        self.live = True


class _Lane:
    """One subscription or receiver of the wrapper: its name (the stream identity for the random
    generators), its held-back frames per key, and where delivered samples go."""

    __slots__ = ("name", "held", "lock", "callback", "live")

    def __init__(self, name: str, callback: Callable[[Sample], None] | None) -> None:
        self.name = name
        self.held: dict[str, _Later] = {}
        self.lock = threading.Lock()
        self.callback = callback
        self.live = True

    def take(self, e: _Later) -> list[Sample]:
        """The samples of ``e`` if nobody took them yet (empty otherwise)."""
        with self.lock:
            if not e.live:
                return []
            e.live = False
            if e.key is not None and self.held.get(e.key) is e:
                del self.held[e.key]
            return e.samples


class _Timer:
    """The wrapper's thread: delivers the subscriptions' delayed samples when due, and calls
    ``poll`` every :data:`_POLL_S` while asked to (partitions of watched tokens)."""

    def __init__(self, poll: Callable[[], None]) -> None:
        self._poll = poll
        self._polling = False
        self._cv = threading.Condition(threading.Lock())
        self._heap: list[tuple[float, int, _Lane, _Later]] = []
        self._n = itertools.count()
        self._stopped = False
        self._thread: threading.Thread | None = None

    def _start(self) -> None:
        if self._thread is None and not self._stopped:
            self._thread = threading.Thread(target=self._run, name="faulty-transport", daemon=True)
            self._thread.start()

    def at(self, due: float, lane: _Lane, e: _Later) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._n), lane, e))
            self._start()
            self._cv.notify()

    def poll_too(self) -> None:
        with self._cv:
            self._polling = True
            self._start()

    def _run(self) -> None:
        next_poll = 0.0
        while True:
            with self._cv:
                while True:
                    if self._stopped:
                        return
                    now = time.monotonic()
                    wake = next_poll if self._polling else math.inf
                    if self._heap:
                        wake = min(wake, self._heap[0][0])
                    if wake <= now:
                        break
                    self._cv.wait(None if wake == math.inf else wake - now)
                due = []
                while self._heap and self._heap[0][0] <= now:
                    due.append(heapq.heappop(self._heap))
            for _, _, lane, e in due:
                for s in lane.take(e):
                    if lane.live and lane.callback is not None:
                        try:
                            lane.callback(s)
                        except Exception as err:  # a callback's failure must not stop the timer
                            log.exception("delayed delivery on %s failed: %s", s.key, err)
            if self._polling and now >= next_poll:
                next_poll = now + _POLL_S
                try:
                    self._poll()
                except Exception as err:
                    log.exception("link fault poll failed: %s", err)

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._heap.clear()
            self._cv.notify()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)


class _Handle(Handle):
    def __init__(self, inner: Handle, lane: _Lane, on_undeclare: Callable[[], None] | None = None) -> None:
        self._inner = inner
        self._lane = lane
        self._on_undeclare = on_undeclare

    def undeclare(self) -> None:
        self._lane.live = False
        self._inner.undeclare()
        fn, self._on_undeclare = self._on_undeclare, None
        if fn is not None:
            fn()


class _FaultyReceiver(Receiver):
    """The inner receiver, with the rules applied as its one consumer takes each sample."""

    def __init__(self, ft: "FaultyTransport", inner: Receiver, lane: _Lane) -> None:
        self.key = inner.key
        self._ft = ft
        self._inner = inner
        self._lane = lane
        self._ready: collections.deque[Sample] = collections.deque()
        self._heap: list[tuple[float, int, _Later]] = []
        self._n = itertools.count()

    @property
    def closed(self) -> bool:
        return self._inner.closed

    def _later(self, due: float, e: _Later) -> None:
        heapq.heappush(self._heap, (due, next(self._n), e))

    def _next(self) -> Sample | None:
        heap = self._heap
        if heap:
            now = time.monotonic()
            while heap and heap[0][0] <= now:
                self._ready.extend(self._lane.take(heapq.heappop(heap)[2]))
        return self._ready.popleft() if self._ready else None

    def _admit(self, s: Sample) -> None:
        self._ready.extend(self._ft._admit(self._lane, s, self._later))

    def try_recv(self) -> Sample | None:
        while True:
            out = self._next()
            if out is not None:
                return out
            s = self._inner.try_recv()
            if s is None:
                return None
            self._admit(s)

    def recv(self, deadline: float | None) -> Sample | None:
        while True:
            out = self._next()
            if out is not None:
                return out
            if deadline is not None and time.monotonic() >= deadline:
                s = self._inner.try_recv()
                if s is None:
                    return None
                self._admit(s)
                continue
            wake = deadline
            if self._heap:
                due = self._heap[0][0]
                wake = due if wake is None else min(wake, due)
            s = self._inner.recv(wake)
            if s is None:
                if self._inner.closed:
                    return None
                continue
            self._admit(s)

    def undeclare(self) -> None:
        self._lane.live = False
        self._heap.clear()
        self._ready.clear()
        self._inner.undeclare()


class _Watch:
    """A token watcher: the tokens the inner transport reports alive, and which of them are hidden."""

    __slots__ = ("callback", "live", "hidden")

    def __init__(self, callback: Callable[[str, bool], None]) -> None:
        self.callback = callback
        self.live: set[str] = set()
        self.hidden: set[str] = set()


def _flip(data: bytes, g: np.random.Generator) -> bytes:
    b = bytearray(data)
    i = int(g.integers(len(b)))
    b[i] ^= int(g.integers(1, 256))
    return bytes(b)


def _token_sysid(key: str) -> int | None:
    try:
        return _keys.parse(key).sysid
    except ValueError:
        return None


# --------------------------------------------------------------------------- the wrapper


class FaultyTransport(Transport):
    """``inner`` with the link faults of ``rules`` applied to what this process receives.

    ``rng`` seeds every random draw (one draw here); ``clock()`` is the current simulation time
    in seconds (e.g. a :class:`SimClock`); ``me`` is this process's system id. Rules that cannot
    concern ``me`` (``dst`` without it, a partition with ``me`` in no group) are ignored.
    ``on_event(rule, what, key)``: called for every applied fault (``what`` as in
    :meth:`counters`, plus ``token_restored``), on the thread that applied it; it must be quick.
    """

    def __init__(self, inner: Transport, rules: Sequence[LinkFault], rng: np.random.Generator,
                 clock: Callable[[], float], me: int,
                 on_event: Callable[[LinkFault, str, str], None] | None = None) -> None:
        if not isinstance(me, int) or isinstance(me, bool) or not 1 <= me <= 255:
            raise ValueError(f"me must be a system id 1..255 (got {me!r})")
        for r in rules:
            if not isinstance(r, LinkFault):
                raise TypeError(f"rules must be LinkFault (got {type(r).__name__})")
        self.inner = inner
        self.name = f"faulty({inner.name})"
        self.rules = tuple(rules)
        self.me = me
        self._clock = clock
        self._on_event = on_event
        self._entropy = int(rng.integers(1 << 63))
        self._frame_rules = [(i, r) for i, r in enumerate(self.rules)
                             if r.action != PARTITION and (r.dst is None or me in r.dst)]
        self._parts: list[tuple[int, LinkFault, frozenset[int]]] = []
        for i, r in enumerate(self.rules):
            if r.action == PARTITION and any(me in g for g in r.groups):
                others = frozenset().union(*(g for g in r.groups if me not in g))
                self._parts.append((i, r, others))
        self._by_key: dict[str, list[tuple[int, LinkFault]]] = {}
        self._gens: dict[tuple[int, str], np.random.Generator] = {}
        self._counts = {i: dict.fromkeys(_COUNTS, 0) for i in range(len(self.rules))}
        self._count_lock = threading.Lock()
        self._lane_names: collections.Counter[str] = collections.Counter()
        # partition state: the active partition rules and the sysids they cut, by rule
        self._token_lock = threading.RLock()
        self._active: tuple[int, ...] = ()
        self._cut_by: dict[int, int] = {}
        self._watches: list[_Watch] = []
        self._timer = _Timer(self.poll)
        self._closed = False

    # ---- the rules -----------------------------------------------------------------------------
    def counters(self) -> dict[int, dict[str, int]]:
        """Per rule (its index in ``rules``): how many frames it dropped, delayed, duplicated,
        reordered, corrupted, partitioned, and how many token reports it hid."""
        with self._count_lock:
            return {i: dict(c) for i, c in self._counts.items()}

    def _event(self, i: int, what: str, key: str) -> None:
        if what in _COUNTS:
            with self._count_lock:
                self._counts[i][what] += 1
        if self._on_event is not None:
            try:
                self._on_event(self.rules[i], what, key)
            except Exception as e:
                log.exception("link fault on_event failed: %s", e)

    def _rules_for(self, key: str) -> list[tuple[int, LinkFault]]:
        rs = self._by_key.get(key)
        if rs is None:
            rs = self._by_key[key] = [(i, r) for i, r in self._frame_rules if r.key is None or intersects(r.key, key)]
        return rs

    def _gen(self, i: int, stream: str) -> np.random.Generator:
        g = self._gens.get((i, stream))
        if g is None:
            ss = np.random.SeedSequence(self._entropy, spawn_key=(i, zlib.crc32(stream.encode())))
            g = self._gens.setdefault((i, stream), np.random.Generator(np.random.PCG64(ss)))
        return g

    def _lane(self, kind: str, key: str, callback: Callable[[Sample], None] | None) -> _Lane:
        base = f"{kind}:{key}"
        with self._count_lock:
            n = self._lane_names[base]
            self._lane_names[base] += 1
        return _Lane(f"{base}#{n}", callback)

    def _admit(self, lane: _Lane, s: Sample, later: Callable[[float, _Later], None]) -> list[Sample]:
        """Apply the active rules to one received sample: what to deliver now, in order. Delayed
        or held samples go to ``later(due, entry)``."""
        key, data = s
        if len(data) < _MIN_FRAME or data[0] != _STX or data[5] == self.me:
            return [s]
        sender = data[5]
        t = self._clock()
        if self._parts:
            self._partition_at(t)
            i = self._cut_by.get(sender)
            if i is not None:
                self._event(i, "partitioned", key)
                return []
        rules = self._rules_for(key)
        if not rules and not lane.held:
            return [s]
        copies, delay, hold = 1, 0.0, False
        fired: list[tuple[int, str]] = []
        for i, r in rules:
            if not r.at_s <= t < r.end_s or (r.src is not None and sender not in r.src):
                continue
            g = self._gen(i, f"{lane.name}|{key}")
            if g.random() >= r.p:
                continue
            a = r.action
            if a == DROP:  # the frame's fate: what earlier rules did to it no longer counts
                self._event(i, "dropped", key)
                return []
            if a == CORRUPT:
                data = _flip(data, g)
            elif a == DUPLICATE:
                copies += 1
            elif a == DELAY:
                delay += r.delay_s + (float(g.uniform(-r.jitter_s, r.jitter_s)) if r.jitter_s else 0.0)
            elif a == REORDER:
                if hold or lane.held.get(key) is not None:
                    continue  # one frame held per key at a time
                hold = True
            fired.append((i, _WHAT[a]))
        out = [s if data is s[1] else Sample(key, data)] * copies
        now = time.monotonic()
        with lane.lock:
            if hold:
                e = lane.held[key] = _Later(out, key)
                out = []
            else:
                prev = lane.held.pop(key, None) if lane.held else None
                if prev is not None and prev.live:
                    prev.live = False
                    out = out + prev.samples
        for j, what in fired:
            self._event(j, what, key)
        if hold:
            later(now + max(0.0, delay) + REORDER_MAX_HOLD_S, e)
        elif delay > 0:
            later(now + delay, _Later(out, None))
            return []
        return out

    # ---- partitions ----------------------------------------------------------------------------
    def poll(self) -> None:
        """Look at the clock now: start or end partitions (a token watch's reports) that are due.
        The wrapper's timer thread calls it every few tens of milliseconds while tokens are
        watched, and every received frame does; a node may call it right after advancing its clock."""
        if self._parts:
            self._partition_at(self._clock())

    def _partition_at(self, t: float) -> None:
        active = tuple(i for i, r, _ in self._parts if r.at_s <= t < r.end_s)
        if active == self._active:
            return
        with self._token_lock:
            if active == self._active:
                return
            cut_by: dict[int, int] = {}
            for i, _, others in self._parts:
                if i in active:
                    for sid in others:
                        cut_by.setdefault(sid, i)
            old = self._cut_by
            self._active, self._cut_by = active, cut_by
            for w in self._watches:
                for k in sorted(w.live):
                    sid = _token_sysid(k)
                    if sid in cut_by and k not in w.hidden:
                        w.hidden.add(k)
                        self._event(cut_by[sid], "tokens_hidden", k)
                        self._tell(w, k, False)
                    elif sid not in cut_by and k in w.hidden:
                        w.hidden.discard(k)
                        self._event(old.get(sid, 0), "token_restored", k)
                        self._tell(w, k, True)

    @staticmethod
    def _tell(w: _Watch, key: str, alive: bool) -> None:
        try:
            w.callback(key, alive)
        except Exception as e:
            log.exception("liveliness callback on %s failed: %s", key, e)

    # ---- data ----------------------------------------------------------------------------------
    def sender(self, key: str, *, block: bool | None = None, express: bool = True, priority: int | None = None) -> Sender:
        return self.inner.sender(key, block=block, express=express, priority=priority)

    def put(self, key: str, payload: bytes) -> None:
        self.inner.put(key, payload)

    def subscribe(self, key: str, callback: Callable[[Sample], None]) -> Handle:
        lane = self._lane("sub", key, callback)
        timer = self._timer

        def later(due: float, e: _Later) -> None:
            timer.at(due, lane, e)

        def on_sample(s: Sample) -> None:
            for x in self._admit(lane, s, later):
                if lane.live:
                    callback(x)

        return _Handle(self.inner.subscribe(key, on_sample), lane)

    def receiver(self, key: str, maxlen: int) -> Receiver:
        return _FaultyReceiver(self, self.inner.receiver(key, maxlen), self._lane("rx", key, None))

    # ---- liveliness ----------------------------------------------------------------------------
    def declare_token(self, key: str) -> Handle:
        return self.inner.declare_token(key)

    def watch_tokens(self, key: str, callback: Callable[[str, bool], None], *, history: bool = True) -> Handle:
        if not self._parts:
            return self.inner.watch_tokens(key, callback, history=history)
        w = _Watch(callback)
        with self._token_lock:
            self._watches.append(w)

        def on_token(k: str, alive: bool) -> None:
            with self._token_lock:
                self._partition_at(self._clock())
                (w.live.add if alive else w.live.discard)(k)
                sid = _token_sysid(k)
                if sid in self._cut_by:
                    if alive:
                        w.hidden.add(k)
                        self._event(self._cut_by[sid], "tokens_hidden", k)
                    elif k in w.hidden:
                        w.hidden.discard(k)  # already reported gone at the partition's start
                    return
                self._tell(w, k, alive)

        def forget() -> None:
            with self._token_lock:
                if w in self._watches:
                    self._watches.remove(w)

        self._timer.poll_too()
        lane = _Lane(f"tokens:{key}", None)
        return _Handle(self.inner.watch_tokens(key, on_token, history=history), lane, forget)

    def tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        found = self.inner.tokens(key, timeout_s)
        if not self._parts:
            return found
        self.poll()
        cut = self._cut_by
        return [k for k in found if _token_sysid(k) not in cut]

    # ---- queries -------------------------------------------------------------------------------
    def queryable(self, key: str, reply: Callable[[], bytes]) -> Handle:
        return self.inner.queryable(key, reply)

    def query(self, key: str, timeout_s: float) -> bytes:
        return self.inner.query(key, timeout_s)

    # ---- lifecycle -----------------------------------------------------------------------------
    @property
    def is_closed(self) -> bool:
        return self.inner.is_closed

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._timer.stop()
        self.inner.close()


def with_link_faults(inner: Transport, rules: Sequence[LinkFault], rng: np.random.Generator,
                     clock: Callable[[], float], me: int,
                     on_event: Callable[[LinkFault, str, str], None] | None = None) -> Transport:
    """``inner`` wrapped in a :class:`FaultyTransport` if some rule can concern ``me``, else
    ``inner`` itself (a run without faults pays nothing)."""
    ft = FaultyTransport(inner, rules, rng, clock, me, on_event)
    return ft if (ft._frame_rules or ft._parts) else inner
